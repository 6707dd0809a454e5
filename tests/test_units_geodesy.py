"""MAVLink unit conversions and geodesy round trips (pymap3d with an explicit origin)."""

import math

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.geometry import units
from shared.geometry.geodesy import (
    GeodeticOrigin,
    enu_from_geodetic,
    enu_from_ned,
    geodetic_from_enu,
    geodetic_from_ned,
    ned_from_enu,
    ned_from_geodetic,
)

CMAC = GeodeticOrigin(-35.3632621, 149.1652374, 584.0)


def test_mavlink_units():
    assert units.deg_from_degE7(-353632621) == pytest.approx(-35.3632621, abs=1e-12)
    assert units.degE7_from_deg(149.1652374) == 1491652374
    assert units.m_from_mm(584090) == pytest.approx(584.09)
    assert units.mm_from_m(-1.2345) == -1234
    assert units.rad_from_cdeg(9000) == pytest.approx(math.pi / 2)
    assert units.cdeg_from_rad(math.pi) == 18000
    assert units.mps_from_cmps(-150) == pytest.approx(-1.5)
    assert units.m_from_cm(250) == pytest.approx(2.5)
    assert units.deg_from_rad(units.rad_from_deg(33.0)) == pytest.approx(33.0)
    np.testing.assert_array_equal(units.degE7_from_deg(np.array([1.0, -2.5])), [10000000, -25000000])


def test_heading_normalised_and_nan_rejected():
    assert units.heading_rad_from_deg(370.0) == pytest.approx(math.radians(10))
    assert units.heading_rad_from_deg(-90.0) == pytest.approx(math.radians(270))
    assert units.heading_rad_from_deg(360.0) == 0.0
    assert units.wrap_2pi(-1e-18) < 2 * math.pi
    with pytest.raises(ValueError, match="heading_deg"):
        units.heading_rad_from_deg(float("nan"))
    with pytest.raises(ValueError, match="value_m"):
        units.mm_from_m(float("inf"))
    assert units.wrap_pi(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


@given(st.floats(-5000, 5000), st.floats(-5000, 5000), st.floats(-200, 500))
@settings(max_examples=200, deadline=None)
def test_enu_round_trip_within_1mm(e, n, u):
    lat, lon, alt = geodetic_from_enu([e, n, u], CMAC)
    back = enu_from_geodetic(lat, lon, alt, CMAC)
    assert np.max(np.abs(back - [e, n, u])) < 1e-3


@given(st.floats(-80, 80), st.floats(-179, 179), st.floats(-0.02, 0.02), st.floats(-0.02, 0.02),
       st.floats(-100, 1000))
@settings(max_examples=200, deadline=None)
def test_geodetic_round_trip_within_1mm(lat0, lon0, dlat, dlon, alt):
    origin = GeodeticOrigin(lat0, lon0, 10.0)
    enu = enu_from_geodetic(lat0 + dlat, lon0 + dlon, alt, origin)
    lat, lon, alt2 = geodetic_from_enu(enu, origin)
    back = enu_from_geodetic(lat, lon, alt2, origin)
    assert np.max(np.abs(back - enu)) < 1e-3
    assert abs(alt2 - alt) < 1e-3


def test_enu_against_independent_small_angle_formula():
    # 0.001 deg of latitude north of the origin ~ 110.9 m at -35 deg (WGS84 meridian arc).
    enu = enu_from_geodetic(CMAC.lat_deg + 0.001, CMAC.lon_deg, CMAC.alt_m, CMAC)
    assert enu[0] == pytest.approx(0.0, abs=1e-6)
    assert enu[1] == pytest.approx(110.93, abs=0.05)
    # east: 0.001 deg lon ~ 111.32 * cos(lat) * 1000 m
    enu = enu_from_geodetic(CMAC.lat_deg, CMAC.lon_deg + 0.001, CMAC.alt_m, CMAC)
    assert enu[0] == pytest.approx(90.8, abs=0.3)


def test_ned_is_enu_swapped():
    ned = ned_from_geodetic(CMAC.lat_deg + 0.001, CMAC.lon_deg + 0.002, CMAC.alt_m + 10, CMAC)
    n, e, d = pymap3d.geodetic2ned(CMAC.lat_deg + 0.001, CMAC.lon_deg + 0.002, CMAC.alt_m + 10,
                                   CMAC.lat_deg, CMAC.lon_deg, CMAC.alt_m)
    np.testing.assert_allclose(ned, [n, e, d], atol=1e-9)
    np.testing.assert_allclose(enu_from_ned(ned_from_enu([1, 2, 3])), [1, 2, 3])
    lat, lon, alt = geodetic_from_ned(ned, CMAC)
    assert lat == pytest.approx(CMAC.lat_deg + 0.001, abs=1e-10)


def test_bad_geodetic_input():
    with pytest.raises(ValueError, match="lat_deg"):
        GeodeticOrigin(91.0, 0.0)
    with pytest.raises(ValueError, match="lon_deg"):
        enu_from_geodetic(0.0, float("nan"), 0.0, CMAC)
    with pytest.raises(ValueError, match="lat_deg"):
        enu_from_geodetic(1e9, 0.0, 0.0, CMAC)
