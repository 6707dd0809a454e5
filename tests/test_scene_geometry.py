"""Ground geometry: Eq. 5 centroid, Eq. 6-7 depth, Eq. 8 camera position, Eq. 9-10 sizes."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull, QhullError

from shared.geometry.camera import CameraIntrinsics, R_ned_from_camera, pixel_from_camera_point
from shared.geometry.geodesy import GeodeticOrigin, enu_from_geodetic, ned_from_enu
from shared.geometry.scene_geometry import (
    aerial_range_m,
    box_centre_px,
    camera_pose_from_landmarks,
    camera_position_from_landmark,
    camera_position_quadrant_table,
    centroid_geodetic,
    depth_at_box_m,
    feature_size_m,
    heading_change_from_homography,
    lateral_offset_m,
    polygon_centroid_m,
    stereo_depth_m,
)

D435 = CameraIntrinsics(615.0, 615.0, 320.0, 240.0, 640, 480)


# --- Eq. 5 --------------------------------------------------------------------------------------

def test_centroid_known_polygons():
    square = [[1, 2], [3, 2], [3, 4], [1, 4]]
    np.testing.assert_allclose(polygon_centroid_m(square), [2, 3])
    np.testing.assert_allclose(polygon_centroid_m(square[::-1]), [2, 3])  # orientation-free
    L = [[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]]  # area 3, centroid (5/6, 5/6)
    np.testing.assert_allclose(polygon_centroid_m(L), [5 / 6, 5 / 6], atol=1e-12)
    tri = [[0, 0], [6, 0], [0, 3]]
    np.testing.assert_allclose(polygon_centroid_m(tri), [2, 1])
    # Far from the origin (raw UTM-like numbers) it stays accurate
    far = np.array(L, dtype=float) + [5e6, 4e6]
    np.testing.assert_allclose(polygon_centroid_m(far), [5e6 + 5 / 6, 4e6 + 5 / 6], atol=1e-6)


def test_centroid_degenerate_cases():
    np.testing.assert_allclose(polygon_centroid_m([[4.0, -1.0]]), [4, -1])
    np.testing.assert_allclose(polygon_centroid_m([[0, 0], [4, 2]]), [2, 1])
    np.testing.assert_allclose(polygon_centroid_m([[0, 0], [1, 1], [3, 3]]), [4 / 3, 4 / 3])
    np.testing.assert_allclose(polygon_centroid_m([[0, 0], [0, 5], [0, 1]]), [0, 2])
    np.testing.assert_allclose(polygon_centroid_m([[1, 1], [1, 1], [1, 1]]), [1, 1])
    with pytest.raises(ValueError, match="points_xy_m"):
        polygon_centroid_m(np.zeros((0, 2)))
    with pytest.raises(ValueError, match="points_xy_m"):
        polygon_centroid_m([[0, 0], [float("nan"), 1], [2, 2]])


@given(st.integers(3, 12), st.integers(0, 10_000))
@settings(max_examples=30, deadline=None)
def test_centroid_against_rasterised_area(n, seed):
    """Convex polygon (scipy's hull of random points) vs the mean of a fine grid inside it."""
    rng = np.random.default_rng(seed)
    cloud = rng.uniform(-20, 20, (n, 2)) + rng.uniform(-50, 50, 2)
    try:
        hull = ConvexHull(cloud)
    except QhullError:
        return  # degenerate cloud
    pts = cloud[hull.vertices]  # counter-clockwise
    if hull.volume < 20.0:
        return
    xs = np.linspace(pts[:, 0].min(), pts[:, 0].max(), 800)
    ys = np.linspace(pts[:, 1].min(), pts[:, 1].max(), 800)
    X, Y = np.meshgrid(xs, ys)
    inside = np.ones_like(X, dtype=bool)
    for i in range(len(pts)):
        (x0, y0), (x1, y1) = pts[i], pts[(i + 1) % len(pts)]
        inside &= (x1 - x0) * (Y - y0) - (y1 - y0) * (X - x0) >= 0
    ref = np.array([X[inside].mean(), Y[inside].mean()])
    np.testing.assert_allclose(polygon_centroid_m(pts), ref, atol=0.1)
    np.testing.assert_allclose(polygon_centroid_m(pts[::-1]), ref, atol=0.1)


def test_centroid_geodetic_square():
    origin = GeodeticOrigin(-35.3632621, 149.1652374, 0.0)
    from shared.geometry.geodesy import geodetic_from_enu

    corners = [[-20, -10, 0], [20, -10, 0], [20, 10, 0], [-20, 10, 0]]
    lat, lon, _ = geodetic_from_enu(np.array(corners, dtype=float) + [100, 50, 0], origin)
    clat, clon = centroid_geodetic(lat, lon)
    e, n, _ = enu_from_geodetic(clat, clon, 0.0, origin)
    assert abs(e - 100) < 1e-3 and abs(n - 50) < 1e-3


# --- Eq. 6-7 ------------------------------------------------------------------------------------

def test_stereo_depth_and_box_centre():
    # D435: baseline 50 mm; a point 13 px disparity at f = 390 px is 1.5 m away
    assert stereo_depth_m(390.0, 0.05, 13.0) == pytest.approx(1.5)
    np.testing.assert_allclose(stereo_depth_m(390.0, 0.05, np.array([13.0, 26.0])), [1.5, 0.75])
    with pytest.raises(ValueError, match="disparity_px"):
        stereo_depth_m(390.0, 0.05, 0.0)
    assert box_centre_px(10, 20, 30, 60) == (20.0, 40.0)


def test_depth_at_box_median_of_valid_pixels():
    rng = np.random.default_rng(0)
    depth = np.zeros((480, 640), dtype=np.uint16)
    depth[200:260, 300:380] = (4000 + rng.normal(0, 20, (60, 80))).astype(np.uint16)
    depth[228:232, 338:342] = 0  # holes at the centre
    depth[233, 343] = 65000  # an outlier
    z = depth_at_box_m(depth, (300, 200, 380, 260), 0.001, window_px=9)
    assert z == pytest.approx(4.0, abs=0.02)
    assert depth_at_box_m(np.zeros((480, 640), np.uint16), (300, 200, 380, 260), 0.001) is None
    assert depth_at_box_m(depth, (900, 900, 1000, 1000), 0.001) is None


# --- Eq. 8 --------------------------------------------------------------------------------------

def test_eq8_quadrant_table_of_the_paper():
    lm = np.array([100.0, 200.0])
    z, xb = 10.0, 2.0
    cases = {0: (100 - xb, 200 - z), 90: (100 - z, 200 + xb), 180: (100 + xb, 200 + z),
             270: (100 + z, 200 - xb)}
    for heading_deg, expected in cases.items():
        h = math.radians(heading_deg)
        np.testing.assert_allclose(camera_position_from_landmark(lm, z, xb, h), expected, atol=1e-12)
        np.testing.assert_allclose(camera_position_quadrant_table(lm, z, xb, h + 0.3), expected, atol=1e-12)
    # heading outside [0, 360) is normalised
    np.testing.assert_allclose(camera_position_from_landmark(lm, z, xb, math.radians(450)),
                               cases[90], atol=1e-12)
    np.testing.assert_allclose(camera_position_from_landmark(lm, z, xb, math.radians(-90)),
                               cases[270], atol=1e-12)


@given(st.floats(0, 2 * math.pi), st.floats(0.5, 40), st.floats(-8, 8), st.floats(-3, 3))
@settings(max_examples=200, deadline=None)
def test_eq8_against_camera_model(heading, forward, lateral, up):
    """Place a landmark with the camera model, read its depth and lateral offset like a
    RealSense would (camera-frame x and z), and recover the true camera position."""
    cam_en = np.array([12.0, -7.0])
    R = R_ned_from_camera(heading, 0.0)
    p_cam = np.array([lateral, -up, forward])  # x right, y down, z forward
    landmark_ned = ned_from_enu([cam_en[0], cam_en[1], 1.5]) + R @ p_cam
    uv, valid = pixel_from_camera_point(p_cam, D435)
    assert valid
    z = p_cam[2]
    x_b = lateral_offset_m(uv[0], z, D435.fx_px, D435.cx_px)
    landmark_en = np.array([landmark_ned[1], landmark_ned[0]])
    np.testing.assert_allclose(camera_position_from_landmark(landmark_en, z, x_b, heading), cam_en, atol=1e-9)


def test_eq8_bad_input():
    with pytest.raises(ValueError, match="heading_rad"):
        camera_position_from_landmark([0, 0], 1.0, 0.0, float("nan"))
    with pytest.raises(ValueError, match="range_m"):
        camera_position_from_landmark([0, 0], float("inf"), 0.0, 0.0)
    with pytest.raises(ValueError, match="range_m"):
        camera_position_from_landmark([0, 0], -1.0, 0.0, 0.0)


# --- Eq. 9-10 -----------------------------------------------------------------------------------

def test_eq9_eq10_through_projection():
    sign_width_m = 1.8
    z_ground = 7.5
    edges = np.array([[-sign_width_m / 2, 0, z_ground], [sign_width_m / 2, 0, z_ground]])
    uv, _ = pixel_from_camera_point(edges, D435)
    p_ground = uv[1, 0] - uv[0, 0]
    size = feature_size_m(z_ground, p_ground, D435.fx_px)
    assert size == pytest.approx(sign_width_m, rel=1e-12)
    uav = CameraIntrinsics.from_hfov(1280, 720, math.radians(70))
    z_aerial = 38.0
    uv_a, _ = pixel_from_camera_point(np.array([[-0.9, 0, z_aerial], [0.9, 0, z_aerial]]), uav)
    assert aerial_range_m(size, uav.fx_px, uv_a[1, 0] - uv_a[0, 0]) == pytest.approx(z_aerial, rel=1e-9)
    with pytest.raises(ValueError, match="size_aerial_px"):
        aerial_range_m(size, uav.fx_px, 0.0)


# --- resection and heading from homography -------------------------------------------------------

@given(st.floats(0, 2 * math.pi), st.integers(2, 5), st.integers(0, 1000))
@settings(max_examples=150, deadline=None)
def test_resection_recovers_camera_position_and_heading(heading, n, seed):
    rng = np.random.default_rng(seed)
    cam_en = rng.uniform(-100, 100, 2)
    R = R_ned_from_camera(heading, 0.0)
    p_cam = np.stack([rng.uniform(-6, 6, n), np.zeros(n), rng.uniform(3, 25, n)], axis=1)
    lm_ned = ned_from_enu(np.concatenate([cam_en, [0.0]])) + p_cam @ R.T
    lm_en = lm_ned[:, [1, 0]]
    if np.ptp(p_cam[:, 0]) < 0.5 and np.ptp(p_cam[:, 2]) < 0.5:
        return
    pos, hdg, rms = camera_pose_from_landmarks(lm_en, p_cam[:, 2], p_cam[:, 0])
    np.testing.assert_allclose(pos, cam_en, atol=1e-6)
    assert abs(math.remainder(hdg - heading, 2 * math.pi)) < 1e-8 and rms < 1e-6
    # consistent with Eq. 8 for each landmark
    for k in range(n):
        np.testing.assert_allclose(camera_position_from_landmark(lm_en[k], p_cam[k, 2], p_cam[k, 0], hdg), cam_en,
                                   atol=1e-6)


def test_resection_with_depth_noise_and_degenerate_input():
    rng = np.random.default_rng(4)
    heading = math.radians(130)
    f, r = np.array([math.sin(heading), math.cos(heading)]), np.array([math.cos(heading), -math.sin(heading)])
    z = np.array([6.0, 9.0, 12.0])
    xb = np.array([-3.0, 2.0, 4.0])
    lm = np.array([10.0, 20.0]) + z[:, None] * f + xb[:, None] * r
    pos, hdg, rms = camera_pose_from_landmarks(lm, z + rng.normal(0, 0.05, 3), xb + rng.normal(0, 0.05, 3))
    assert np.hypot(*(pos - [10, 20])) < 0.3 and abs(math.degrees(hdg - heading)) < 1.5 and rms < 0.2
    with pytest.raises(ValueError, match="unobservable"):
        camera_pose_from_landmarks([[0, 0], [0, 0]], [5.0, 5.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="n >= 2"):
        camera_pose_from_landmarks([[0, 0]], [5.0], [1.0])


@pytest.mark.parametrize("turn_deg", [-25.0, -3.0, 0.0, 7.5, 30.0])
def test_heading_change_from_pure_rotation_homography(turn_deg):
    K = D435.K
    # live camera turned right by turn_deg: world->live = R_live^T with R_ned_from_camera
    R_ref = R_ned_from_camera(math.radians(40.0), 0.0)
    R_live = R_ned_from_camera(math.radians(40.0 + turn_deg), 0.0)
    R_live_from_ref = R_live.T @ R_ref
    H = K @ R_live_from_ref @ np.linalg.inv(K)
    H = H / H[2, 2] * 3.7  # homographies are up to scale
    assert math.degrees(heading_change_from_homography(H, K)) == pytest.approx(turn_deg, abs=1e-9)
