"""MAVLink telemetry of a simulated vehicle, as ArduPilot streams it, and the ``.tlog`` writer.

Encoding only (pymavlink's MAVLink2 ``ardupilotmega`` dialect): SI/radians inside, converted to
MAVLink units (degE7, mm, cm/s, cdeg, mG, mrad/s) here, once. Used by the scenario's ``uav.tlog`` /
``ground.tlog`` and by the fake autopilot (:mod:`sitl.fake_autopilot`), so both send the same
bytes for the same state.

``.tlog`` format (MAVProxy / QGroundControl / UAVLogViewer, readable by
``pymavlink.mavutil.mavlink_connection(path)``): each MAVLink packet is preceded by an 8-byte
big-endian unsigned timestamp in microseconds since the Unix epoch. The timestamp is simulated
time from :data:`EPOCH_UNIX_US` (never the wall clock), so files are byte-identical per seed.

Clock conventions: ``t_s`` = scenario time (s, 0 at the start); ``time_boot_ms`` =
``BOOT_OFFSET_S + t_s`` (the autopilots booted before the scenario starts); ``time_unix_usec`` =
``EPOCH_UNIX_US + t_s``.
"""

from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_enu  # noqa: E402
from shared.geometry.units import GRAVITY_MPS2, cdeg_from_rad, cmps_from_mps, degE7_from_deg, mm_from_m, wrap_2pi  # noqa: E402

EPOCH_UNIX_US = 1_736_942_400_000_000
"""Scenario start: 2025-01-15T12:00:00Z, in microseconds since the Unix epoch."""
BOOT_OFFSET_S = 60.0

GIMBAL_MANAGER_CAP_FLAGS = 206847
"""GIMBAL_MANAGER_INFORMATION.cap_flags as ArduPilot 4.7 sends them (measured)."""

NAN = float("nan")


def time_boot_ms(t_s: float) -> int:
    return int(round((BOOT_OFFSET_S + t_s) * 1000.0))


def time_usec(t_s: float) -> int:
    """µs since boot (HIGHRES_IMU.time_usec, GPS_RAW_INT.time_usec)."""
    return int(round((BOOT_OFFSET_S + t_s) * 1e6))


def unix_us(t_s: float) -> int:
    return EPOCH_UNIX_US + int(round(t_s * 1e6))


def new_encoder(sysid: int, compid: int) -> mavlink.MAVLink:
    """A MAVLink2 encoder (no file): use :func:`encode` to pack messages with it."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.robust_parsing = True
    return mav


def encode(mav: mavlink.MAVLink, msg) -> bytes:
    """Pack ``msg`` with ``mav``'s system/component ids and sequence number, then advance it."""
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return buf


@dataclass
class VehicleState:
    """One vehicle's truth at ``t_s``: ENU position (m, z above the origin's height) and
    velocity (m/s), ZYX attitude (rad, body FRD -> NED), body rates (rad/s, FRD), specific force
    (m/s^2, FRD), height above the ground (m)."""

    t_s: float
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    omega_body_rad_s: np.ndarray
    f_body_mps2: np.ndarray
    height_agl_m: float


