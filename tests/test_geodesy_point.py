"""One point's ENU / NED -> geodetic (``shared.geometry.geodesy``, issue #25) is pymap3d's
``enu2geodetic`` bit for bit: random origins and offsets of every scale, and the edge cases of
its ``ecef2geodetic`` (the poles, the equator, the Earth's centre and axis, inside the ellipsoid,
signed zeros); several points still go through pymap3d; non-finite input still fails loudly."""

from __future__ import annotations

import math
import struct

import numpy as np
import pymap3d
import pytest

from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_enu, geodetic_from_ned


def _bits(values) -> bytes:
    return struct.pack("<3d", *(float(v) for v in values))


def _pymap3d(enu, origin: GeodeticOrigin) -> tuple:
    """What ``geodetic_from_enu`` returned before (pymap3d on the point's 0-d components)."""
    enu = np.asarray(enu, dtype=float)
    lat, lon, alt = pymap3d.enu2geodetic(enu[..., 0], enu[..., 1], enu[..., 2],
                                         origin.lat_deg, origin.lon_deg, origin.alt_m)
    return float(lat), float(lon), float(alt)


def _cases(rng: np.random.Generator):
    for _ in range(30000):
        origin = GeodeticOrigin(float(rng.uniform(-90, 90)), float(rng.uniform(-180, 360)),
                                float(rng.uniform(-500, 9000)))
        enu = rng.standard_normal(3) * 10.0 ** rng.uniform(-3, 7)
        yield enu, origin
    for _ in range(3000):  # the companion's case: a few hundred m around a camera near Canberra
        origin = GeodeticOrigin(float(rng.uniform(-35.4, -35.3)), float(rng.uniform(149.1, 149.2)),
                                float(rng.uniform(550, 700)))
        yield rng.uniform(-500, 500, 3) * np.array([1.0, 1.0, 0.2]), origin
    h = 6378137.0
    for lat in (90.0, -90.0, 0.0, 89.999999, -0.0, 45.0):
        for lon in (0.0, -0.0, 180.0, -180.0, 90.0, 360.0):
            for alt in (0.0, -0.0, 100.0, -h, -6356752.31424518, -7e6):
                origin = GeodeticOrigin(lat, lon, alt)
                for enu in ([0.0, 0.0, 0.0], [-0.0, -0.0, -0.0], [0.0, 0.0, -h], [1e-9, -1e-9, 0.0],
                            [0.0, 0.0, 1e-12], [3.0, -4.0, -100.0]):
                    yield np.array(enu), origin
    origin = GeodeticOrigin(0.0, 0.0, 0.0)  # to the Earth's centre and along its axis
    for d in (6378137.0, 6378137.0 - 1e-9, 6378137.0 + 1e-7, 6378137.0 - 1e-3):
        for north in (0.0, 1e-9, 6356752.31424518, -6356752.31424518, 1e3):
            yield np.array([0.0, north, -d]), origin


def test_one_point_is_pymap3d_to_the_bit():
    rng = np.random.default_rng(25)
    n = 0
    with np.errstate(all="ignore"):  # pymap3d warns on its own at the Earth's centre
        for enu, origin in _cases(rng):
            old = _pymap3d(enu, origin)
            new = geodetic_from_enu(enu, origin)
            assert all(type(v) is float for v in new)
            assert _bits(new) == _bits(old), (enu.tolist(), origin, old, new)
            ned = np.array([enu[1], enu[0], -enu[2]])
            assert _bits(geodetic_from_ned(ned, origin)) == _bits(old)
            n += 1
    assert n > 33000


def test_a_numpy_float_origin_is_the_same_bits():
    rng = np.random.default_rng(7)
    for _ in range(2000):
        lat, lon, alt = (np.float64(v) for v in (rng.uniform(-80, 80), rng.uniform(-180, 180), rng.uniform(0, 900)))
        origin = GeodeticOrigin(lat, lon, alt)
        enu = rng.uniform(-3000, 3000, 3)
        assert _bits(geodetic_from_enu(enu, origin)) == _bits(_pymap3d(enu, origin))


def test_several_points_still_go_through_pymap3d():
    rng = np.random.default_rng(3)
    origin = GeodeticOrigin(-35.36, 149.16, 600.0)
    enu = rng.uniform(-500, 500, (7, 3))
    lat, lon, alt = geodetic_from_enu(enu, origin)
    assert lat.shape == (7,)
    for i in range(7):
        assert _bits((lat[i], lon[i], alt[i])) == _bits(geodetic_from_enu(enu[i], origin))


@pytest.mark.parametrize("bad", [[math.nan, 0.0, 0.0], [0.0, math.inf, 0.0], [0.0, 0.0, -math.inf]])
def test_non_finite_points_fail_loudly(bad):
    origin = GeodeticOrigin(-35.36, 149.16, 600.0)
    with pytest.raises(ValueError, match="enu_m"):
        geodetic_from_enu(np.array(bad), origin)
    with pytest.raises(ValueError, match="enu_m"):
        geodetic_from_ned(bad, origin)
