"""Unit conversions at the MAVLink boundary.

MAVLink carries latitude/longitude in degE7 (int32), altitudes in mm, angles in centidegrees
(cdeg) or degrees, speeds in cm/s. Inside scenefix everything is SI and radians (latitude and
longitude stay in degrees, always named ``*_deg``). Convert once, here, when a message is
decoded or encoded, never in the middle of the math.
"""

from __future__ import annotations

import math

import numpy as np

from shared.geometry.validation import require_finite

TWO_PI = 2.0 * math.pi
GRAVITY_MPS2 = 9.80665
"""Standard gravity (m/s^2): milli-g <-> m/s^2 at the MAVLink boundary, the specific force at rest.
The one definition; everything else imports it."""


def deg_from_degE7(value_degE7):
    """MAVLink degE7 integer (e.g. ``GLOBAL_POSITION_INT.lat``) -> degrees."""
    return value_degE7 * 1e-7


def degE7_from_deg(value_deg):
    """Degrees -> MAVLink degE7 integer, rounded to nearest (1e-7 deg ~ 1.1 cm)."""
    require_finite(value_deg=value_deg)
    if np.ndim(value_deg):
        return np.rint(np.asarray(value_deg, dtype=float) * 1e7).astype(np.int64)
    return int(round(value_deg * 1e7))


def m_from_mm(value_mm):
    """Millimetres (e.g. ``GLOBAL_POSITION_INT.alt``, ``relative_alt``) -> metres."""
    return value_mm * 1e-3


def mm_from_m(value_m):
    """Metres -> integer millimetres, rounded to nearest."""
    require_finite(value_m=value_m)
    if np.ndim(value_m):
        return np.rint(np.asarray(value_m, dtype=float) * 1e3).astype(np.int64)
    return int(round(value_m * 1e3))


def m_from_cm(value_cm):
    """Centimetres (e.g. ``DISTANCE_SENSOR.current_distance``) -> metres."""
    return value_cm * 1e-2


def mps_from_cmps(value_cmps):
    """cm/s (e.g. ``GLOBAL_POSITION_INT.vx``) -> m/s."""
    return value_cmps * 1e-2


def cmps_from_mps(value_mps):
    """m/s -> integer cm/s, rounded to nearest."""
    require_finite(value_mps=value_mps)
    return int(round(value_mps * 1e2))


def rad_from_deg(value_deg):
    """Degrees (config files, MAVLink command params in degrees) -> radians."""
    return value_deg * (math.pi / 180.0)


def deg_from_rad(value_rad):
    """Radians -> degrees."""
    return value_rad * (180.0 / math.pi)


def rad_from_cdeg(value_cdeg):
    """Centidegrees (e.g. ``GLOBAL_POSITION_INT.hdg``, ``GPS_INPUT.yaw``) -> radians."""
    return value_cdeg * (math.pi / 18000.0)


def cdeg_from_rad(value_rad):
    """Radians -> integer centidegrees, rounded to nearest."""
    require_finite(value_rad=value_rad)
    return int(round(value_rad * 18000.0 / math.pi))


def wrap_pi(angle_rad):
    """Wrap an angle to [-pi, pi)."""
    return (angle_rad + math.pi) % TWO_PI - math.pi


def wrap_2pi(angle_rad):
    """Wrap an angle to [0, 2*pi) (headings, clockwise from North)."""
    wrapped = np.mod(angle_rad, TWO_PI)
    # np.mod can return exactly 2*pi for tiny negative inputs due to rounding.
    if np.ndim(wrapped):
        wrapped = np.where(wrapped >= TWO_PI, 0.0, wrapped)
        return wrapped
    wrapped = float(wrapped)
    return 0.0 if wrapped >= TWO_PI else wrapped


def heading_rad_from_deg(heading_deg: float) -> float:
    """A heading in degrees, any value, -> radians in [0, 2*pi). NaN/inf raise ValueError."""
    require_finite(heading_deg=heading_deg)
    return wrap_2pi(rad_from_deg(heading_deg))
