"""The MAVLink input boundary: decoded messages -> typed samples in SI units, every field checked.

Each decoder takes a pymavlink message (or any object with the same attribute names; pymavlink
itself is not imported here) and returns a frozen sample dataclass, or raises :class:`Rejected`
with a short ``kind`` (for counters and once-per-kind logging) and a readable reason. Checks: NaN
and infinity in the fields the math uses, physical ranges (latitude, quaternion norm, distances
at the sensor's min/max), and MAVLink's "unknown" sentinels. Units are converted here, once:
degE7 -> deg, mm -> m, cm -> m, cm/s -> m/s, cdeg -> rad, mG -> m/s^2, mrad/s -> rad/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.geometry import units
from shared.geometry.units import GRAVITY_MPS2

UINT16_MAX = 65535
INT32_MAX = 2**31 - 1
MAV_SENSOR_ROTATION_PITCH_270 = 25  # downward-facing rangefinder
MAX_RATE_RAD_S = 35.0  # beyond any MEMS gyro's range (2000 deg/s)
ALT_AMSL_RANGE_M = (-1_000.0, 30_000.0)  # the Dead Sea shore to the stratosphere
MAX_SPEED_MPS = 150.0
MAX_ACCEL_MPS2 = 16 * GRAVITY_MPS2


class Rejected(ValueError):
    """A message that must not reach the math. ``kind`` names the failure for counters."""

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(f"{kind}: {reason}")
        self.kind = kind
        self.reason = reason


_NUMBER = (int, float, np.floating, np.integer)


def _finite(msg_type: str, **fields) -> None:
    for name, value in fields.items():
        t = type(value)
        if t is float or t is int:  # the common cases first, without the generic checks
            if not math.isfinite(value):
                raise Rejected(f"{msg_type}.nonfinite", f"{name} = {value!r}")
            continue
        if t is tuple or t is list:
            for v in value:
                tv = type(v)
                if (tv is float or tv is int) and math.isfinite(v):
                    continue
                if not isinstance(v, _NUMBER) or not math.isfinite(float(v)):
                    raise Rejected(f"{msg_type}.nonfinite", f"{name} = {value!r}")
            continue
        vals = value if isinstance(value, (list, tuple, np.ndarray)) else [value]
        for v in vals:
            if not isinstance(v, _NUMBER) or not math.isfinite(float(v)):
                raise Rejected(f"{msg_type}.nonfinite", f"{name} = {value!r}")


def _bounded(msg_type: str, limit: float, **fields) -> None:
    for name, value in fields.items():
        for v in value:
            if abs(float(v)) > limit:
                raise Rejected(f"{msg_type}.range", f"{name} = {tuple(value)} beyond +-{limit:g}")


def _alt_amsl(msg_type: str, alt_m: float) -> float:
    lo, hi = ALT_AMSL_RANGE_M
    if not lo <= alt_m <= hi:
        raise Rejected(f"{msg_type}.range", f"altitude {alt_m:g} m AMSL outside [{lo:g}, {hi:g}]")
    return alt_m


def _latlon_degE7(msg_type: str, lat_degE7: int, lon_degE7: int) -> tuple[float, float]:
    lat, lon = units.deg_from_degE7(lat_degE7), units.deg_from_degE7(lon_degE7)
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise Rejected(f"{msg_type}.range", f"lat/lon {lat}, {lon} deg out of range")
    return lat, lon


@dataclass(frozen=True)
class Attitude:
    """ATTITUDE (30): vehicle attitude (rad) and body rates (rad/s) at ``t_boot_s``."""

    t_boot_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rates_frd_rad_s: tuple


def decode_attitude(msg) -> Attitude:
    _finite("ATTITUDE", roll=msg.roll, pitch=msg.pitch, yaw=msg.yaw)
    rates = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
    _finite("ATTITUDE", rates=rates)
    _bounded("ATTITUDE", MAX_RATE_RAD_S, rates_rad_s=rates)
    if abs(msg.roll) > math.pi + 1e-3 or abs(msg.pitch) > math.pi / 2 + 1e-3 or abs(msg.yaw) > 2 * math.pi + 1e-3:
        raise Rejected("ATTITUDE.range", f"angles {msg.roll}, {msg.pitch}, {msg.yaw} rad out of range")
    return Attitude(msg.time_boot_ms * 1e-3, float(msg.roll), float(msg.pitch), float(msg.yaw),
                    (float(rates[0]), float(rates[1]), float(rates[2])))


@dataclass(frozen=True)
class GlobalPosition:
    """GLOBAL_POSITION_INT (33): fused position. ``alt_amsl_m`` and ``relative_alt_m`` (above
    home) in m, ``vel_ned_mps``, heading in rad or None when unknown."""

    t_boot_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    relative_alt_m: float
    vel_ned_mps: tuple
    heading_rad: float | None


def decode_global_position_int(msg) -> GlobalPosition:
    if msg.lat == 0 and msg.lon == 0:
        raise Rejected("GLOBAL_POSITION_INT.nofix", "lat = lon = 0: the autopilot has no position")
    lat, lon = _latlon_degE7("GLOBAL_POSITION_INT", msg.lat, msg.lon)
    if msg.hdg != UINT16_MAX and not 0 <= msg.hdg <= 36000:
        raise Rejected("GLOBAL_POSITION_INT.range", f"hdg {msg.hdg} cdeg is neither 0..36000 nor UINT16_MAX")
    hdg = None if msg.hdg == UINT16_MAX else units.rad_from_cdeg(msg.hdg)
    vel = (units.mps_from_cmps(msg.vx), units.mps_from_cmps(msg.vy), units.mps_from_cmps(msg.vz))
    alt = _alt_amsl("GLOBAL_POSITION_INT", units.m_from_mm(msg.alt))
    rel = units.m_from_mm(msg.relative_alt)
    if abs(rel) > ALT_AMSL_RANGE_M[1] - ALT_AMSL_RANGE_M[0]:
        raise Rejected("GLOBAL_POSITION_INT.range", f"relative_alt {rel:g} m is beyond any flight")
    return GlobalPosition(msg.time_boot_ms * 1e-3, lat, lon, alt, rel, vel, hdg)


@dataclass(frozen=True)
class GimbalDeviceAttitude:
    """GIMBAL_DEVICE_ATTITUDE_STATUS (285): unit quaternion (w, x, y, z), flags, device id;
    angular velocity in rad/s or None (ArduPilot sends NaN)."""

    t_boot_s: float
    q_wxyz: tuple
    flags: int
    gimbal_device_id: int
    angular_velocity_rad_s: tuple | None
    failure_flags: int


def decode_gimbal_device_attitude_status(msg) -> GimbalDeviceAttitude:
    q = np.asarray(msg.q, dtype=float)
    q_list = q.tolist() if q.ndim == 1 else None
    if q_list is None or not all(math.isfinite(c) for c in q_list):
        _finite("GIMBAL_DEVICE_ATTITUDE_STATUS", q=q)  # the generic check (and its message, with the array)
    norm = math.sqrt(float(q.dot(q)))  # what np.linalg.norm computes for a vector, bit for bit
    if not 0.9 < norm < 1.1:
        raise Rejected("GIMBAL_DEVICE_ATTITUDE_STATUS.quaternion", f"quaternion norm {norm:.3g} is not ~1")
    q_unit = tuple(c / norm for c in q_list)
    w = (msg.angular_velocity_x, msg.angular_velocity_y, msg.angular_velocity_z)
    w_ok = math.isfinite(w[0]) and math.isfinite(w[1]) and math.isfinite(w[2])
    return GimbalDeviceAttitude(msg.time_boot_ms * 1e-3, q_unit, int(msg.flags),
                                int(getattr(msg, "gimbal_device_id", 0)), tuple(w) if w_ok else None,
                                int(msg.failure_flags))


@dataclass(frozen=True)
class Range:
    """DISTANCE_SENSOR (132) reading in m with its valid span and orientation."""

    t_boot_s: float
    distance_m: float
    min_m: float
    max_m: float
    orientation: int


def decode_distance_sensor(msg) -> Range:
    if msg.max_distance <= msg.min_distance:
        raise Rejected("DISTANCE_SENSOR.range", f"max_distance {msg.max_distance} <= min_distance {msg.min_distance}")
    if msg.current_distance <= msg.min_distance or msg.current_distance >= msg.max_distance:
        raise Rejected("DISTANCE_SENSOR.out_of_span",
                       f"{msg.current_distance} cm at the edge of [{msg.min_distance}, {msg.max_distance}] cm: "
                       "no reading")
    return Range(msg.time_boot_ms * 1e-3, units.m_from_cm(msg.current_distance), units.m_from_cm(msg.min_distance),
                 units.m_from_cm(msg.max_distance), int(msg.orientation))


@dataclass(frozen=True)
class Imu:
    """An IMU sample: specific force (FRD, m/s^2) and rates (FRD, rad/s) at ``t_s`` on the
    autopilot's clock (boot time)."""

    t_s: float
    specific_force_frd_mps2: tuple
    gyro_frd_rad_s: tuple


