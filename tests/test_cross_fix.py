"""Cross-vehicle fixes: positions against truth, covariance against Monte Carlo, freshness, datum."""

import math

import numpy as np
import pytest

from shared.estimation.cross_fix import (
    CrossFixNoise,
    StaleInput,
    height_above_target_m,
    require_fresh,
    target_from_uav,
    uav_from_target,
)
from shared.geometry.camera import R_ned_from_camera
from shared.geometry.conversion import NoGroundIntersection
from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_ned, ned_from_geodetic
from shared.geometry.rotations import R_ned_from_body_euler

ORIGIN = GeodeticOrigin(-35.3632621, 149.1652374, 584.0)


def los_to(target_ned, uav_ned):
    d = np.asarray(target_ned, float) - np.asarray(uav_ned, float)
    return d / np.linalg.norm(d)


def test_both_directions_against_truth():
    uav = np.array([12.0, -30.0, -48.0])
    tgt = np.array([40.0, 5.0, 0.0])
    lat, lon, _ = geodetic_from_ned(uav, ORIGIN)
    fix = target_from_uav(lat, lon, 48.0, ORIGIN.alt_m, los_to(tgt, uav))
    est = ned_from_geodetic(fix.lat_deg, fix.lon_deg, ORIGIN.alt_m, ORIGIN)
    assert math.hypot(est[0] - tgt[0], est[1] - tgt[1]) < 1e-3
    tlat, tlon, _ = geodetic_from_ned(tgt, ORIGIN)
    back = uav_from_target(tlat, tlon, 48.0, ORIGIN.alt_m, los_to(tgt, uav))
    est = ned_from_geodetic(back.lat_deg, back.lon_deg, ORIGIN.alt_m, ORIGIN)
    assert math.hypot(est[0] - uav[0], est[1] - uav[1]) < 1e-3
    assert fix.range_m == pytest.approx(math.hypot(28.0, 35.0), rel=1e-6)


def test_covariance_matches_monte_carlo():
    noise = CrossFixNoise(math.radians(0.5), math.radians(1.0), 0.5, 0.3)
    uav = np.array([0.0, 0.0, -50.0])
    tgt = np.array([30.0, 30.0, 0.0])
    yaw, pitch = math.atan2(30, 30), -math.atan2(50, math.hypot(30, 30))
    lat, lon, _ = geodetic_from_ned(uav, ORIGIN)
    fix = target_from_uav(lat, lon, 50.0, ORIGIN.alt_m, los_to(tgt, uav), noise)
    rng = np.random.default_rng(0)
    pts = []
    for _ in range(4000):
        d = R_ned_from_camera(yaw + rng.normal(0, noise.sigma_yaw_rad), pitch + rng.normal(0, noise.sigma_pitch_rad)) \
            @ [0, 0, 1]
        o = rng.normal(0, noise.sigma_origin_m, 2)
        olat, olon, _ = geodetic_from_ned([o[0], o[1], -50.0], ORIGIN)
        f = target_from_uav(olat, olon, 50.0 + rng.normal(0, noise.sigma_height_m), ORIGIN.alt_m, d, noise)
        pts.append(ned_from_geodetic(f.lat_deg, f.lon_deg, ORIGIN.alt_m, ORIGIN)[:2])
    emp = np.cov(np.array(pts).T)
    np.testing.assert_allclose(emp, fix.cov_ne_m2, rtol=0.12, atol=0.02)


def test_height_datum_and_freshness():
    assert height_above_target_m(52.0, 2.0) == pytest.approx(50.0)
    R = R_ned_from_body_euler(math.radians(10), 0.0, 0.0)
    assert height_above_target_m(0.0, 0.0, range_down_m=50.0, R_ned_from_body=R) == pytest.approx(
        50.0 * math.cos(math.radians(10)))
    with pytest.raises(NoGroundIntersection):
        height_above_target_m(1.0, 2.0)
    with pytest.raises(ValueError, match="tilted"):
        height_above_target_m(0.0, 0.0, range_down_m=50.0, R_ned_from_body=R_ned_from_body_euler(1.2, 0, 0))
    require_fresh(10.0, 0.5, gimbal=9.8, attitude=9.9)
    with pytest.raises(StaleInput, match="gimbal is 0.70 s old"):
        require_fresh(10.0, 0.5, gimbal=9.3, attitude=9.9)
    with pytest.raises(StaleInput, match="never received"):
        require_fresh(10.0, 0.5, gimbal=None)


def test_horizon_gives_no_fix():
    with pytest.raises(NoGroundIntersection):
        target_from_uav(-35.0, 149.0, 50.0, 0.0, [1.0, 0.0, -0.1])
