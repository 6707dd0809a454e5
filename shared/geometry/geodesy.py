"""Geodesy with an explicit origin: WGS84 geodetic <-> local ENU / NED (via pymap3d).

The local tangent plane is always anchored at a named :class:`GeodeticOrigin`; there is no
hidden global origin. ENU: x East, y North, z Up. NED: x North, y East, z Down. Heights are
WGS84 ellipsoidal unless the caller's datum says otherwise; for the local plane only the
difference to the origin's height matters, so AMSL heights work as long as origin and point use
the same datum (the caller's responsibility, named in every argument).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d

from shared.geometry.validation import require_finite

ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""Rotation taking an NED vector to ENU (its own inverse)."""


@dataclass(frozen=True)
class GeodeticOrigin:
    """Anchor of a local tangent plane: WGS84 latitude/longitude (deg) and height (m)."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        require_finite(lat_deg=self.lat_deg, lon_deg=self.lon_deg, alt_m=self.alt_m)
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"lat_deg must be within [-90, 90], got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 360.0:
            raise ValueError(f"lon_deg must be within [-180, 360], got {self.lon_deg}")


def _check_latlon(lat_deg, lon_deg) -> None:
    if not np.all(np.abs(np.asarray(lat_deg, dtype=float)) <= 90.0):
        raise ValueError(f"lat_deg must be within [-90, 90], got {lat_deg!r}")
    if not np.all(np.abs(np.asarray(lon_deg, dtype=float)) <= 360.0):
        raise ValueError(f"lon_deg must be within [-360, 360], got {lon_deg!r}")


def enu_from_geodetic(lat_deg, lon_deg, alt_m, origin: GeodeticOrigin) -> np.ndarray:
    """WGS84 (deg, deg, m) -> local ENU (m) around ``origin``. Returns shape (..., 3)."""
    require_finite(lat_deg=lat_deg, lon_deg=lon_deg, alt_m=alt_m)
    _check_latlon(lat_deg, lon_deg)
    e, n, u = pymap3d.geodetic2enu(lat_deg, lon_deg, alt_m, origin.lat_deg, origin.lon_deg, origin.alt_m)
    return np.stack(np.broadcast_arrays(e, n, u), axis=-1).astype(float)


def geodetic_from_enu(enu_m, origin: GeodeticOrigin) -> tuple:
    """Local ENU (m, shape (..., 3)) around ``origin`` -> WGS84 (lat_deg, lon_deg, alt_m).
    One point (shape (3,)): :func:`_enu2geodetic_point`, pymap3d's arithmetic without its array
    handling (the same bits); several: pymap3d itself."""
    enu = np.asarray(enu_m, dtype=float)
    require_finite(enu_m=enu)
    if enu.shape == (3,):
        e, n, u = enu.tolist()
        return _enu2geodetic_point(e, n, u, origin.lat_deg, origin.lon_deg, origin.alt_m)
    lat, lon, alt = pymap3d.enu2geodetic(enu[..., 0], enu[..., 1], enu[..., 2],
                                         origin.lat_deg, origin.lon_deg, origin.alt_m)
    return _maybe_scalar(lat), _maybe_scalar(lon), _maybe_scalar(alt)


_WGS84 = pymap3d.Ellipsoid.from_name("wgs84")
_A_M, _B_M = _WGS84.semimajor_axis, _WGS84.semiminor_axis
_E_M = np.sqrt(_A_M**2 - _B_M**2)  # pymap3d's linear eccentricity, computed as it computes it
_LIM_PI2 = math.pi / 2 - np.finfo(np.float64).eps


def _enu2geodetic_point(e, n, u, lat0_deg, lon0_deg, h0_m) -> tuple[float, float, float]:
    """``pymap3d.enu2geodetic`` (3.x: ``enu2ecef`` = ``geodetic2ecef`` + ``enu2uvw``, then
    ``ecef2geodetic``, You 2000) of one finite point on WGS84, in degrees, the same operations in
    the same order (issue #25: it was ~200 us of array handling a call, for the FOV status' ground
    point). Kept to pymap3d's bits: its transcendental functions are numpy's (``np.cos`` ...,
    which need not be libm's); a square of one of its 0-d arrays is numpy's ``square`` (``x * x``)
    and of a scalar a ``pow`` (``** 2``, not always ``x * x``); its ``isclose(v, 0)`` is
    ``|v| <= 1e-8``. ``tests/test_geodesy_point.py`` holds it to pymap3d bit for bit."""
    lat0, lon0 = np.radians(lat0_deg), np.radians(lon0_deg)
    clat, slat, clon, slon = np.cos(lat0), np.sin(lat0), np.cos(lon0), np.sin(lon0)
    nu = _A_M**2 / np.hypot(_A_M * clat, _B_M * slat)
    t = clat * u - slat * n
    x = float((nu + h0_m) * clat * clon + (clon * t - slon * e))
    y = float((nu + h0_m) * clat * slon + (slon * t + clon * e))
    z = float((nu * (_B_M / _A_M) ** 2 + h0_m) * slat + (slat * u + clat * n))
    r = math.sqrt(x * x + y * y + z * z)
    r2_e2 = r**2 - _E_M**2
    uu = math.sqrt(0.5 * r2_e2 + 0.5 * np.hypot(r2_e2, 2 * _E_M * z))
    hxy, hue = np.hypot(x, y), np.hypot(uu, _E_M)
    if abs(uu) <= 1e-8 or abs(hxy) <= 1e-8:
        beta = 0.0 if abs(z) <= 1e-8 else (math.pi / 2 if z > 0 else -math.pi / 2)
    else:
        beta = np.arctan(hue / uu * z / hxy)
        beta += ((_B_M * uu - _A_M * hue + _E_M**2) * np.sin(beta)) / (
            _A_M * hue * 1 / np.cos(beta) - _E_M**2 * np.cos(beta))
    lat = np.arctan(_A_M / _B_M * np.tan(beta))
    cos_beta = np.cos(beta)
    if beta >= _LIM_PI2 or beta <= -_LIM_PI2:
        lat, cos_beta = (math.pi / 2 if beta >= _LIM_PI2 else -math.pi / 2), 0.0
    alt = np.hypot(z - _B_M * np.sin(beta), hxy - _A_M * cos_beta)
    if x * x / _A_M**2 + y * y / _A_M**2 + z * z / _B_M**2 < 1:  # inside the ellipsoid
        alt = -alt
    return float(np.degrees(lat)), float(np.degrees(np.arctan2(y, x))), float(alt)


def ned_from_geodetic(lat_deg, lon_deg, alt_m, origin: GeodeticOrigin) -> np.ndarray:
    """WGS84 (deg, deg, m) -> local NED (m) around ``origin``. Returns shape (..., 3)."""
    return ned_from_enu(enu_from_geodetic(lat_deg, lon_deg, alt_m, origin))


def geodetic_from_ned(ned_m, origin: GeodeticOrigin) -> tuple:
    """Local NED (m, shape (..., 3)) around ``origin`` -> WGS84 (lat_deg, lon_deg, alt_m)."""
    return geodetic_from_enu(enu_from_ned(ned_m), origin)


def ned_from_enu(enu):
    """ENU vector(s) (..., 3) -> NED: (N, E, D) = (y, x, -z)."""
    enu = np.asarray(enu, dtype=float)
    return np.stack([enu[..., 1], enu[..., 0], -enu[..., 2]], axis=-1)


def enu_from_ned(ned):
    """NED vector(s) (..., 3) -> ENU: (E, N, U) = (y, x, -z)."""
    ned = np.asarray(ned, dtype=float)
    return np.stack([ned[..., 1], ned[..., 0], -ned[..., 2]], axis=-1)


def _maybe_scalar(x):
    arr = np.asarray(x, dtype=float)
    return float(arr) if arr.ndim == 0 else arr
