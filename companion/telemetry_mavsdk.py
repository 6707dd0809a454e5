"""Optional MAVSDK telemetry source (``telemetry.backend = "mavsdk"``, for PX4 users): the ``mavsdk``
package's Telemetry plugin (attitude, body rates, position, velocity, IMU, rangefinder, GPS fix)
and the Gimbal plugin's attitude, behind the same port as the pymavlink link: :meth:`poll` returns
message-like objects named and scaled like the MAVLink messages they stand for (ATTITUDE,
GLOBAL_POSITION_INT, HIGHRES_IMU, DISTANCE_SENSOR, GPS_RAW_INT, GIMBAL_DEVICE_ATTITUDE_STATUS), so
they cross the same boundary checks (:mod:`shared.mavlink.mavlink_decode`) and the control loop is unchanged.

MAVSDK calls its callbacks from its own thread; they only enqueue (bounded, the oldest dropped
and counted when the loop falls behind), the control loop drains on its own thread. The Gimbal
plugin reports the attitude relative to North (``quaternion_north``), so the messages carry
YAW_IN_EARTH_FRAME; angular velocities the plugin does not know are NaN, as ArduPilot sends them.
Units are converted here, once (MAVSDK's degrees and metres to MAVLink's radians, degE7, mm, cm, cm/s).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections import Counter

from companion.ports import put_newest

log = logging.getLogger(__name__)

GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME = 64
UINT16_MAX = 65535
MAV_SENSOR_ROTATION_PITCH_270 = 25


class _Msg:
    """A message-like record: MAVLink field names and units, ``get_type`` / ``get_srcSystem``."""

    def __init__(self, kind: str, sysid: int, compid: int, **fields) -> None:
        self._kind, self._src = kind, (sysid, compid)
        self.__dict__.update(fields)

    def get_type(self) -> str:
        return self._kind

    def get_srcSystem(self) -> int:  # noqa: N802 - pymavlink's name
        return self._src[0]

    def get_srcComponent(self) -> int:  # noqa: N802 - pymavlink's name
        return self._src[1]

    def to_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_")}


def _degE7(deg: float) -> int:
    return int(round(deg * 1e7)) if math.isfinite(deg) else 0


def _int_or(value: float, scale: float, default: int = 0) -> int:
    return int(round(value * scale)) if math.isfinite(value) else default


class MavsdkTelemetry:
    """``connection``: MAVSDK URL (``udpin://0.0.0.0:14540``); ``sysid`` the autopilot's (the
    records carry it, as the pymavlink link's messages do); ``clock`` stamps boot times when
    MAVSDK gives none."""

    def __init__(self, connection: str, system_id: int, component_id: int, clock, autopilot_sysid: int = 1,
                 discovery_timeout_s: float = 10.0, max_queue: int = 2000) -> None:
        from mavsdk import Configuration, Mavsdk  # optional dependency, imported only when selected

        self.clock = clock
        self.autopilot_sysid = autopilot_sysid
        self.discovery_timeout_s = discovery_timeout_s
        self.queue: queue.Queue = queue.Queue(maxsize=max_queue)
        self.received: Counter = Counter()
        self.dropped = 0
        self.connected = False
        self.events: list[str] = []
        self._drone = Mavsdk(Configuration.create_manual(system_id, component_id, True))
        result = self._drone.add_any_connection(connection)
        if int(result) != 0:
            raise ConnectionError(f"mavsdk cannot open {connection!r}: {result}")
        self._rates = (math.nan, math.nan, math.nan)
        self._vel_ned = (math.nan, math.nan, math.nan)
        self._telemetry = None
        self._gimbal = None
        self._thread = threading.Thread(target=self._connect, name="mavsdk-telemetry", daemon=True)
        self._thread.start()

    # --- MAVSDK thread ----------------------------------------------------------------------
    def _connect(self) -> None:
        try:
            from mavsdk.plugins.gimbal import Gimbal
            from mavsdk.plugins.telemetry import Telemetry

            system = self._drone.first_autopilot(self.discovery_timeout_s)
            if system is None:
                self._event("mavsdk telemetry: no autopilot found")
                return
            tel = Telemetry(system)
            tel.subscribe_attitude_angular_velocity_body(self._on_rates)
            tel.subscribe_attitude_euler(self._on_attitude)
            tel.subscribe_velocity_ned(self._on_velocity)
            tel.subscribe_position(self._on_position)
            tel.subscribe_imu(self._on_imu)
            tel.subscribe_distance_sensor(self._on_distance)
            tel.subscribe_gps_info(self._on_gps_info)
            gimbal = Gimbal(system)
            gimbal.subscribe_attitude(self._on_gimbal)
            self._telemetry, self._gimbal = tel, gimbal
            self.connected = True
            self._event("mavsdk telemetry: subscribed (attitude, rates, position, velocity, imu, range, gps, gimbal)",
                        logging.INFO)  # the normal start, not a fault
        except Exception as exc:  # the plugins raise their own error types and OSError
            self._event(f"mavsdk telemetry failed: {exc}")

    def _event(self, text: str, level: int = logging.WARNING) -> None:
        log.log(level, text)
        self.events.append(text)

    def _boot_ms(self, timestamp_us: int = 0) -> int:
        if timestamp_us and timestamp_us > 0:
            return int(timestamp_us // 1000) & 0xFFFFFFFF
        return int(self.clock.monotonic_s() * 1000) & 0xFFFFFFFF

    def _put(self, kind: str, compid: int = 1, **fields) -> None:
        msg = _Msg(kind, self.autopilot_sysid, compid, **fields)
        if put_newest(self.queue, msg):
            self.dropped += 1

    def _on_rates(self, v, _ud=None) -> None:
        self._rates = (v.roll_rad_s, v.pitch_rad_s, v.yaw_rad_s)

    def _on_velocity(self, v, _ud=None) -> None:
        self._vel_ned = (v.north_m_s, v.east_m_s, v.down_m_s)

    def _on_attitude(self, e, _ud=None) -> None:
        r = self._rates
        self._put("ATTITUDE", time_boot_ms=self._boot_ms(e.timestamp_us), roll=math.radians(e.roll_deg),
                  pitch=math.radians(e.pitch_deg), yaw=math.radians(e.yaw_deg), rollspeed=r[0], pitchspeed=r[1],
                  yawspeed=r[2])

    def _on_position(self, p, _ud=None) -> None:
        v = self._vel_ned
        self._put("GLOBAL_POSITION_INT", time_boot_ms=self._boot_ms(), lat=_degE7(p.latitude_deg),
                  lon=_degE7(p.longitude_deg), alt=_int_or(p.absolute_altitude_m, 1000.0),
                  relative_alt=_int_or(p.relative_altitude_m, 1000.0), vx=_int_or(v[0], 100.0),
                  vy=_int_or(v[1], 100.0), vz=_int_or(v[2], 100.0), hdg=UINT16_MAX)

    def _on_imu(self, m, _ud=None) -> None:
        a, w = m.acceleration_frd, m.angular_velocity_frd
        self._put("HIGHRES_IMU", time_usec=int(m.timestamp_us) if m.timestamp_us else self._boot_ms() * 1000,
                  xacc=a.forward_m_s2, yacc=a.right_m_s2, zacc=a.down_m_s2, xgyro=w.forward_rad_s,
                  ygyro=w.right_rad_s, zgyro=w.down_rad_s)

    def _on_distance(self, d, _ud=None) -> None:
        self._put("DISTANCE_SENSOR", time_boot_ms=self._boot_ms(), min_distance=_int_or(d.minimum_distance_m, 100.0),
                  max_distance=_int_or(d.maximum_distance_m, 100.0),
                  current_distance=_int_or(d.current_distance_m, 100.0), orientation=MAV_SENSOR_ROTATION_PITCH_270)

    def _on_gps_info(self, g, _ud=None) -> None:
        self._put("GPS_RAW_INT", fix_type=int(g.fix_type), satellites_visible=int(g.num_satellites))

    def _on_gimbal(self, att, _ud=None) -> None:
        q = att.quaternion_north
        w = att.angular_velocity
        self._put("GIMBAL_DEVICE_ATTITUDE_STATUS", compid=154, time_boot_ms=self._boot_ms(att.timestamp_us),
                  q=[q.w, q.x, q.y, q.z], flags=GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME,
                  angular_velocity_x=w.roll_rad_s, angular_velocity_y=w.pitch_rad_s, angular_velocity_z=w.yaw_rad_s,
                  failure_flags=0, gimbal_device_id=int(att.gimbal_id))

    # --- the link port (control-loop thread) --------------------------------------------------
    def poll(self, max_messages: int = 200) -> list:
        out = []
        for _ in range(max_messages):
            try:
                m = self.queue.get_nowait()
            except queue.Empty:
                break
            self.received[m.get_type()] += 1
            out.append(m)
        return out

    def close(self) -> None:
        destroy = getattr(self._drone, "destroy", None)
        if destroy:
            destroy()