def decode_scaled_imu(msg) -> Imu:
    """SCALED_IMU (26): accelerations in mG, rates in mrad/s."""
    acc = (msg.xacc, msg.yacc, msg.zacc)
    gyro = (msg.xgyro, msg.ygyro, msg.zgyro)
    _finite("SCALED_IMU", acc=acc, gyro=gyro)
    f = (acc[0] * 1e-3 * GRAVITY_MPS2, acc[1] * 1e-3 * GRAVITY_MPS2, acc[2] * 1e-3 * GRAVITY_MPS2)
    return Imu(msg.time_boot_ms * 1e-3, f, (gyro[0] * 1e-3, gyro[1] * 1e-3, gyro[2] * 1e-3))


def decode_highres_imu(msg) -> Imu:
    """HIGHRES_IMU (105): m/s^2 and rad/s, ``time_usec`` since boot."""
    acc = (msg.xacc, msg.yacc, msg.zacc)
    gyro = (msg.xgyro, msg.ygyro, msg.zgyro)
    _finite("HIGHRES_IMU", acc=acc, gyro=gyro)
    if max(abs(acc[0]), abs(acc[1]), abs(acc[2])) > MAX_ACCEL_MPS2 or \
            max(abs(gyro[0]), abs(gyro[1]), abs(gyro[2])) > MAX_RATE_RAD_S:
        raise Rejected("HIGHRES_IMU.range", f"acc {acc} m/s^2 or gyro {gyro} rad/s beyond any IMU's range")
    return Imu(msg.time_usec * 1e-6, (float(acc[0]), float(acc[1]), float(acc[2])),
               (float(gyro[0]), float(gyro[1]), float(gyro[2])))


