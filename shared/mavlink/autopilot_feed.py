"""What scenefix sends to an autopilot's EKF, field by field, following what ArduPilot and PX4
actually accept (``../shared/docs/MAVLINK.md``): GPS_INPUT, VISION_POSITION_ESTIMATE, ODOMETRY and
SET_GPS_GLOBAL_ORIGIN.

This is the link boundary: the builders take a :class:`PositionEstimate` in SI units and return a
dict of MAVLink fields (degE7, mm, cdeg, cm/s where the message says so), named exactly as the
MAVLink XML names them, so an adapter can call ``mav.<msg>_encode(**fields)``. No I/O here:
:class:`AutopilotFeed` sends through a callable the process gives it.
A NaN or infinity in an estimate is refused with ``ValueError``: no NaN is ever sent.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from shared.geometry import units
from shared.geometry.accuracy import horizontal_accuracy_m
from shared.geometry.rotations import R_ned_from_body_euler, quat_from_euler
from shared.geometry.validation import as_vector, require_finite

log = logging.getLogger(__name__)

GPS_EPOCH_UNIX_S = 315_964_800  # 1980-01-06T00:00:00Z
GPS_LEAP_SECONDS = 18  # GPS - UTC since 2017-01-01
SECONDS_PER_WEEK = 604_800

# GPS_INPUT_IGNORE_FLAGS
IGNORE_ALT = 1
IGNORE_HDOP = 2
IGNORE_VDOP = 4
IGNORE_VEL_HORIZ = 8
IGNORE_VEL_VERT = 16
IGNORE_SPEED_ACCURACY = 32
IGNORE_HORIZONTAL_ACCURACY = 64
IGNORE_VERTICAL_ACCURACY = 128

MAV_FRAME_LOCAL_FRD = 20
MAV_FRAME_BODY_FRD = 12
MAV_ESTIMATOR_TYPE_VISION = 6


ECHO_ALT = "alt"
"""``alt_amsl_m`` is the autopilot's own altitude (GLOBAL_POSITION_INT), not measured by us."""
ECHO_VEL_DOWN = "vel_down"
"""The down component of ``vel_ned_mps`` is the autopilot's own vertical speed."""
ECHO_YAW = "yaw"
"""``yaw_rad`` follows the autopilot's own attitude yaw (ATTITUDE fused as a heading)."""
ECHOABLE = frozenset({ECHO_ALT, ECHO_VEL_DOWN, ECHO_YAW})


class FixHealth(IntEnum):
    """The filter's own verdict, mapped to GPS_INPUT.fix_type (3D fix, 2D fix, no fix)."""

    HEALTHY = 3
    DEGRADED = 2
    LOST = 1