class VehicleTelemetry:
    """Builds ArduPilot-like messages for one vehicle (``kind`` ``"copter"`` or ``"rover"``).

    ``gps_denied_windows_s``: list of (t0, t1) during which GPS_RAW_INT reports fix_type 0 with
    no position (GLOBAL_POSITION_INT keeps the estimator's (= true) position). GPS noise comes from
    ``rng`` (seeded), so a message sequence is deterministic.
    """

    def __init__(self, origin: GeodeticOrigin, kind: str, gps_denied_windows_s=(), rng=None):
        self.origin = origin
        self.kind = kind
        self.windows = [tuple(w) for w in gps_denied_windows_s]
        self.rng = rng if rng is not None else np.random.default_rng(0)

    def gps_denied(self, t_s: float) -> bool:
        return any(a <= t_s < b for a, b in self.windows)

    def _geo(self, s: VehicleState):
        lat, lon, alt = geodetic_from_enu(np.asarray(s.pos_enu_m, float), self.origin)
        return float(lat), float(lon), float(alt)

    def heartbeat(self):
        if self.kind == "copter":
            return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                     217, 4, mavlink.MAV_STATE_ACTIVE, 3)
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 217, 10, mavlink.MAV_STATE_ACTIVE, 3)

    def system_time(self, t_s: float):
        return mavlink.MAVLink_system_time_message(unix_us(t_s), time_boot_ms(t_s))

    def attitude(self, s: VehicleState):
        w = s.omega_body_rad_s
        yaw = math.atan2(math.sin(s.yaw_rad), math.cos(s.yaw_rad))
        return mavlink.MAVLink_attitude_message(time_boot_ms(s.t_s), s.roll_rad, s.pitch_rad, yaw,
                                                float(w[0]), float(w[1]), float(w[2]))

    def global_position_int(self, s: VehicleState):
        lat, lon, alt = self._geo(s)
        v = s.vel_enu_mps
        hdg = int(round(math.degrees(wrap_2pi(s.yaw_rad)) * 100)) % 36000
        return mavlink.MAVLink_global_position_int_message(
            time_boot_ms(s.t_s), degE7_from_deg(lat), degE7_from_deg(lon), mm_from_m(alt),
            mm_from_m(float(s.pos_enu_m[2])), cmps_from_mps(float(v[1])), cmps_from_mps(float(v[0])),
            cmps_from_mps(-float(v[2])), hdg)

    def local_position_ned(self, s: VehicleState):
        p, v = s.pos_enu_m, s.vel_enu_mps
        return mavlink.MAVLink_local_position_ned_message(time_boot_ms(s.t_s), float(p[1]), float(p[0]), -float(p[2]),
                                                          float(v[1]), float(v[0]), -float(v[2]))

    def gps_raw_int(self, s: VehicleState):
        if self.gps_denied(s.t_s):
            return mavlink.MAVLink_gps_raw_int_message(time_usec(s.t_s), 0, 0, 0, 0, 65535, 65535, 0, 0, 0,
                                                       0, 0, 0, 0, 0, 0)
        noisy = np.asarray(s.pos_enu_m, float) + self.rng.normal(0.0, [0.4, 0.4, 0.8])
        lat, lon, alt = geodetic_from_enu(noisy, self.origin)
        v = s.vel_enu_mps
        gs = math.hypot(v[0], v[1])
        cog = cdeg_from_rad(wrap_2pi(math.atan2(v[0], v[1]))) % 36000 if gs > 0.2 else 0
        return mavlink.MAVLink_gps_raw_int_message(
            time_usec(s.t_s), 3, degE7_from_deg(float(lat)), degE7_from_deg(float(lon)), mm_from_m(float(alt)),
            90, 140, cmps_from_mps(gs), cog, 14, mm_from_m(float(alt)), 500, 900, 150, 0, 0)

    def scaled_imu(self, s: VehicleState):
        f, w = s.f_body_mps2, s.omega_body_rad_s
        mg = [int(round(v / GRAVITY_MPS2 * 1000.0)) for v in f]
        mrad = [int(round(v * 1000.0)) for v in w]
        return mavlink.MAVLink_scaled_imu_message(time_boot_ms(s.t_s), *mg, *mrad, 0, 0, 0, 2500)

    def highres_imu(self, s: VehicleState):
        f, w = s.f_body_mps2, s.omega_body_rad_s
        return mavlink.MAVLink_highres_imu_message(time_usec(s.t_s), *(float(v) for v in f), *(float(v) for v in w),
                                                   0.0, 0.0, 0.0, 1013.25, 0.0, 0.0, 25.0, 0x1FFF, 0)

    def distance_sensor(self, s: VehicleState):
        cm = int(round(max(s.height_agl_m, 0.0) * 100.0))
        return mavlink.MAVLink_distance_sensor_message(time_boot_ms(s.t_s), 20, 13000, min(cm, 13000),
                                                       mavlink.MAV_DISTANCE_SENSOR_LASER, 0,
                                                       mavlink.MAV_SENSOR_ROTATION_PITCH_270, 255)

    @staticmethod
    def gimbal_device_attitude_status(t_s: float, gimbal, gimbal_device_id: int = 1):
        q = [float(v) for v in gimbal.quaternion()]
        return mavlink.MAVLink_gimbal_device_attitude_status_message(
            0, 0, time_boot_ms(t_s), gimbal.device_flags, q, NAN, NAN, NAN, 0, NAN, NAN, gimbal_device_id)

    @staticmethod
    def gimbal_manager_status(t_s: float, gimbal, primary=(0, 0), secondary=(0, 0), gimbal_device_id: int = 1):
        flags = 12 | (16 if gimbal.device_flags & 16 else 0)
        return mavlink.MAVLink_gimbal_manager_status_message(time_boot_ms(t_s), flags, gimbal_device_id,
                                                             primary[0], primary[1], secondary[0], secondary[1])

    @staticmethod
    def gimbal_manager_information(t_s: float, limits, gimbal_device_id: int = 1):
        return mavlink.MAVLink_gimbal_manager_information_message(
            time_boot_ms(t_s), GIMBAL_MANAGER_CAP_FLAGS, gimbal_device_id, -limits.roll_max_rad, limits.roll_max_rad,
            limits.pitch_min_rad, limits.pitch_max_rad, -math.pi, math.pi)