@dataclass(frozen=True)
class FollowTarget:
    """FOLLOW_TARGET (144) from the partner vehicle: position (deg, m AMSL), velocity and
    acceleration NED (m/s, m/s^2), attitude quaternion, body rates (rad/s), each None when the
    est_capabilities bit says it is absent; ``t_s`` = its timestamp (ms) in s."""

    t_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    vel_ned_mps: tuple | None
    acc_ned_mps2: tuple | None
    attitude_q_wxyz: tuple | None
    rates_rad_s: tuple | None
    position_cov_m2: tuple | None


FOLLOW_POS, FOLLOW_VEL, FOLLOW_ACCEL, FOLLOW_ATT_RATES = 1, 2, 4, 8
"""FOLLOW_TARGET ``est_capabilities`` bits (common.xml): position, velocity, acceleration, attitude
and rates. The one definition: the ground unit sends with them, the companion decodes with them."""
CAMERA_TRACKING_STATUS_FLAGS_ACTIVE = 1
CAMERA_TRACKING_STATUS_FLAGS_ERROR = 2
CAMERA_TRACKING_STATUS_FLAGS_COASTING = 8
"""CAMERA_TRACKING_STATUS_FLAGS (common.xml, a bitmask; 4 is MTI, moving-target indicators, unused
here): tracking, tracking in error, target obscured and predicted. The companion sends them in
CAMERA_TRACKING_GEO_STATUS, the ground unit decodes them."""


