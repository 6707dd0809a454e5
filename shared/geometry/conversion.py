"""Position conversion between the two vehicles: Eq. 16 (static), Eq. 17-18 (moving), the
general ray / ground-plane intersection, and the analytic sensitivity of Eq. 16.

Frames and conventions: local NED (x North, y East, z Down) or its horizontal part (N, E) for
Eq. 16, or ENU (E, N) where the name says so; gimbal yaw clockwise from North, gimbal pitch from
the horizon, negative looking down (MAVLink), so the paper's depression angle is ``-pitch``.
The ground is a horizontal plane; its height is always an explicit argument (the "height
datum"): ``height_above_ground_m`` is the UAV's height above the plane the target stands on,
i.e. ``uav_alt_m - ground_alt_m`` in one common datum (both AMSL, or both relative to home).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.geometry.camera import CameraIntrinsics, ray_ned_from_pixel
from shared.geometry.geodesy import GeodeticOrigin, enu_from_geodetic, geodetic_from_enu
from shared.geometry.units import GRAVITY_MPS2
from shared.geometry.validation import as_vector, require_finite, require_positive

G_NED_MPS2 = np.array([0.0, 0.0, GRAVITY_MPS2])
"""Gravity in NED (points down, +z)."""

MIN_DEPRESSION_RAD = 1e-6
"""Lines of sight less than this below the horizon never reach the ground plane."""


class NoGroundIntersection(ValueError):
    """The line of sight is at or above the horizon (or the plane is above the camera):
    it does not hit the ground, so there is no position, not a huge number."""


def height_above_ground_m(uav_alt_m: float, ground_alt_m: float) -> float:
    """The UAV's height above the ground plane (m): ``uav_alt_m - ground_alt_m``, both in the
    same datum (AMSL, ellipsoid, or relative to home). Must be > 0."""
    require_finite(uav_alt_m=uav_alt_m, ground_alt_m=ground_alt_m)
    h = uav_alt_m - ground_alt_m
    if h <= 0:
        raise NoGroundIntersection(
            f"UAV at {uav_alt_m:.2f} m is not above the ground plane at {ground_alt_m:.2f} m")
    return h


def _depression_rad(gimbal_pitch_rad: float) -> float:
    depression = -gimbal_pitch_rad
    if depression <= MIN_DEPRESSION_RAD:
        raise NoGroundIntersection(
            f"gimbal pitch {math.degrees(gimbal_pitch_rad):.3f} deg is at or above the horizon: "
            "the line of sight has no ground intersection")
    if depression > math.pi / 2 + 1e-9:
        raise ValueError(f"gimbal_pitch_rad must be >= -pi/2 (straight down), got {gimbal_pitch_rad}")
    return depression


def horizontal_range_m(height_above_ground_m_: float, gimbal_pitch_rad: float) -> float:
    """Eq. 16's range: ground distance (m) from the UAV's nadir to the point on the boresight,
    ``h * cot(theta_p)`` with theta_p = -pitch the depression angle (rad), h > 0 in m.
    Raises :class:`NoGroundIntersection` for a line of sight at or above the horizon."""
    require_positive(height_above_ground_m=height_above_ground_m_)
    require_finite(gimbal_pitch_rad=gimbal_pitch_rad)
    depression = _depression_rad(gimbal_pitch_rad)
    return height_above_ground_m_ * math.cos(depression) / math.sin(depression)


def target_ne_from_uav(uav_ne_m, gimbal_yaw_rad: float, gimbal_pitch_rad: float,
                       height_above_ground_m_: float) -> np.ndarray:
    """Eq. 16, target from UAV: ``M1 = M2 + h cot(theta_p) [cos yaw, sin yaw]`` in (N, E) metres.

    Args:
        uav_ne_m: UAV horizontal position (North, East), m, local frame.
        gimbal_yaw_rad: earth-frame boresight azimuth, clockwise from North, rad.
        gimbal_pitch_rad: boresight elevation, negative below the horizon, rad.
        height_above_ground_m_: UAV height above the target's ground plane, m (> 0).

    In the paper's (x East, y North) this is ``+ range [sin yaw, cos yaw]``: the target is
    *ahead* of the UAV along the line of sight. The paper prints a single "+" for the UAV
    from the target, which is wrong in sign for that direction (see :func:`uav_ne_from_target`).
    """
    uav = as_vector("uav_ne_m", uav_ne_m, 2)
    require_finite(gimbal_yaw_rad=gimbal_yaw_rad)
    rng = horizontal_range_m(height_above_ground_m_, gimbal_pitch_rad)
    return uav + rng * np.array([math.cos(gimbal_yaw_rad), math.sin(gimbal_yaw_rad)])


def uav_ne_from_target(target_ne_m, gimbal_yaw_rad: float, gimbal_pitch_rad: float,
                       height_above_ground_m_: float) -> np.ndarray:
    """Eq. 16, UAV from target: ``M2 = M1 - h cot(theta_p) [cos yaw, sin yaw]`` in (N, E) m.

    Same arguments as :func:`target_ne_from_uav`, with the target's (N, E) position given. This
    is the direction that positions the UAV from a ground vehicle that has a scene fix.
    """
    tgt = as_vector("target_ne_m", target_ne_m, 2)
    require_finite(gimbal_yaw_rad=gimbal_yaw_rad)
    rng = horizontal_range_m(height_above_ground_m_, gimbal_pitch_rad)
    return tgt - rng * np.array([math.cos(gimbal_yaw_rad), math.sin(gimbal_yaw_rad)])


def target_geodetic_from_uav(uav_lat_deg: float, uav_lon_deg: float, uav_alt_m: float,
                             ground_alt_m: float, gimbal_yaw_rad: float,
                             gimbal_pitch_rad: float) -> tuple[float, float, float]:
    """Eq. 16 on WGS84: the ground point on the boresight, (lat_deg, lon_deg, ground_alt_m).

    ``uav_alt_m`` and ``ground_alt_m`` share one datum (e.g. both AMSL). Computed in a local
    tangent plane at the UAV, so it is exact for the flat-ground model at any range.
    """
    h = height_above_ground_m(uav_alt_m, ground_alt_m)
    origin = GeodeticOrigin(uav_lat_deg, uav_lon_deg, ground_alt_m)
    n, e = target_ne_from_uav([0.0, 0.0], gimbal_yaw_rad, gimbal_pitch_rad, h)
    lat, lon, _ = geodetic_from_enu([e, n, 0.0], origin)
    return float(lat), float(lon), float(ground_alt_m)


def uav_geodetic_from_target(target_lat_deg: float, target_lon_deg: float, ground_alt_m: float,
                             uav_alt_m: float, gimbal_yaw_rad: float,
                             gimbal_pitch_rad: float) -> tuple[float, float, float]:
    """Eq. 16 on WGS84, the other direction: the UAV's (lat_deg, lon_deg, uav_alt_m) from the
    target's position on the ground and the UAV's own height (same datum as ``ground_alt_m``).

    The gimbal yaw is measured from North *at the UAV*, which differs from North at the target
    by the meridian convergence (~1 mm per 100 m of range at mid latitudes). So the first
    estimate, made in the target's tangent plane, is refined until
    :func:`target_geodetic_from_uav` of the result returns the target (exact inverse).
    """
    h = height_above_ground_m(uav_alt_m, ground_alt_m)
    origin = GeodeticOrigin(target_lat_deg, target_lon_deg, ground_alt_m)
    n, e = uav_ne_from_target([0.0, 0.0], gimbal_yaw_rad, gimbal_pitch_rad, h)
    guess_en = np.array([e, n])
    for _ in range(3):
        lat, lon, _ = geodetic_from_enu([guess_en[0], guess_en[1], 0.0], origin)
        tlat, tlon, _ = target_geodetic_from_uav(float(lat), float(lon), uav_alt_m, ground_alt_m,
                                                 gimbal_yaw_rad, gimbal_pitch_rad)
        miss = enu_from_geodetic(tlat, tlon, ground_alt_m, origin)[:2]
        guess_en = guess_en - miss
        if float(np.hypot(*miss)) < 1e-6:
            break
    lat, lon, _ = geodetic_from_enu([guess_en[0], guess_en[1], 0.0], origin)
    return float(lat), float(lon), float(uav_alt_m)


def ray_ground_intersection_ned(origin_ned_m, direction_ned, ground_down_m: float) -> np.ndarray:
    """Intersection (NED, m) of the ray ``origin + s * direction`` (s > 0) with the horizontal
    plane ``z = ground_down_m`` (NED down coordinate of the ground).

    Raises :class:`NoGroundIntersection` when the ray points at or above the horizon or the
    plane is not below the origin.
    """
    o = as_vector("origin_ned_m", origin_ned_m, 3)
    d = as_vector("direction_ned", direction_ned, 3)
    require_finite(ground_down_m=ground_down_m)
    norm = float(np.linalg.norm(d))
    if norm == 0.0:
        raise ValueError("direction_ned is the zero vector")
    d = d / norm
    depth_m = ground_down_m - o[2]
    if depth_m <= 0:
        raise NoGroundIntersection(f"ground plane (down {ground_down_m:.2f} m) is not below the camera "
                                   f"(down {o[2]:.2f} m)")
    if d[2] <= math.sin(MIN_DEPRESSION_RAD):
        raise NoGroundIntersection("line of sight at or above the horizon: no ground intersection")
    return o + d * (depth_m / d[2])


def ground_point_from_pixel(u_px: float, v_px: float, intrinsics: CameraIntrinsics,
                            camera_ned_m, gimbal_yaw_rad: float, gimbal_pitch_rad: float,
                            gimbal_roll_rad: float, ground_down_m: float) -> np.ndarray:
    """Eq. 13-16 for a general pixel: the ground point (NED, m) seen at pixel (u, v) by a camera
    at ``camera_ned_m`` on a gimbal at the earth-frame angles given (rad). Reduces to Eq. 16
    at the principal point."""
    ray = ray_ned_from_pixel(u_px, v_px, intrinsics, gimbal_yaw_rad, gimbal_pitch_rad, gimbal_roll_rad)
    return ray_ground_intersection_ned(camera_ned_m, ray, ground_down_m)


def relative_position_ned_from_look(gimbal_yaw_rad: float, gimbal_pitch_rad: float,
                                    height_above_ground_m_: float) -> np.ndarray:
    """Eq. 16 as a relative vector: r = p_target - p_UAV in NED (m) for a gimbal locked on the
    target: (range cos yaw, range sin yaw, +h)."""
    n, e = target_ne_from_uav([0.0, 0.0], gimbal_yaw_rad, gimbal_pitch_rad, height_above_ground_m_)
    return np.array([n, e, height_above_ground_m_])


# --- Eq. 17-18: moving vehicles -------------------------------------------------------------

def accel_ned_from_imu(specific_force_body_mps2, R_ned_from_body) -> np.ndarray:
    """Kinematic acceleration in NED (m/s^2) from an accelerometer's specific force in the body
    frame (FRD, m/s^2): ``a = R_ned_from_body @ f + g``. At rest, f = (0, 0, -g) gives 0.
    Accepts f of shape (3,) with R (3, 3), or (N, 3) with R (N, 3, 3)."""
    f = as_vector("specific_force_body_mps2", specific_force_body_mps2, 3)
    R = np.asarray(R_ned_from_body, dtype=float)
    require_finite(R_ned_from_body=R)
    return np.einsum("...ij,...j->...i", R, f) + G_NED_MPS2


# --- Sensitivity of Eq. 16 -------------------------------------------------------------------

@dataclass(frozen=True)
class Eq16Sensitivity:
    """First-order sensitivity of Eq. 16 at one geometry.

    ``range_m``: horizontal range; ``drange_ddepression_m_per_rad`` = -h / sin^2(theta_p);
    ``drange_dheight_m_per_m`` = cot(theta_p); ``dcross_dyaw_m_per_rad`` = range (a yaw error
    moves the point sideways by range * d_yaw)."""

    range_m: float
    drange_ddepression_m_per_rad: float
    drange_dheight_m_per_m: float
    dcross_dyaw_m_per_rad: float


def eq16_sensitivity(height_above_ground_m_: float, depression_rad: float) -> Eq16Sensitivity:
    """Analytic partial derivatives of Eq. 16 at height h (m) and depression theta_p (rad,
    positive below the horizon, in (0, pi/2])."""
    require_positive(height_above_ground_m=height_above_ground_m_, depression_rad=depression_rad)
    rng = horizontal_range_m(height_above_ground_m_, -depression_rad)
    s = math.sin(depression_rad)
    return Eq16Sensitivity(
        range_m=rng,
        drange_ddepression_m_per_rad=-height_above_ground_m_ / (s * s),
        drange_dheight_m_per_m=math.cos(depression_rad) / s,
        dcross_dyaw_m_per_rad=rng,
    )


@dataclass(frozen=True)
class Eq16Error:
    """1-sigma horizontal error of Eq. 16 (m): along the line of sight (from pitch and height
    errors), across it (from yaw error), and the root-sum-square total."""

    along_m: float
    cross_m: float
    total_m: float


def eq16_position_error_m(height_above_ground_m_: float, depression_rad: float, sigma_pitch_rad: float,
                          sigma_yaw_rad: float, sigma_height_m: float) -> Eq16Error:
    """Propagate independent 1-sigma errors of gimbal pitch (rad), yaw (rad) and height (m)
    through Eq. 16 to first order."""
    require_finite(sigma_pitch_rad=sigma_pitch_rad, sigma_yaw_rad=sigma_yaw_rad,
                   sigma_height_m=sigma_height_m)
    if min(sigma_pitch_rad, sigma_yaw_rad, sigma_height_m) < 0:
        raise ValueError("sigmas must be >= 0")
    sens = eq16_sensitivity(height_above_ground_m_, depression_rad)
    along = math.hypot(sens.drange_ddepression_m_per_rad * sigma_pitch_rad,
                       sens.drange_dheight_m_per_m * sigma_height_m)
    cross = abs(sens.dcross_dyaw_m_per_rad * sigma_yaw_rad)
    return Eq16Error(along, cross, math.hypot(along, cross))


def eq16_sensitivity_table(height_above_ground_m_: float, depressions_rad, sigma_pitch_rad: float,
                           sigma_yaw_rad: float, sigma_height_m: float) -> list[dict]:
    """Rows for the accuracy report: per depression angle, the range and the error each 1-sigma
    input error causes (m), plus the total."""
    rows = []
    for dep in np.atleast_1d(np.asarray(depressions_rad, dtype=float)):
        sens = eq16_sensitivity(height_above_ground_m_, float(dep))
        err = eq16_position_error_m(height_above_ground_m_, float(dep), sigma_pitch_rad, sigma_yaw_rad,
                                    sigma_height_m)
        rows.append({
            "depression_rad": float(dep),
            "range_m": sens.range_m,
            "err_from_pitch_m": abs(sens.drange_ddepression_m_per_rad) * sigma_pitch_rad,
            "err_from_yaw_m": sens.dcross_dyaw_m_per_rad * sigma_yaw_rad,
            "err_from_height_m": abs(sens.drange_dheight_m_per_m) * sigma_height_m,
            "total_m": err.total_m,
        })
    return rows