STREAMS_COPTER = (("HEARTBEAT", 1.0), ("SYSTEM_TIME", 1.0), ("ATTITUDE", 20.0), ("GLOBAL_POSITION_INT", 10.0),
                  ("LOCAL_POSITION_NED", 10.0), ("GPS_RAW_INT", 5.0), ("SCALED_IMU", 10.0), ("HIGHRES_IMU", 50.0),
                  ("DISTANCE_SENSOR", 10.0), ("GIMBAL_DEVICE_ATTITUDE_STATUS", 20.0), ("GIMBAL_MANAGER_STATUS", 5.0))
"""Default stream rates (Hz) of the UAV, as a typical ArduCopter SR setup."""
STREAMS_ROVER = (("HEARTBEAT", 1.0), ("SYSTEM_TIME", 1.0), ("ATTITUDE", 20.0), ("GLOBAL_POSITION_INT", 10.0),
                 ("LOCAL_POSITION_NED", 10.0), ("GPS_RAW_INT", 5.0), ("SCALED_IMU", 10.0), ("HIGHRES_IMU", 50.0))

MSG_IDS = {"HEARTBEAT": 0, "SYSTEM_TIME": 2, "GPS_RAW_INT": 24, "SCALED_IMU": 26, "ATTITUDE": 30,
           "LOCAL_POSITION_NED": 32, "GLOBAL_POSITION_INT": 33, "HIGHRES_IMU": 105, "DISTANCE_SENSOR": 132,
           "GIMBAL_MANAGER_INFORMATION": 280, "GIMBAL_MANAGER_STATUS": 281, "GIMBAL_DEVICE_ATTITUDE_STATUS": 285}
MSG_NAMES = {v: k for k, v in MSG_IDS.items()}


def build_stream_message(tel: VehicleTelemetry, name: str, s: VehicleState, gimbal=None, primary=(0, 0),
                         gimbal_device_id: int = 1):
    """The message ``name`` for state ``s`` (gimbal messages need ``gimbal``)."""
    if name == "HEARTBEAT":
        return tel.heartbeat()
    if name == "SYSTEM_TIME":
        return tel.system_time(s.t_s)
    if name == "ATTITUDE":
        return tel.attitude(s)
    if name == "GLOBAL_POSITION_INT":
        return tel.global_position_int(s)
    if name == "LOCAL_POSITION_NED":
        return tel.local_position_ned(s)
    if name == "GPS_RAW_INT":
        return tel.gps_raw_int(s)
    if name == "SCALED_IMU":
        return tel.scaled_imu(s)
    if name == "HIGHRES_IMU":
        return tel.highres_imu(s)
    if name == "DISTANCE_SENSOR":
        return tel.distance_sensor(s)
    if name == "GIMBAL_DEVICE_ATTITUDE_STATUS":
        return tel.gimbal_device_attitude_status(s.t_s, gimbal, gimbal_device_id)
    if name == "GIMBAL_MANAGER_STATUS":
        return tel.gimbal_manager_status(s.t_s, gimbal, primary, gimbal_device_id=gimbal_device_id)
    if name == "GIMBAL_MANAGER_INFORMATION":
        return tel.gimbal_manager_information(s.t_s, gimbal.limits, gimbal_device_id)
    raise KeyError(f"no builder for stream {name!r}")


class TlogWriter:
    """Writes ``.tlog``: per packet an 8-byte big-endian µs Unix timestamp, then the packet. The
    timestamp is ``epoch_us`` plus ``t_s`` in whole µs (the scenario's epoch unless told)."""

    def __init__(self, path, epoch_us: int = EPOCH_UNIX_US) -> None:
        self._f = open(path, "wb")  # noqa: SIM115 - closed in close()
        self.epoch_us = epoch_us
        self.count = 0

    def write(self, t_s: float, packet: bytes) -> None:
        self._f.write(struct.pack(">Q", self.epoch_us + int(round(t_s * 1e6))))
        self._f.write(packet)
        self.count += 1

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
