"""One vehicle positions the other (the heterogeneous fallback of Eq. 16): from the UAV's gimbal
line of sight, its position and its height above the ground vehicle, a horizontal position with
a covariance derived from the Eq. 16 sensitivity, in either direction.

Inputs are SI samples (see :mod:`shared.mavlink.mavlink_decode`); the line of sight comes from a gimbal
attitude model (:mod:`shared.mavlink.gimbal_models`). Freshness is data: every input carries its time and
a fix is refused when any input is older than allowed. Pure math, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.geometry.accuracy import horizontal_accuracy_m
from shared.geometry.camera import yaw_pitch_from_ned
from shared.geometry.conversion import (
    NoGroundIntersection,
    eq16_position_error_m,
    target_geodetic_from_uav,
    uav_geodetic_from_target,
)
from shared.geometry.validation import as_vector, require_finite, require_positive


class StaleInput(ValueError):
    """An input is older than the freshness limit: no fix from it."""


@dataclass(frozen=True)
class CrossFixNoise:
    """1-sigma errors of the inputs: gimbal pitch and yaw (rad), height (m), and the position of
    the vehicle we start from (m, horizontal)."""

    sigma_pitch_rad: float = math.radians(0.5)
    sigma_yaw_rad: float = math.radians(1.0)
    sigma_height_m: float = 0.5
    sigma_origin_m: float = 0.5

    def __post_init__(self) -> None:
        require_positive(sigma_pitch_rad=self.sigma_pitch_rad, sigma_yaw_rad=self.sigma_yaw_rad,
                         sigma_height_m=self.sigma_height_m, sigma_origin_m=self.sigma_origin_m)


@dataclass(frozen=True)
class CrossFix:
    """A horizontal position (WGS84 deg) with its NE covariance (m^2) and the geometry used."""

    lat_deg: float
    lon_deg: float
    cov_ne_m2: np.ndarray
    range_m: float
    depression_rad: float
    yaw_rad: float

    @property
    def sigma_horizontal_m(self) -> float:
        return horizontal_accuracy_m(self.cov_ne_m2)


def height_above_target_m(relative_alt_m: float, target_alt_rel_home_m: float, range_down_m: float | None = None,
                          R_ned_from_body=None) -> float:
    """The UAV's height above the ground vehicle's ground plane (m), from one stated datum:
    a downward rangefinder when present (its range times the cosine of the body tilt, i.e. the
    vertical component of the body z axis), else the relative altitude above home minus the
    ground's altitude above home."""
    if range_down_m is not None:
        require_positive(range_down_m=range_down_m)
        R = np.eye(3) if R_ned_from_body is None else np.asarray(R_ned_from_body, dtype=float)
        require_finite(R_ned_from_body=R)
        vertical = float(R[2, 2])  # down component of the body z axis
        if vertical < 0.5:
            raise ValueError(f"rangefinder tilted {math.degrees(math.acos(max(-1.0, vertical))):.0f} deg: unusable")
        return range_down_m * vertical
    require_finite(relative_alt_m=relative_alt_m, target_alt_rel_home_m=target_alt_rel_home_m)
    h = relative_alt_m - target_alt_rel_home_m
    if h <= 0:
        raise NoGroundIntersection(f"UAV {relative_alt_m:.2f} m is not above the target's ground "
                                   f"{target_alt_rel_home_m:.2f} m")
    return h


def require_fresh(now_s: float, max_age_s: float, **sample_times_s) -> None:
    """Raise :class:`StaleInput` naming the first input older than ``max_age_s``."""
    for name, t in sample_times_s.items():
        if t is None or now_s - t > max_age_s:
            age = "never received" if t is None else f"{now_s - t:.2f} s old"
            raise StaleInput(f"{name} is {age} (limit {max_age_s:.2f} s): no fix")


def _cov_ne(yaw_rad: float, along_m: float, cross_m: float, origin_m: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    R = np.array([[c, -s], [s, c]])  # (along, cross) -> (N, E)
    return R @ np.diag([along_m ** 2, cross_m ** 2]) @ R.T + np.eye(2) * origin_m ** 2


def _geometry(los_ned, height_m: float, noise: CrossFixNoise) -> tuple[float, float, float, np.ndarray]:
    d = as_vector("los_ned", los_ned, 3)
    yaw, pitch = yaw_pitch_from_ned(d)
    if -pitch <= 0:
        raise NoGroundIntersection("line of sight at or above the horizon: no position")
    err = eq16_position_error_m(height_m, -pitch, noise.sigma_pitch_rad, noise.sigma_yaw_rad, noise.sigma_height_m)
    return yaw, pitch, height_m * math.cos(-pitch) / math.sin(-pitch), _cov_ne(yaw, err.along_m, err.cross_m,
                                                                                 noise.sigma_origin_m)


def target_from_uav(uav_lat_deg: float, uav_lon_deg: float, height_m: float, ground_alt_m: float, los_ned,
                    noise: CrossFixNoise = CrossFixNoise()) -> CrossFix:
    """Eq. 16, ground vehicle from the UAV (the UAV has a fix, the ground vehicle has none).

    ``height_m``: UAV height above the target's ground plane; ``ground_alt_m``: that plane's
    altitude (AMSL or ellipsoidal, as the positions), which fixes the local plane's scale
    (~1 mm per 10 m of range per 100 m of altitude if ignored)."""
    require_positive(height_m=height_m)
    require_finite(ground_alt_m=ground_alt_m)
    yaw, pitch, rng, cov = _geometry(los_ned, height_m, noise)
    lat, lon, _ = target_geodetic_from_uav(uav_lat_deg, uav_lon_deg, ground_alt_m + height_m, ground_alt_m, yaw,
                                           pitch)
    return CrossFix(lat, lon, cov, rng, -pitch, yaw)


def uav_from_target(target_lat_deg: float, target_lon_deg: float, height_m: float, ground_alt_m: float, los_ned,
                    noise: CrossFixNoise = CrossFixNoise()) -> CrossFix:
    """Eq. 16, the UAV from the ground vehicle (the ground vehicle has a scene fix); arguments
    as :func:`target_from_uav`."""
    require_positive(height_m=height_m)
    require_finite(ground_alt_m=ground_alt_m)
    yaw, pitch, rng, cov = _geometry(los_ned, height_m, noise)
    lat, lon, _ = uav_geodetic_from_target(target_lat_deg, target_lon_deg, ground_alt_m, ground_alt_m + height_m,
                                           yaw, pitch)
    return CrossFix(lat, lon, cov, rng, -pitch, yaw)
