"""Ground-camera ranging of a sign by its size (Eq. 10 on the ground camera) where depth gives
none: against a pinhole projection of a vertical sign (fronto-parallel and oblique), and the
refusals (tiny, too far, degenerate homography, non-finite input)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from shared.geometry.camera import CameraIntrinsics
from shared.geometry.ranging import size_range_feature

INTR = CameraIntrinsics(fx_px=615.0, fy_px=615.0, cx_px=320.0, cy_px=240.0, width_px=640, height_px=480)


def _project(p_cam):
    p = np.asarray(p_cam, float)
    return np.column_stack([INTR.fx_px * p[:, 0] / p[:, 2] + INTR.cx_px, INTR.fy_px * p[:, 1] / p[:, 2] + INTR.cy_px])


def _sign_corners_cam(centre, yaw_rad, w, h):
    """TL, TR, BR, BL of a vertical w x h sign centred at ``centre`` (camera x right, y down, z
    forward), its plane turned ``yaw_rad`` about the vertical."""
    right = np.array([math.cos(yaw_rad), 0.0, math.sin(yaw_rad)])
    down = np.array([0.0, 1.0, 0.0])
    c = np.asarray(centre, float)
    return np.array([c - right * w / 2 - down * h / 2, c + right * w / 2 - down * h / 2,
                     c + right * w / 2 + down * h / 2, c - right * w / 2 + down * h / 2])


@pytest.mark.parametrize("yaw_deg", [0.0, 35.0, -50.0])
@pytest.mark.parametrize("z_m", [18.0, 30.0])
def test_size_range_matches_the_pinhole_projection(yaw_deg, z_m):
    centre = np.array([3.0, -1.5, z_m])
    q = _project(_sign_corners_cam(centre, math.radians(yaw_deg), 3.2, 0.9))
    ref_box = (100.0, 50.0, 420.0, 140.0)  # the sign's box in the survey photo (any rectangle)
    ref = np.array([[100, 50], [420, 50], [420, 140], [100, 140]], np.float32)
    H = cv2.getPerspectiveTransform(ref, q.astype(np.float32))
    rf, sigma = size_range_feature("S1", ref_box, H, 0.9, INTR, (10.0, 20.0), min_height_px=5.0)
    # the mean edge height is S f / z at the edges' depths: the centre column's depth to < 1.5 %
    assert rf.depth_m == pytest.approx(z_m, rel=0.015)
    assert rf.lateral_m == pytest.approx(3.0 * rf.depth_m / z_m, abs=0.05 * z_m / 10)
    assert rf.landmark_en_m == (10.0, 20.0)
    p_h = 0.9 * INTR.fy_px / z_m
    assert sigma == pytest.approx(z_m * math.hypot(1.5 / math.sqrt(2) / p_h, 0.03), rel=0.05)


def test_size_range_refuses_what_it_cannot_range():
    ref_box = (0.0, 0.0, 100.0, 30.0)
    far = np.diag([0.1, 0.1, 1.0])  # a 3 px tall sign
    assert size_range_feature("S", ref_box, far, 0.9, INTR, None) is None
    near = np.eye(3)  # 30 px tall: 0.9 m * 615 / 30 = 18.5 m, beyond a 15 m limit
    assert size_range_feature("S", ref_box, near, 0.9, INTR, None, max_range_m=15.0) is None
    assert size_range_feature("S", ref_box, near, 0.9, INTR, None) is not None
    assert size_range_feature("S", ref_box, np.full((3, 3), np.nan), 0.9, INTR, None) is None
    assert size_range_feature("S", ref_box, np.zeros((3, 3)), 0.9, INTR, None) is None
    assert size_range_feature("S", ref_box, near, float("nan"), INTR, None) is None
    shear = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.011, 0.0, 1.0]])  # right edge < half the left
    assert size_range_feature("S", ref_box, shear, 0.9, INTR, None) is None
