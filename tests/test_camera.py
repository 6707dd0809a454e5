"""Camera geometry (Eq. 13-15) against OpenCV's projectPoints and sign-convention tables."""

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.geometry.camera import (
    R_GIMBAL_FROM_CAMERA,
    CameraIntrinsics,
    R_ned_from_camera,
    gimbal_angles_to_centre,
    in_image,
    pixel_from_camera_point,
    pixel_from_ned_point,
    ray_from_pixel,
    ray_from_pixel_fov,
    ray_ned_from_pixel,
    yaw_pitch_from_ned,
)

CAM = CameraIntrinsics.from_hfov(1280, 720, math.radians(70))
D435 = CameraIntrinsics(615.0, 615.0, 320.0, 240.0, 640, 480)


def test_sign_conventions():
    fwd = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(R_ned_from_camera(0, 0) @ fwd, [1, 0, 0], atol=1e-12)  # looks North
    np.testing.assert_allclose(R_ned_from_camera(0, 0) @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # right = East
    np.testing.assert_allclose(R_ned_from_camera(0, 0) @ [0, 1, 0], [0, 0, 1], atol=1e-12)  # down = Down
    np.testing.assert_allclose(R_ned_from_camera(math.radians(90), 0) @ fwd, [0, 1, 0], atol=1e-12)
    # pitched -90 deg looks straight down
    np.testing.assert_allclose(R_ned_from_camera(0.3, math.radians(-90)) @ fwd, [0, 0, 1], atol=1e-12)
    # Eq. 14: R_I maps camera z (forward) to gimbal x, camera x (right) to gimbal y
    np.testing.assert_allclose(R_GIMBAL_FROM_CAMERA @ fwd, [1, 0, 0])
    np.testing.assert_allclose(R_GIMBAL_FROM_CAMERA @ [1, 0, 0], [0, 1, 0])


def test_eq13_fov_form_equals_intrinsics_form():
    u = np.array([0.0, 100.5, 640.0, 1279.0])
    v = np.array([0.0, 700.0, 360.0, 10.0])
    a = ray_from_pixel_fov(u, v, 1280, 720, math.radians(70))
    b = ray_from_pixel(u, v, CAM)
    np.testing.assert_allclose(a, b, atol=1e-12)
    # the image edge is at tan(FOV/2)
    assert ray_from_pixel_fov(1280.0, 360.0, 1280, 720, math.radians(70))[0] == pytest.approx(
        math.tan(math.radians(35)))
    assert CAM.hfov_rad == pytest.approx(math.radians(70))


@given(st.floats(-math.pi, math.pi), st.floats(-1.5, 0.3), st.floats(-0.3, 0.3),
       st.floats(-30, 30), st.floats(-30, 30), st.floats(-60, -5))
@settings(max_examples=150, deadline=None)
def test_projection_matches_opencv(yaw, pitch, roll, pn, pe, pd):
    cam_pos = np.array([0.0, 0.0, -50.0])
    R = R_ned_from_camera(yaw, pitch, roll)
    point = np.array([pn, pe, 0.0]) + [10.0, 5.0, 0.0]
    uv, valid = pixel_from_ned_point(point, cam_pos, CAM, yaw, pitch, roll)
    p_cam = R.T @ (point - cam_pos)
    if p_cam[2] <= 1e-9:  # at or behind the camera: no image (pixel_from_camera_point's rule, z <= 1e-9;
        assert not valid  # hypothesis found z = 5.9e-37 from a pitch of -1.2e-38 rad when this said z <= 0)
        return
    if p_cam[2] <= 0.01:  # in front, a hair from the image plane: valid, too ill-conditioned to compare
        assert valid      # (the old test called z <= 0.01 invalid: hypothesis found z = 0.006, valid)
        return
    rvec, _ = cv2.Rodrigues(R.T)
    tvec = -R.T @ cam_pos
    ref, _ = cv2.projectPoints(point.reshape(1, 1, 3), rvec, tvec, CAM.K, None)
    assert valid
    np.testing.assert_allclose(uv, ref.reshape(2), atol=1e-6 * max(1.0, np.abs(ref).max()))


@given(st.floats(0.5, 638.5), st.floats(0.5, 478.5), st.floats(0.2, 40))
@settings(max_examples=150, deadline=None)
def test_pixel_ray_round_trip(u, v, z):
    p = ray_from_pixel(u, v, D435) * z
    uv, valid = pixel_from_camera_point(p, D435)
    assert valid and in_image(uv, D435)
    np.testing.assert_allclose(uv, [u, v], atol=1e-9)


def test_behind_camera_is_invalid():
    uv, valid = pixel_from_camera_point(np.array([[0.0, 0.0, -1.0], [0.1, 0.2, 2.0]]), D435)
    assert list(valid) == [False, True]
    assert np.all(np.isnan(uv[0]))


@given(st.floats(0, 2 * math.pi - 1e-3), st.floats(-1.4, -0.1), st.floats(0, 1279), st.floats(0, 719))
@settings(max_examples=150, deadline=None)
def test_centre_command_puts_target_on_boresight(yaw, pitch, u, v):
    cam_pos = np.array([0.0, 0.0, -50.0])
    ray = ray_ned_from_pixel(u, v, CAM, yaw, pitch)
    target = cam_pos + 30.0 * ray
    new_yaw, new_pitch = gimbal_angles_to_centre(u, v, CAM, yaw, pitch)
    uv, valid = pixel_from_ned_point(target, cam_pos, CAM, new_yaw, new_pitch)
    assert valid
    np.testing.assert_allclose(uv, [CAM.cx_px, CAM.cy_px], atol=1e-6)


def test_yaw_pitch_from_ned_table():
    assert yaw_pitch_from_ned([1, 0, 0]) == pytest.approx((0.0, 0.0))
    assert yaw_pitch_from_ned([0, 1, 0]) == pytest.approx((math.pi / 2, 0.0))
    assert yaw_pitch_from_ned([0, -1, 0]) == pytest.approx((3 * math.pi / 2, 0.0))
    assert yaw_pitch_from_ned([1, 0, 1]) == pytest.approx((0.0, -math.pi / 4))
    with pytest.raises(ValueError, match="zero"):
        yaw_pitch_from_ned([0, 0, 0])


def test_bad_intrinsics_and_pixels():
    with pytest.raises(ValueError, match="fx_px"):
        CameraIntrinsics(0.0, 1.0, 0.0, 0.0, 10, 10)
    with pytest.raises(ValueError, match="hfov_rad"):
        CameraIntrinsics.from_hfov(640, 480, math.pi)
    with pytest.raises(ValueError, match="u_px"):
        ray_from_pixel(float("nan"), 1.0, D435)