@dataclass(frozen=True)
class PositionEstimate:
    """One fused estimate, SI units.

    ``t_unix_s``: UTC time of validity (s), None when no clock knows UTC
    (:class:`shared.process.utc_clock.UtcClock`: GPS_INPUT then says its time is unknown); ``t_boot_us``:
    monotonic time of validity on our clock (µs, for VISION_POSITION_ESTIMATE / ODOMETRY);
    ``lat_deg``, ``lon_deg``: WGS84;
    ``alt_amsl_m``: altitude above mean sea level or None when unknown; ``pos_ned_m``: position
    in the local NED frame of the announced EKF origin; ``cov_pos_ned_m2``: 3x3 covariance of
    that position; ``vel_ned_mps`` / ``cov_vel_ned_m2ps2``: velocity and its covariance or None;
    ``roll_rad``, ``pitch_rad``, ``yaw_rad``: attitude (yaw None when unknown) with
    ``sigma_yaw_rad``; ``health``: the filter's verdict. ``echoed``: the fields that are the
    receiving autopilot's own estimate handed back, not measured by us (:data:`ECHO_ALT`,
    :data:`ECHO_VEL_DOWN`, :data:`ECHO_YAW`): the builders never send them as measurements
    (:func:`gps_input_fields`).
    """

    t_unix_s: float | None
    t_boot_us: int
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float | None
    pos_ned_m: tuple
    cov_pos_ned_m2: np.ndarray
    vel_ned_mps: tuple | None = None
    cov_vel_ned_m2ps2: np.ndarray | None = None
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float | None = None
    sigma_yaw_rad: float = math.pi
    health: FixHealth = FixHealth.HEALTHY
    echoed: frozenset = frozenset()

    def __post_init__(self) -> None:
        require_finite(t_boot_us=self.t_boot_us, lat_deg=self.lat_deg, lon_deg=self.lon_deg,
                       roll_rad=self.roll_rad, pitch_rad=self.pitch_rad, sigma_yaw_rad=self.sigma_yaw_rad)
        if self.t_unix_s is not None:
            require_finite(t_unix_s=self.t_unix_s)
        if not frozenset(self.echoed) <= ECHOABLE:
            raise ValueError(f"echoed must be a subset of {sorted(ECHOABLE)}, got {sorted(self.echoed)}")
        as_vector("pos_ned_m", self.pos_ned_m, 3)
        cov = np.asarray(self.cov_pos_ned_m2, dtype=float)
        if cov.shape != (3, 3):
            raise ValueError(f"cov_pos_ned_m2 must be 3x3, got shape {cov.shape}")
        require_finite(cov_pos_ned_m2=cov)
        if np.any(np.diag(cov) < 0):
            raise ValueError("cov_pos_ned_m2 has a negative variance")
        if not -90 <= self.lat_deg <= 90 or not -180 <= self.lon_deg <= 180:
            raise ValueError(f"lat_deg/lon_deg out of range: {self.lat_deg}, {self.lon_deg}")
        if self.alt_amsl_m is not None:
            require_finite(alt_amsl_m=self.alt_amsl_m)
        if self.yaw_rad is not None:
            require_finite(yaw_rad=self.yaw_rad)
        if self.vel_ned_mps is not None:
            as_vector("vel_ned_mps", self.vel_ned_mps, 3)
            if self.cov_vel_ned_m2ps2 is None:
                raise ValueError("vel_ned_mps given without cov_vel_ned_m2ps2")
            require_finite(cov_vel_ned_m2ps2=self.cov_vel_ned_m2ps2)
        if self.t_boot_us < 0:
            raise ValueError(f"t_boot_us must be >= 0, got {self.t_boot_us}")