def decode_follow_target(msg) -> FollowTarget:
    caps = int(msg.est_capabilities)
    if not caps & FOLLOW_POS:
        raise Rejected("FOLLOW_TARGET.nopos", "est_capabilities has no position bit")
    lat, lon = _latlon_degE7("FOLLOW_TARGET", msg.lat, msg.lon)
    _finite("FOLLOW_TARGET", alt=msg.alt)
    _alt_amsl("FOLLOW_TARGET", float(msg.alt))

    def opt(bit, values, name):
        if not caps & bit:
            return None
        _finite("FOLLOW_TARGET", **{name: list(values)})
        return tuple(float(v) for v in values)

    vel, acc, rates = opt(FOLLOW_VEL, msg.vel, "vel"), opt(FOLLOW_ACCEL, msg.acc, "acc"), opt(
        FOLLOW_ATT_RATES, msg.rates, "rates")
    for name, v, limit in (("vel", vel, MAX_SPEED_MPS), ("acc", acc, MAX_ACCEL_MPS2), ("rates", rates, MAX_RATE_RAD_S)):
        if v is not None:
            _bounded("FOLLOW_TARGET", limit, **{name: v})
    q = opt(FOLLOW_ATT_RATES, msg.attitude_q, "attitude_q")
    if q is not None and not 0.9 < math.sqrt(sum(c * c for c in q)) < 1.1:
        raise Rejected("FOLLOW_TARGET.quaternion", "attitude_q norm is not ~1")
    cov = tuple(float(c) for c in msg.position_cov)
    cov_ok = all(math.isfinite(c) and c >= 0 for c in cov)
    return FollowTarget(msg.timestamp * 1e-3, lat, lon, float(msg.alt), vel, acc, q, rates, cov if cov_ok else None)


@dataclass(frozen=True)
class SystemTime:
    """SYSTEM_TIME (2): the autopilot's UNIX time (s, None when it has none) and boot time (s)."""

    unix_s: float | None
    t_boot_s: float


def decode_system_time(msg) -> SystemTime:
    return SystemTime(msg.time_unix_usec * 1e-6 if msg.time_unix_usec > 0 else None, msg.time_boot_ms * 1e-3)


DECODERS = {
    "ATTITUDE": decode_attitude,
    "GLOBAL_POSITION_INT": decode_global_position_int,
    "GIMBAL_DEVICE_ATTITUDE_STATUS": decode_gimbal_device_attitude_status,
    "DISTANCE_SENSOR": decode_distance_sensor,
    "SCALED_IMU": decode_scaled_imu,
    "HIGHRES_IMU": decode_highres_imu,
    "FOLLOW_TARGET": decode_follow_target,
    "SYSTEM_TIME": decode_system_time,
}


def decode_param_id(msg) -> str:
    """A PARAM_REQUEST_READ's or PARAM_VALUE's ``param_id`` as text (bytes decoded, the NUL padding
    and spaces cut)."""
    pid = msg.param_id
    if isinstance(pid, bytes):
        pid = pid.decode("ascii", "replace")
    return str(pid).rstrip("\x00").strip()


class BootClock:
    """Tracks one autopilot's boot time and notices a reboot (time going backwards by more than
    ``backstep_tolerance_s``), so that handshakes can be redone."""

    def __init__(self, backstep_tolerance_s: float = 1.0) -> None:
        self.backstep_tolerance_s = backstep_tolerance_s
        self.last_boot_s: float | None = None
        self.reboots = 0

    def observe(self, t_boot_s: float) -> bool:
        """Feed a message's boot time; True when it reveals a reboot."""
        rebooted = self.last_boot_s is not None and t_boot_s < self.last_boot_s - self.backstep_tolerance_s
        if rebooted:
            self.reboots += 1
        if self.last_boot_s is None or rebooted or t_boot_s > self.last_boot_s:
            self.last_boot_s = t_boot_s
        return rebooted
