"""scenefix companion package: the UAV companion process ``scenefix-companion``.

Run: ``scenefix-companion --config uav.toml`` (example: ``companion/uav.example.toml``; systemd unit:
``companion/scenefix-companion.service``). Wiring (composition root :mod:`companion.app`)::

    camera port --vision thread--> detector (ArUco) --bounded queue--> control loop (setpoint rate)
    control loop: autopilot link task (heartbeat, SET_MESSAGE_INTERVAL, reboot / link return)
                  -> inputs (decoded, stamped, counted refusals)
                  -> gimbal client (Protocol v2, DO_MOUNT_CONTROL fallback; or the mavsdk backend)
                  -> tracker (pixel track, Eq. 13-15 LOS, PI + feed-forward, search)
                  -> positions (who positions whom, Eq. 16 both ways, Eq. 17-18, INS EKF)
                  -> output (GPS_INPUT / VISION_POSITION_ESTIMATE; CAMERA_TRACKING_GEO_STATUS)

Modules: :mod:`~companion.config`, :mod:`~companion.ports`, :mod:`~companion.inputs`,
:mod:`~companion.link_task`, :mod:`~companion.gimbal_client`, :mod:`~companion.gimbal_mavsdk`,
:mod:`~companion.tracking_task`, :mod:`~companion.positions` (composing :mod:`~companion.roles`,
:mod:`~companion.uav_track`, :mod:`~companion.imu_chain`, :mod:`~companion.height`,
:mod:`~companion.looks`, :mod:`~companion.aerial_fixes`, :mod:`~companion.estimates`), :mod:`~companion.output`,
:mod:`~companion.control_loop`, :mod:`~companion.camera_opencv`, :mod:`~companion.marker`,
:mod:`~companion.cli`. ``companion`` never imports ``sitl``: closed-loop runs are started from
:mod:`sitl.closed_loop`, which hands in a simulated camera through the camera port.

May import: :mod:`shared` and third-party libraries (OpenCV, pymavlink through :mod:`shared.mavlink.link`,
mavsdk only in its optional backends); never ``ground``, ``sitl``, ``benchmarks`` or ``tests``.
A gimbal setpoint's way through it: ``docs/ARCHITECTURE.md``.
"""
