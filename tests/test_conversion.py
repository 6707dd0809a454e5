"""Eq. 16-18 against a brute-force ray cast, round trips, truth trajectories and finite
differences of the sensitivity."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.estimation.relative_filter import propagate_relative_position
from shared.geometry.camera import CameraIntrinsics, R_ned_from_camera, pixel_from_ned_point, yaw_pitch_from_ned
from shared.geometry.conversion import (
    G_NED_MPS2,
    NoGroundIntersection,
    accel_ned_from_imu,
    eq16_position_error_m,
    eq16_sensitivity,
    eq16_sensitivity_table,
    ground_point_from_pixel,
    height_above_ground_m,
    horizontal_range_m,
    ray_ground_intersection_ned,
    relative_position_ned_from_look,
    target_geodetic_from_uav,
    target_ne_from_uav,
    uav_geodetic_from_target,
    uav_ne_from_target,
)
from shared.geometry.geodesy import GeodeticOrigin, enu_from_geodetic
from shared.geometry.rotations import R_ned_from_body_euler

UAV_CAM = CameraIntrinsics.from_hfov(1280, 720, math.radians(70))


def brute_force_ground_hit(origin_ned, yaw, pitch, ground_down_m):
    """March along the boresight (Eq. 14-15 rotation) and bisect the ground crossing."""
    d = R_ned_from_camera(yaw, pitch) @ [0.0, 0.0, 1.0]
    lo, hi = 0.0, 1.0
    while origin_ned[2] + hi * d[2] < ground_down_m:
        hi *= 2.0
        assert hi < 1e9
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if origin_ned[2] + mid * d[2] < ground_down_m:
            lo = mid
        else:
            hi = mid
    return origin_ned + 0.5 * (lo + hi) * d


@given(st.floats(0, 2 * math.pi), st.floats(-math.radians(89.9), -math.radians(5)), st.floats(5, 300),
       st.floats(-500, 500), st.floats(-500, 500))
@settings(max_examples=200, deadline=None)
def test_eq16_against_brute_force_ray_cast(yaw, pitch, h, n, e):
    ground_down = 3.0
    uav = np.array([n, e, ground_down - h])
    hit = brute_force_ground_hit(uav, yaw, pitch, ground_down)
    tgt = target_ne_from_uav(uav[:2], yaw, pitch, h)
    assert np.max(np.abs(tgt - hit[:2])) < 1e-3
    general = ray_ground_intersection_ned(uav, R_ned_from_camera(yaw, pitch) @ [0, 0, 1], ground_down)
    assert np.max(np.abs(general - hit)) < 1e-3


@given(st.floats(0, 2 * math.pi), st.floats(-math.radians(89.9), -math.radians(3)), st.floats(5, 300),
       st.floats(-1000, 1000), st.floats(-1000, 1000))
@settings(max_examples=200, deadline=None)
def test_eq16_round_trip_both_directions_below_1mm(yaw, pitch, h, n, e):
    uav = np.array([n, e])
    tgt = target_ne_from_uav(uav, yaw, pitch, h)
    assert np.max(np.abs(uav_ne_from_target(tgt, yaw, pitch, h) - uav)) < 1e-3
    # The UAV solved from the target: the gimbal of a UAV there really points at the target.
    uav2 = uav_ne_from_target(tgt, yaw, pitch, h)
    rel = np.array([tgt[0] - uav2[0], tgt[1] - uav2[1], h])
    y2, p2 = yaw_pitch_from_ned(rel)
    assert abs(p2 - pitch) < 1e-9
    assert abs(math.remainder(y2 - yaw, 2 * math.pi)) < 1e-6


@given(st.floats(0, 2 * math.pi), st.floats(-math.radians(85), -math.radians(10)), st.floats(10, 200))
@settings(max_examples=100, deadline=None)
def test_eq16_geodetic_round_trip_below_1mm(yaw, pitch, h):
    lat, lon, ground = -35.3632621, 149.1652374, 584.0
    uav_alt = ground + h
    tlat, tlon, talt = target_geodetic_from_uav(lat, lon, uav_alt, ground, yaw, pitch)
    assert talt == ground
    ulat, ulon, ualt = uav_geodetic_from_target(tlat, tlon, ground, uav_alt, yaw, pitch)
    origin = GeodeticOrigin(lat, lon, ground)
    err = enu_from_geodetic(ulat, ulon, ground, origin)
    assert math.hypot(err[0], err[1]) < 1e-3 and ualt == uav_alt
    # Against the local-frame form
    t_enu = enu_from_geodetic(tlat, tlon, ground, origin)
    ne = target_ne_from_uav([0, 0], yaw, pitch, h)
    assert abs(t_enu[1] - ne[0]) < 1e-3 and abs(t_enu[0] - ne[1]) < 1e-3


def test_eq16_sign_table():
    # Gimbal looking East, 45 deg down from 50 m: target 50 m East of the UAV.
    np.testing.assert_allclose(target_ne_from_uav([0, 0], math.radians(90), math.radians(-45), 50.0),
                               [0, 50], atol=1e-9)
    # ... and the UAV 50 m West of the target.
    np.testing.assert_allclose(uav_ne_from_target([0, 0], math.radians(90), math.radians(-45), 50.0),
                               [0, -50], atol=1e-9)
    assert horizontal_range_m(50.0, math.radians(-90)) == pytest.approx(0.0, abs=1e-9)


def test_horizon_has_no_ground_intersection():
    for pitch in (0.0, -1e-9, 0.2):
        with pytest.raises(NoGroundIntersection, match="horizon"):
            target_ne_from_uav([0, 0], 0.0, pitch, 50.0)
    with pytest.raises(NoGroundIntersection, match="horizon"):
        ray_ground_intersection_ned([0, 0, -50], [1, 0, 0], 0.0)
    with pytest.raises(NoGroundIntersection, match="not below"):
        ray_ground_intersection_ned([0, 0, 10], [0, 0, 1], 0.0)
    with pytest.raises(NoGroundIntersection, match="not above"):
        height_above_ground_m(580.0, 584.0)
    with pytest.raises(ValueError, match="gimbal_pitch_rad"):
        target_ne_from_uav([0, 0], 0.0, float("nan"), 50.0)
    with pytest.raises(ValueError, match="gimbal_yaw_rad"):
        target_ne_from_uav([0, 0], float("inf"), -0.5, 50.0)
    with pytest.raises(ValueError, match="uav_ne_m"):
        target_ne_from_uav([0, float("nan")], 0.0, -0.5, 50.0)


@given(st.floats(0, 2 * math.pi), st.floats(-1.45, -0.3), st.floats(-0.2, 0.2), st.floats(50, 1230),
       st.floats(50, 670))
@settings(max_examples=150, deadline=None)
def test_general_pixel_ground_point_projects_back(yaw, pitch, roll, u, v):
    cam = np.array([10.0, -20.0, -50.0])
    try:
        p = ground_point_from_pixel(u, v, UAV_CAM, cam, yaw, pitch, roll, 0.0)
    except NoGroundIntersection:
        return
    assert abs(p[2]) < 1e-9
    uv, valid = pixel_from_ned_point(p, cam, UAV_CAM, yaw, pitch, roll)
    assert valid
    np.testing.assert_allclose(uv, [u, v], atol=1e-6)


# --- sensitivity --------------------------------------------------------------------------------

@pytest.mark.parametrize("depression_deg, expected_m", [(90, 0.87), (60, 1.16), (45, 1.75), (30, 3.49)])
def test_sensitivity_1deg_pitch_at_50m(depression_deg, expected_m):
    h, dep = 50.0, math.radians(depression_deg)
    sens = eq16_sensitivity(h, dep)
    one_deg = math.radians(1.0)
    assert abs(sens.drange_ddepression_m_per_rad) * one_deg == pytest.approx(expected_m, abs=0.005)
    # central finite difference of Eq. 16 itself
    eps = 1e-6
    lo = dep - eps
    hi = min(dep + eps, math.pi / 2)
    fd = (horizontal_range_m(h, -hi) - horizontal_range_m(h, -lo)) / (hi - lo)
    assert fd == pytest.approx(sens.drange_ddepression_m_per_rad, rel=1e-5)
    fd_h = (horizontal_range_m(h + 1e-4, -dep) - horizontal_range_m(h - 1e-4, -dep)) / 2e-4
    assert fd_h == pytest.approx(sens.drange_dheight_m_per_m, abs=1e-6)
    row = eq16_sensitivity_table(h, [dep], one_deg, 0.0, 0.0)[0]
    assert row["err_from_pitch_m"] == pytest.approx(expected_m, abs=0.005)
    assert row["total_m"] == pytest.approx(expected_m, abs=0.005)


def test_yaw_sensitivity_against_monte_carlo():
    h, dep = 50.0, math.radians(40)
    err = eq16_position_error_m(h, dep, math.radians(0.5), math.radians(1.0), 0.5)
    rng = np.random.default_rng(3)
    truth = target_ne_from_uav([0, 0], 0.0, -dep, h)
    samples = np.array([
        target_ne_from_uav([0, 0], rng.normal(0, math.radians(1.0)),
                           -(dep + rng.normal(0, math.radians(0.5))), h + rng.normal(0, 0.5))
        for _ in range(20000)])
    d = samples - truth
    assert np.std(d[:, 0]) == pytest.approx(err.along_m, rel=0.05)  # yaw 0: along = North
    assert np.std(d[:, 1]) == pytest.approx(err.cross_m, rel=0.05)


# --- Eq. 17-18 ----------------------------------------------------------------------------------

def _truth(t):
    """Ground vehicle accelerating and turning, UAV lagging then overtaking (NED, m)."""
    tgt = np.stack([3.0 * t + 0.1 * t ** 2, 8.0 * np.sin(0.4 * t), np.zeros_like(t)], axis=-1)
    uav = np.stack([-20.0 + 4.5 * t, -5.0 + 2.0 * np.cos(0.3 * t),
                    -50.0 + 0.5 * np.sin(0.2 * t)], axis=-1)
    return tgt, uav


def _truth_acc(t):
    tgt = np.stack([0.2 + 0 * t, -8.0 * 0.16 * np.sin(0.4 * t), 0 * t], axis=-1)
    uav = np.stack([0 * t, -2.0 * 0.09 * np.cos(0.3 * t), -0.5 * 0.04 * np.sin(0.2 * t)], axis=-1)
    return tgt, uav


def _truth_vel(t):
    tgt = np.stack([3.0 + 0.2 * t, 8.0 * 0.4 * np.cos(0.4 * t), 0 * t], axis=-1)
    uav = np.stack([4.5 + 0 * t, -2.0 * 0.3 * np.sin(0.3 * t), 0.5 * 0.2 * np.cos(0.2 * t)], axis=-1)
    return tgt, uav


def test_eq18_propagation_between_looks_matches_truth():
    t_look = 4.0
    t = t_look + np.arange(0, 201) * 0.01  # 2 s at 100 Hz
    tgt, uav = _truth(t)
    at, au = _truth_acc(t)
    vt, vu = _truth_vel(np.array([t_look]))
    # The look: Eq. 16 from the gimbal angles and height that point at the target
    rel0 = tgt[0] - uav[0]
    yaw, pitch = yaw_pitch_from_ned(rel0)
    r0 = relative_position_ned_from_look(yaw, pitch, rel0[2])
    np.testing.assert_allclose(r0, rel0, atol=1e-9)
    # Accelerations as the IMUs would measure them (specific force in the body frame)
    R_t = R_ned_from_body_euler(0.0, 0.0, 0.7)
    R_u = R_ned_from_body_euler(0.1, -0.05, 2.0)
    f_t = (at - G_NED_MPS2) @ R_t  # R.T @ (a - g) per row
    f_u = (au - G_NED_MPS2) @ R_u
    a_rel = accel_ned_from_imu(f_t, R_t) - accel_ned_from_imu(f_u, R_u)
    r, v = propagate_relative_position(r0, (vt - vu)[0], t, a_rel)
    truth_rel = tgt - uav
    err = np.linalg.norm(r - truth_rel, axis=1)
    assert err.max() < 5e-3
    # Static Eq. 16 alone (no propagation) would be metres off after 2 s:
    assert np.linalg.norm(truth_rel[-1] - r0) > 1.0


def test_accel_at_rest_is_zero():
    R = R_ned_from_body_euler(0.2, -0.3, 1.0)
    f_rest = R.T @ -G_NED_MPS2
    np.testing.assert_allclose(accel_ned_from_imu(f_rest, R), 0.0, atol=1e-12)
