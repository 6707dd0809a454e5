"""The link to the UAV: FOLLOW_TARGET out (our position, velocity, acceleration, attitude and rates:
the UAV's Eq. 16-18 need them), CAMERA_TRACKING_GEO_STATUS in (the UAV's estimate of where we are:
the heterogeneous fallback of the paper's Fig. 14 when our own scene is hidden).

This is a MAVLink boundary: units are converted here, once (degE7 <-> deg, FOLLOW_TARGET's
timestamp in ms), and every incoming field the estimator uses is checked (NaN, ranges, the
tracking-status flags). Builders return dicts of MAVLink fields named as in the XML.
"""

from __future__ import annotations

import math

import numpy as np

from ground.uav_fusion import UavFix
from shared.geometry import units
from shared.geometry.rotations import quat_from_euler
from shared.mavlink.autopilot_feed import FixHealth, PositionEstimate
from shared.mavlink.mavlink_decode import (
    CAMERA_TRACKING_STATUS_FLAGS_ACTIVE,
    CAMERA_TRACKING_STATUS_FLAGS_COASTING,
    CAMERA_TRACKING_STATUS_FLAGS_ERROR,
    FOLLOW_ACCEL,
    FOLLOW_ATT_RATES,
    FOLLOW_POS,
    FOLLOW_VEL,
    Rejected,
)


def follow_target_fields(est: PositionEstimate, accel_ned_mps2, rates_frd_rad_s, t_boot_s: float,
                         ground_alt_amsl_m: float) -> dict:
    """FOLLOW_TARGET (144) for the UAV companion: position of the vehicle's ground reference point
    (lat/lon degE7, ``alt`` = the ground's altitude AMSL, m: the companion takes the UAV's height
    above it), NED velocity (m/s) and acceleration (m/s^2), attitude quaternion (w, x, y, z) and
    body rates (rad/s), ``position_cov`` (N, E, D variances, m^2), ``timestamp`` in ms of our boot
    clock. ``est_capabilities`` = position | velocity | acceleration | attitude+rates, each bit
    only for what is known: ``accel_ned_mps2`` / ``rates_frd_rad_s`` None (the IMU is silent), no
    velocity or no heading in ``est`` -> that bit cleared and its fields zeros."""
    acc = None if accel_ned_mps2 is None else [float(a) for a in accel_ned_mps2]
    rates = None if rates_frd_rad_s is None else [float(r) for r in rates_frd_rad_s]
    if not all(math.isfinite(v) for v in (acc or []) + (rates or [])):
        raise ValueError("non-finite acceleration or rates: FOLLOW_TARGET not built")
    q = quat_from_euler(est.roll_rad, est.pitch_rad, 0.0 if est.yaw_rad is None else est.yaw_rad)
    cov = np.asarray(est.cov_pos_ned_m2, float)
    v = est.vel_ned_mps or (0.0, 0.0, 0.0)
    caps = FOLLOW_POS | (FOLLOW_VEL if est.vel_ned_mps is not None else 0) | (FOLLOW_ACCEL if acc is not None else 0)
    if rates is not None and est.yaw_rad is not None:
        caps |= FOLLOW_ATT_RATES
    acc = acc if acc is not None else [0.0, 0.0, 0.0]
    rates = rates if rates is not None else [0.0, 0.0, 0.0]
    return {"timestamp": int(round(t_boot_s * 1000.0)), "est_capabilities": caps,
            "lat": units.degE7_from_deg(est.lat_deg), "lon": units.degE7_from_deg(est.lon_deg),
            "alt": float(ground_alt_amsl_m), "vel": [float(c) for c in v], "acc": acc,
            "attitude_q": [float(c) for c in q], "rates": rates,
            "position_cov": [float(cov[0, 0]), float(cov[1, 1]), float(cov[2, 2])], "custom_state": 0}


def should_send_follow_target(est: PositionEstimate | None) -> bool:
    """Only a position we stand behind: never before the first fix, never when lost (the UAV may
    position itself from it)."""
    return est is not None and est.health is not FixHealth.LOST


def decode_camera_tracking_geo_status(msg, t_rx_s: float) -> UavFix:
    """CAMERA_TRACKING_GEO_STATUS (276) -> :class:`UavFix` (deg, m, m/s), or :class:`Rejected`.

    Refused: tracking not active or in error, NaN in the fields used, lat/lon out of range or
    0/0, a non-positive or NaN horizontal accuracy (an estimate without an accuracy cannot be
    weighed). Velocity is used only when it and its accuracy are finite. The COASTING flag is
    carried (:attr:`UavFix.coasting`): the estimator does not fuse such a fix."""
    status = int(msg.tracking_status)
    if not status & CAMERA_TRACKING_STATUS_FLAGS_ACTIVE or status & CAMERA_TRACKING_STATUS_FLAGS_ERROR:
        raise Rejected("CAMERA_TRACKING_GEO_STATUS.inactive", f"tracking_status {status}: not tracking")
    lat, lon = units.deg_from_degE7(msg.lat), units.deg_from_degE7(msg.lon)
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0) or (msg.lat == 0 and msg.lon == 0):
        raise Rejected("CAMERA_TRACKING_GEO_STATUS.range", f"lat/lon {lat}, {lon} deg")
    h_acc = float(msg.h_acc)
    if not (math.isfinite(h_acc) and h_acc > 0):
        raise Rejected("CAMERA_TRACKING_GEO_STATUS.accuracy", f"h_acc = {msg.h_acc!r}")
    vel = (float(msg.vel_n), float(msg.vel_e))
    vel_acc = float(msg.vel_acc)
    if not (all(math.isfinite(c) for c in vel) and math.isfinite(vel_acc) and vel_acc > 0):
        vel, vel_acc = None, None
    return UavFix(t_rx_s, lat, lon, h_acc, vel, vel_acc, bool(status & CAMERA_TRACKING_STATUS_FLAGS_COASTING))
