"""Geodesy with an explicit origin: WGS84 geodetic <-> local ENU / NED (via pymap3d).

The local tangent plane is always anchored at a named :class:`GeodeticOrigin`; there is no
hidden global origin. ENU: x East, y North, z Up. NED: x North, y East, z Down. Heights are
WGS84 ellipsoidal unless the caller's datum says otherwise; for the local plane only the
difference to the origin's height matters, so AMSL heights work as long as origin and point use
the same datum (the caller's responsibility, named in every argument).
"""

from __future__ import annotations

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
    """Local ENU (m, shape (..., 3)) around ``origin`` -> WGS84 (lat_deg, lon_deg, alt_m)."""
    enu = np.asarray(enu_m, dtype=float)
    require_finite(enu_m=enu)
    lat, lon, alt = pymap3d.enu2geodetic(enu[..., 0], enu[..., 1], enu[..., 2],
                                         origin.lat_deg, origin.lon_deg, origin.alt_m)
    return _maybe_scalar(lat), _maybe_scalar(lon), _maybe_scalar(alt)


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
