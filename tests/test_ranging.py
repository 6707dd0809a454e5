"""Ranging a scene's features in a depth image rendered from the camera model."""

import math

import numpy as np
import pytest

from shared.geometry.camera import CameraIntrinsics, R_ned_from_camera, pixel_from_camera_point
from shared.geometry.geodesy import ned_from_enu
from shared.geometry.ranging import locate_camera, range_features

D435 = CameraIntrinsics(615.0, 615.0, 320.0, 240.0, 640, 480)


def scene(heading, cam_en, signs_cam):
    """Depth image (uint16 mm) with each sign a fronto-parallel 1.2 x 0.6 m plate at its
    camera-frame position; returns depth, boxes and the signs' ENU landmarks."""
    depth = np.zeros((480, 640), np.uint16)
    R = R_ned_from_camera(heading, 0.0)
    feats = []
    for k, p in enumerate(signs_cam):
        corners = np.array([[p[0] - 0.6, p[1] - 0.3, p[2]], [p[0] + 0.6, p[1] + 0.3, p[2]]])
        uv, _ = pixel_from_camera_point(corners, D435)
        x1, y1 = np.floor(uv[0]).astype(int)
        x2, y2 = np.ceil(uv[1]).astype(int)
        depth[max(y1, 0):y2, max(x1, 0):x2] = int(round(p[2] * 1000))
        lm_ned = ned_from_enu([cam_en[0], cam_en[1], 0.0]) + R @ np.asarray(p)
        feats.append((f"f{k}", (x1, y1, x2, y2), (lm_ned[1], lm_ned[0])))
    return depth, feats


def test_resection_and_eq8_against_truth():
    heading = math.radians(250)
    cam_en = np.array([5.0, -12.0])
    signs = [(-2.0, -0.5, 8.0), (1.5, -0.8, 11.0), (3.0, -0.2, 6.5)]
    depth, feats = scene(heading, cam_en, signs)
    ranged = range_features(depth, 0.001, D435, feats)
    assert len(ranged) == 3
    for r, s in zip(ranged, signs, strict=True):
        assert r.depth_m == pytest.approx(s[2], abs=0.001)
        assert r.lateral_m == pytest.approx(s[0], abs=0.05)  # box centre rounding
    fix = locate_camera(ranged, scene_en_m=(0, 0), heading_rad=None)
    assert fix.method == "resection" and np.hypot(*(fix.position_en_m - cam_en)) < 0.1
    assert abs(math.degrees(math.remainder(fix.heading_rad - heading, 2 * math.pi))) < 0.5
    # one feature, heading from the filter: Eq. 8 from the scene coordinate
    one = [(fid, box, None) for fid, box, _ in feats[:1]]
    r1 = range_features(depth, 0.001, D435, one)
    lm = feats[0][2]
    fix1 = locate_camera(r1, scene_en_m=lm, heading_rad=heading)
    assert fix1.method == "eq8" and np.hypot(*(fix1.position_en_m - cam_en)) < 0.1
    assert locate_camera(r1, scene_en_m=lm, heading_rad=None) is None


def test_invalid_depth_gives_no_range():
    depth = np.zeros((480, 640), np.uint16)
    feats = [("a", (300, 200, 340, 240), None)]
    assert range_features(depth, 0.001, D435, feats) == []
    depth[200:240, 300:340] = 40000  # 40 m: beyond a D435's useful range
    assert range_features(depth, 0.001, D435, feats) == []
    assert locate_camera([], (0, 0), 0.0) is None
