"""scenefix ground package: the ground unit's process (``scenefix-ground``).

camera (port + RealSense adapters) / sources (scenario folder, reconnecting wrapper) -> odometry
(forward speed from RGB-D + gyro) and scene_fix (detector -> recogniser -> depth ranging -> Eq. 8 /
resection) -> estimator (INS EKF, health, honest accuracies) -> output (GPS_INPUT /
VISION_POSITION_ESTIMATE / ODOMETRY) and partner (FOLLOW_TARGET out, CAMERA_TRACKING_GEO_STATUS in);
config (strict TOML), app (composition root: deterministic ``step`` and threaded ``run``), cli.
Math lives in :mod:`shared`.

May import: :mod:`shared` and third-party libraries (pyrealsense2 only inside the RealSense
adapter); never ``companion`` (the two vehicles talk MAVLink, not Python), ``sitl``,
``benchmarks`` or ``tests``. A frame's way through it: ``docs/ARCHITECTURE.md``.
"""