def gps_week_from_unix(t_unix_s: float, leap_seconds: int = GPS_LEAP_SECONDS) -> tuple[int, int]:
    """UTC UNIX time (s) -> (GPS week, ms of the week), GPS time = UTC + leap seconds."""
    require_finite(t_unix_s=t_unix_s)
    gps_s = t_unix_s - GPS_EPOCH_UNIX_S + leap_seconds
    if gps_s < 0:
        raise ValueError(f"t_unix_s {t_unix_s} is before the GPS epoch")
    week = int(gps_s // SECONDS_PER_WEEK)
    week_ms = int(round((gps_s - week * SECONDS_PER_WEEK) * 1000.0))
    if week_ms >= SECONDS_PER_WEEK * 1000:
        week, week_ms = week + 1, week_ms - SECONDS_PER_WEEK * 1000
    return week, week_ms


@dataclass(frozen=True)
class GpsInputConfig:
    """How GPS_INPUT is filled where an estimate has no natural value.

    ``satellites_visible``: there are no satellites; ArduPilot's EKF3 GPS checks need >= 6, so a
    healthy fix must claim at least that (default 10, a value that passes and is not absurd).
    ``uere_m``: user equivalent range error used to turn accuracy into DOP (hdop = DRMS / uere);
    with 1 m, ArduPilot's HDOP gate of 2.5 equals a 2.5 m DRMS and Copter's arming 1.4 equals 1.4 m.
    ``gps_id``: the instance of the autopilot's MAVLink GPS (GPSn_TYPE = 14) minus one: ArduPilot
    drops a GPS_INPUT whose gps_id is not the instance of a GPS of type 14 (measured on 4.7 SITL);
    0 = GPS1 (the usual wiring: scenefix as GPS1, a real receiver as GPS2).
    ``send_yaw``: fill ``yaw`` from the estimate's heading; False = 0 (unknown), for a sender whose
    heading is not the vehicle's (a camera on a pan head).
    """

    satellites_visible: int = 10
    uere_m: float = 1.0
    gps_id: int = 0
    leap_seconds: int = GPS_LEAP_SECONDS
    send_yaw: bool = True

    def __post_init__(self) -> None:
        if not 0 <= self.satellites_visible <= 255:
            raise ValueError(f"satellites_visible must be 0..255, got {self.satellites_visible}")
        if not (math.isfinite(self.uere_m) and self.uere_m > 0):
            raise ValueError(f"uere_m must be > 0, got {self.uere_m}")
        if not 0 <= self.gps_id <= 1:
            raise ValueError(f"gps_id must be 0 (GPS1) or 1 (GPS2), got {self.gps_id}")


def gps_time_fields(t_unix_s: float | None, t_boot_us: int, leap_seconds: int = GPS_LEAP_SECONDS) -> dict:
    """GPS_INPUT's time fields. UTC known: ``time_usec`` UNIX µs, GPS week and ms of the week. UTC
    unknown (None, or before the GPS epoch): ``time_week`` 0 and ``time_week_ms`` 0, which
    ArduPilot reads as "no time": it still takes the fix, only without the jitter correction of its
    timestamp (``AP_GPS_MAV.cpp``: ``fix_type >= 3 && time_week > 0``), and does not set its clock
    from it (``AP_GPS::time_epoch_usec`` is 0 for week 0); ``time_usec`` is then our boot time
    (MAVLink: "UNIX epoch time or time since system boot"). Never raises on a time value."""
    if t_unix_s is not None and math.isfinite(t_unix_s) and t_unix_s - GPS_EPOCH_UNIX_S + leap_seconds >= 0:
        week, week_ms = gps_week_from_unix(t_unix_s, leap_seconds)
        return {"time_usec": int(round(t_unix_s * 1e6)), "time_week_ms": week_ms, "time_week": week}
    return {"time_usec": max(int(t_boot_us), 0), "time_week_ms": 0, "time_week": 0}


def gps_input_fields(est: PositionEstimate, config: GpsInputConfig = GpsInputConfig()) -> dict:
    """GPS_INPUT (232) fields for ArduPilot (GPS1_TYPE = 14).

    Velocity is sent when known, otherwise its ignore flags are set (sending zeros would assert
    "stationary"). Altitude unknown -> ALT/VDOP/VERTICAL_ACCURACY ignored. Yaw in cdeg with
    0 = unknown, so North is sent as 36000. ``fix_type`` follows the filter's health. Time:
    :func:`gps_time_fields` (unknown UTC -> week 0).

    Fields the autopilot gave us (``est.echoed``) are never sent as measurements, as ArduPilot's
    GPS_INPUT handler (``libraries/AP_GPS/AP_GPS_MAV.cpp``) reads the flags:

    - ``yaw``: sent as 0 (no yaw): a non-zero yaw is taken as a GPS heading (``have_gps_yaw``),
      which EKF3 fuses where EK3_SRC1_YAW names the GPS: its own yaw back as evidence.
    - vertical velocity: IGNORE_VEL_VERT. ArduPilot then keeps ``have_vertical_velocity`` false
      and EKF3 does not fuse a GPS vertical velocity (``useGpsVertVel``), even with EK3_SRC1_VELZ
      = 3; without the flag it would fuse its own vertical speed back at our speed accuracy.
    - altitude: the value is still sent, only VDOP and VERTICAL_ACCURACY are ignored (we claim no
      vertical accuracy: we measured none). Not IGNORE_ALT: ArduPilot does not keep a previous
      altitude then, it sets the GPS altitude to 0 m AMSL (``Location loc = {}``, ``loc.alt`` only
      filled when the flag is clear) with the fix type unchanged, and EKF3 takes its origin height
      from the GPS (``readGpsData``: ``setOrigin(gpsloc)``, ``ekfGpsRefHgt``) when it has none:
      an origin at 0 m AMSL. Its own altitude is what it believes anyway; with EK3_SRC1_POSZ = 1
      (baro, as the README configures) EKF3 does not fuse the GPS height. A 3-D fix keeps an
      altitude (fix_type 3 needs one).
    """
    cov = np.asarray(est.cov_pos_ned_m2, dtype=float)
    h_acc = horizontal_accuracy_m(cov)
    v_acc = float(math.sqrt(max(cov[2, 2], 0.0)))
    echoed = est.echoed
    ignore = 0
    vn = ve = vd = 0.0
    speed_acc = 0.0
    if est.vel_ned_mps is None:
        ignore |= IGNORE_VEL_HORIZ | IGNORE_VEL_VERT | IGNORE_SPEED_ACCURACY
    else:
        vn, ve, vd = (float(v) for v in est.vel_ned_mps)
        cov_v = np.asarray(est.cov_vel_ned_m2ps2, dtype=float)
        var_v = float(np.trace(cov_v))
        if ECHO_VEL_DOWN in echoed:
            ignore |= IGNORE_VEL_VERT
            vd = 0.0
            var_v = float(cov_v[0, 0] + cov_v[1, 1])  # the accuracy of what is sent: the horizontal part
        speed_acc = float(math.sqrt(max(var_v, 0.0)))
    alt = 0.0
    if est.alt_amsl_m is None:
        ignore |= IGNORE_ALT | IGNORE_VDOP | IGNORE_VERTICAL_ACCURACY
    else:
        alt = float(est.alt_amsl_m)
        if ECHO_ALT in echoed:
            ignore |= IGNORE_VDOP | IGNORE_VERTICAL_ACCURACY
            v_acc = 0.0
    yaw_cdeg = 0
    if est.yaw_rad is not None and config.send_yaw and ECHO_YAW not in echoed:
        cdeg = units.cdeg_from_rad(units.wrap_2pi(est.yaw_rad))
        yaw_cdeg = 36000 if cdeg in (0, 36000) else cdeg
    fix_type = int(est.health)
    if fix_type == 3 and est.alt_amsl_m is None:
        fix_type = 2
    return {
        **gps_time_fields(est.t_unix_s, est.t_boot_us, config.leap_seconds),
        "gps_id": config.gps_id,
        "ignore_flags": ignore,
        "fix_type": fix_type,
        "lat": units.degE7_from_deg(est.lat_deg),
        "lon": units.degE7_from_deg(est.lon_deg),
        "alt": alt,
        "hdop": float(min(h_acc / config.uere_m, 99.0)),
        "vdop": float(min(v_acc / config.uere_m, 99.0)),
        "vn": vn,
        "ve": ve,
        "vd": vd,
        "speed_accuracy": speed_acc,
        "horiz_accuracy": h_acc,
        "vert_accuracy": v_acc,
        "satellites_visible": config.satellites_visible if est.health is not FixHealth.LOST else 0,
        "yaw": yaw_cdeg,
    }


def _upper_triangle(cov6: np.ndarray) -> list[float]:
    return [float(cov6[i, j]) for i in range(6) for j in range(i, 6)]


def _pose_covariance(est: PositionEstimate) -> np.ndarray:
    cov6 = np.zeros((6, 6))
    cov6[:3, :3] = np.asarray(est.cov_pos_ned_m2, dtype=float)
    # roll/pitch come from the IMU (well known); yaw from the filter or unknown (pi^2).
    cov6[3, 3] = cov6[4, 4] = math.radians(2.0) ** 2
    # the autopilot's own yaw handed back (est.echoed) is no measurement: unknown (pi^2)
    cov6[5, 5] = est.sigma_yaw_rad ** 2 if est.yaw_rad is not None and ECHO_YAW not in est.echoed else math.pi ** 2
    return cov6


def vision_position_estimate_fields(est: PositionEstimate, reset_counter: int) -> dict:
    """VISION_POSITION_ESTIMATE (102): NED metres from the EKF origin announced with
    SET_GPS_GLOBAL_ORIGIN, ``usec`` on our monotonic clock (µs), the 6x6 pose covariance's upper
    triangle (21 values, row-major), ``reset_counter`` (mod 256) bumped on relocalisation jumps."""
    x, y, z = (float(v) for v in est.pos_ned_m)
    return {
        "usec": int(est.t_boot_us),
        "x": x, "y": y, "z": z,
        "roll": float(est.roll_rad), "pitch": float(est.pitch_rad),
        "yaw": float(units.wrap_pi(est.yaw_rad)) if est.yaw_rad is not None else 0.0,
        "covariance": _upper_triangle(_pose_covariance(est)),
        "reset_counter": int(reset_counter) % 256,
    }


def odometry_fields(est: PositionEstimate, reset_counter: int, quality_pct: int = 100) -> dict:
    """ODOMETRY (331) as ArduPilot accepts it: frame_id 20 (MAV_FRAME_LOCAL_FRD), child_frame_id
    12 (MAV_FRAME_BODY_FRD), velocity in the body frame. Needs a velocity: without one, send
    VISION_POSITION_ESTIMATE instead (``ValueError`` here rather than NaN on the wire)."""
    if est.vel_ned_mps is None:
        raise ValueError("ODOMETRY needs a velocity; send VISION_POSITION_ESTIMATE when there is none")
    if not 0 <= quality_pct <= 100:
        raise ValueError(f"quality_pct must be 0..100, got {quality_pct}")
    yaw = est.yaw_rad if est.yaw_rad is not None else 0.0
    R = R_ned_from_body_euler(est.roll_rad, est.pitch_rad, yaw)
    v_body = R.T @ np.asarray(est.vel_ned_mps, dtype=float)
    cov_v = np.zeros((6, 6))
    cov_v[:3, :3] = R.T @ np.asarray(est.cov_vel_ned_m2ps2, dtype=float) @ R
    cov_v[3:, 3:] = np.eye(3) * math.radians(5.0) ** 2
    x, y, z = (float(v) for v in est.pos_ned_m)
    return {
        "time_usec": int(est.t_boot_us),
        "frame_id": MAV_FRAME_LOCAL_FRD,
        "child_frame_id": MAV_FRAME_BODY_FRD,
        "x": x, "y": y, "z": z,
        "q": [float(c) for c in quat_from_euler(est.roll_rad, est.pitch_rad, yaw)],
        "vx": float(v_body[0]), "vy": float(v_body[1]), "vz": float(v_body[2]),
        "rollspeed": 0.0, "pitchspeed": 0.0, "yawspeed": 0.0,
        "pose_covariance": _upper_triangle(_pose_covariance(est)),
        "velocity_covariance": _upper_triangle(cov_v),
        "reset_counter": int(reset_counter) % 256,
        "estimator_type": MAV_ESTIMATOR_TYPE_VISION,
        "quality": int(quality_pct),
    }


def set_gps_global_origin_fields(target_system: int, lat_deg: float, lon_deg: float, alt_amsl_m: float,
                                 t_boot_us: int) -> dict:
    """SET_GPS_GLOBAL_ORIGIN (48): once, before the first vision estimate (it cannot be moved)."""
    require_finite(lat_deg=lat_deg, lon_deg=lon_deg, alt_amsl_m=alt_amsl_m)
    return {
        "target_system": int(target_system),
        "latitude": units.degE7_from_deg(lat_deg),
        "longitude": units.degE7_from_deg(lon_deg),
        "altitude": units.mm_from_m(alt_amsl_m),
        "time_usec": int(t_boot_us),
    }


def all_finite(fields: dict) -> bool:
    """True when no float in a MAVLink field dict (scalars and arrays) is NaN or infinite."""
    for v in fields.values():
        for x in v if isinstance(v, (list, tuple)) else [v]:
            if isinstance(x, float) and not math.isfinite(x):
                return False
    return True


class AutopilotFeed:
    """One estimate per :meth:`publish` to an autopilot's EKF, in the configured ``mode``:
    ``gps_input``, ``vision`` (VISION_POSITION_ESTIMATE after SET_GPS_GLOBAL_ORIGIN), ``odometry``
    (ODOMETRY frame 20 / child 12, which ArduPilot prefers; an estimate without a velocity goes
    out as VISION_POSITION_ESTIMATE) or ``none``. Both processes feed their autopilot with it.

    ``send(name, fields)`` is the link adapter (the I/O lives there); it returns False when the
    message did not go out (None or True: sent). A field set with a NaN / infinity is refused and
    counted (``refused``), never sent; the origin counts as announced only once it went out, and
    :meth:`reset` (the autopilot rebooted: its EKF lost the origin) announces it again."""

    def __init__(self, send, mode: str, target_system: int, satellites_visible: int = 10, gps_id: int = 0,
                 send_yaw: bool = True, withhold_vision_when_lost: bool = False) -> None:
        self._send = send
        self.mode = mode
        self.target_system = target_system
        self.gps_config = GpsInputConfig(satellites_visible=satellites_visible, gps_id=gps_id, send_yaw=send_yaw)
        self.withhold_vision_when_lost = withhold_vision_when_lost
        """ArduPilot ignores the covariance of VISION_POSITION_ESTIMATE / ODOMETRY (measured on 4.7
        SITL: used at full weight at a 9-14 m sigma): with this, nothing is sent while the estimate is
        LOST, and the first estimate after it bumps ``reset_counter`` (the position may have jumped)."""
        self.withheld = 0
        self._reset_offset = 0
        self._was_withheld = False
        self.origin_sent = False
        self.sent = 0
        self.refused = 0

    def reset(self) -> None:
        """After an autopilot reboot its EKF has no origin any more."""
        self.origin_sent = False

    def _checked_send(self, name: str, fields: dict) -> bool:
        if not all_finite(fields):
            self.refused += 1
            log.error("%s with a non-finite field not sent: %s", name, fields)
            return False
        if self._send(name, fields) is False:
            return False
        self.sent += 1
        return True

    def publish(self, est: PositionEstimate, origin, reset_counter: int = 0) -> None:
        """``origin``: the local frame's origin (lat_deg, lon_deg, alt_m attributes) announced for
        the vision modes; ``reset_counter``: increments on relocalisation jumps."""
        if self.mode == "gps_input":
            try:
                fields = gps_input_fields(est, self.gps_config)
            except ValueError as exc:  # a bad estimate must not stop the loop: refused, counted, said once
                self.refused += 1
                if self.refused == 1:
                    log.error("GPS_INPUT not sent: %s (logged once; counted in refused)", exc)
                return
            self._checked_send("GPS_INPUT", fields)
            return
        if self.mode not in ("vision", "odometry"):
            return
        if self.withhold_vision_when_lost and est.health is FixHealth.LOST:
            self.withheld += 1
            self._was_withheld = True
            return
        if self._was_withheld:
            self._was_withheld = False
            self._reset_offset += 1
        reset_counter += self._reset_offset
        if not self.origin_sent:
            self.origin_sent = self._checked_send("SET_GPS_GLOBAL_ORIGIN", set_gps_global_origin_fields(
                self.target_system, origin.lat_deg, origin.lon_deg, origin.alt_m, est.t_boot_us))
            if not self.origin_sent:
                return
        if self.mode == "odometry" and est.vel_ned_mps is not None:
            self._checked_send("ODOMETRY", odometry_fields(est, reset_counter))
        else:
            self._checked_send("VISION_POSITION_ESTIMATE", vision_position_estimate_fields(est, reset_counter))
