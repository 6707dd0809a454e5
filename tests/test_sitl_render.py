"""Renderer truth consistency: projected geometry within 1 px (checked with the geometry core's own
projection, shared.geometry.camera), analytic depth, D435-like depth noise, the UAV roof marker."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from shared.geometry.camera import pixel_from_ned_point
from shared.geometry.geodesy import ned_from_enu
from shared.geometry.scene_geometry import depth_at_box_m
from sitl.assets import SIGN_ID0, WorldAssets, marker_corners_enu
from sitl.render import (
    GROUND_INTRINSICS,
    KIND_SIGN,
    CameraPose,
    Plane,
    Renderer,
    depth_sigma_m,
    depth_to_z16,
    uav_intrinsics,
)
from sitl.survey import survey_viewpoints
from sitl.world import generate_world, vertical_quad

QUAD_COLOURS = ((0, 0, 255), (0, 255, 0), (255, 0, 0), (0, 255, 255))  # TL, TR, BL, BR quadrants


def _project(points_enu, pose: CameraPose, intr, require: bool = True):
    """Pixels of ENU points via shared.geometry.camera (independent of the renderer's own projection)."""
    uv, valid = pixel_from_ned_point(ned_from_enu(points_enu), ned_from_enu(pose.position_enu_m), intr,
                                     pose.yaw_rad, pose.pitch_rad, pose.roll_rad)
    if require:
        assert np.all(valid)
    elif not np.all(valid):
        return None
    return uv


def _ideal_mask(poly_uv: np.ndarray, H: int, W: int) -> np.ndarray:
    """Pixels whose centre is inside the convex polygon (half-plane tests, written here again so the
    check does not share code with the renderer)."""
    rr, cc = np.mgrid[0:H, 0:W].astype(float)
    n = len(poly_uv)
    cross = []
    for i in range(n):
        a, b = poly_uv[i], poly_uv[(i + 1) % n]
        cross.append((b[0] - a[0]) * (rr - a[1]) - (b[1] - a[1]) * (cc - a[0]))
    cross = np.array(cross)
    return np.all(cross >= 0, axis=0) | np.all(cross <= 0, axis=0)


def _boundary_distance_ok(rendered: np.ndarray, poly_uv: np.ndarray, tol_px: float) -> float:
    """Max distance (px) from the polygon boundary of pixels where the rendered mask disagrees with
    the ideal polygon (pixel centres inside)."""
    H, W = rendered.shape
    ideal = _ideal_mask(poly_uv, H, W)
    diff = np.argwhere(rendered.astype(bool) != ideal)
    contour = poly_uv.astype(np.float32).reshape(-1, 1, 2)
    worst = 0.0
    for r, c in diff:
        worst = max(worst, abs(cv2.pointPolygonTest(contour, (float(c), float(r)), True)))
    return worst


@pytest.mark.parametrize("yaw_deg,pitch_deg,roll_deg", [(10.0, 3.0, 0.0), (-35.0, -8.0, 4.0), (60.0, 12.0, -6.0)])
def test_sign_quadrants_project_within_one_pixel(yaw_deg, pitch_deg, roll_deg):
    """A 2 x 2 coloured sign viewed obliquely: each colour's region is the projection (by
    shared.geometry.camera) of its quadrant to within 1 px, so the corners and the texture warp agree with the
    camera geometry."""
    tex = np.zeros((200, 400, 3), np.uint8)
    tex[:100, :200], tex[:100, 200:] = QUAD_COLOURS[0], QUAD_COLOURS[1]
    tex[100:, :200], tex[100:, 200:] = QUAD_COLOURS[2], QUAD_COLOURS[3]
    centre = np.array([3.0, 12.0, 4.0])
    right = np.array([math.cos(math.radians(25)), -math.sin(math.radians(25)), 0.0])
    corners = vertical_quad(centre, right, 4.0, 2.0)
    r = Renderer([Plane(corners, tex, SIGN_ID0, KIND_SIGN, mips=[tex])])
    pose = CameraPose(np.array([0.5, 0.0, 1.6]), math.radians(yaw_deg) % (2 * math.pi), math.radians(pitch_deg),
                      math.radians(roll_deg))
    # aim roughly at the sign so it is in view
    d = centre - pose.position_enu_m
    pose = CameraPose(pose.position_enu_m, math.atan2(d[0], d[1]) + math.radians(yaw_deg) / 10,
                      math.atan2(d[2], math.hypot(d[0], d[1])) + math.radians(pitch_deg) / 10, math.radians(roll_deg))
    res = r.render(pose, GROUND_INTRINSICS)
    tl, tr, br, bl = corners
    mid = {k: v for k, v in {"t": (tl + tr) / 2, "b": (bl + br) / 2, "l": (tl + bl) / 2, "r": (tr + br) / 2}.items()}
    c = corners.mean(axis=0)
    quads = [np.array([tl, mid["t"], c, mid["l"]]), np.array([mid["t"], tr, mid["r"], c]),
             np.array([mid["l"], c, mid["b"], bl]), np.array([c, mid["r"], br, mid["b"]])]
    whole = _project(corners, pose, GROUND_INTRINSICS)
    assert whole[:, 0].min() > 0 and whole[:, 0].max() < 640 and whole[:, 1].min() > 0 and whole[:, 1].max() < 480
    assert _boundary_distance_ok(res.ids == SIGN_ID0, whole, 1.0) <= 1.0
    for q, colour in zip(quads, QUAD_COLOURS, strict=True):
        uv = _project(q, pose, GROUND_INTRINSICS)
        close = np.all(np.abs(res.colour_bgr.astype(int) - colour) < 60, axis=2)
        assert close.sum() > 500
        assert _boundary_distance_ok(close, uv, 1.0) <= 1.0


@pytest.fixture(scope="module")
def assets():
    return WorldAssets(generate_world(4, "street"))


def _survey_view_with_sign(assets):
    w = assets.world
    for sc, _name, cam, heading, _pan in survey_viewpoints(w):
        pose = CameraPose(np.array([cam[0], cam[1], 1.6]), heading, 0.0)
        res = assets.ground_renderer.render(pose, GROUND_INTRINSICS)
        for sid in sc["sign_ids"]:
            k = next(i for i, s in enumerate(w.signs) if s["sign_id"] == sid)
            s = w.signs[k]
            uv = _project(np.array(s["corners_enu_m"]), pose, GROUND_INTRINSICS, require=False)
            if uv is None:
                continue
            inside = (uv[:, 0] > 5).all() and (uv[:, 0] < 635).all() and (uv[:, 1] > 5).all() and (uv[:, 1] < 475).all()
            z = (np.array(s["centre_enu_m"]) - pose.position_enu_m) @ pose.R_enu_from_cam[:, 2]
            if inside and (res.ids == SIGN_ID0 + k).sum() > 2000 and 4.0 < z < 14.0:
                return pose, res, s, k, uv
    raise AssertionError("no survey view shows a whole sign")


def test_world_sign_corners_match_camera_geometry(assets):
    pose, res, sign, k, uv = _survey_view_with_sign(assets)
    assert _boundary_distance_ok(res.ids == SIGN_ID0 + k, uv, 1.0) <= 1.0


def test_depth_at_sign_centre_is_the_geometric_range_within_noise(assets):
    pose, res, sign, k, uv = _survey_view_with_sign(assets)
    centre = np.array(sign["centre_enu_m"])
    z_true = float((centre - pose.position_enu_m) @ pose.R_enu_from_cam[:, 2])
    cu, cv_ = _project(centre[None], pose, GROUND_INTRINSICS)[0]
    # noiseless render depth is the exact plane depth
    assert res.depth_m[int(round(cv_)), int(round(cu))] == pytest.approx(z_true, abs=0.02)
    z16 = depth_to_z16(res.depth_m, np.random.default_rng(0))
    box = (cu - 3, cv_ - 3, cu + 3, cv_ + 3)
    z_meas = depth_at_box_m(z16, box, 0.001, window_px=7)
    sigma = float(depth_sigma_m(z_true))
    assert z_meas is not None
    assert abs(z_meas - z_true) < 3 * sigma / math.sqrt(49) * 1.25 + 0.002
    # and the per-pixel scatter over the sign follows the z^2 model
    m = (res.ids == SIGN_ID0 + k) & (z16 > 0)
    err = z16[m] * 0.001 - res.depth_m[m]
    sig_px = depth_sigma_m(res.depth_m[m])
    assert np.std(err / sig_px) == pytest.approx(1.0, abs=0.15)
    assert 0.005 < 1 - (z16[res.ids == SIGN_ID0 + k] > 0).mean() < 0.05  # random dropouts ~2 %


def test_depth_is_invalid_beyond_range_and_on_the_sky():
    z = np.array([[0.0, 0.1, 5.0, 15.9, 16.1, 40.0]], np.float32)
    out = depth_to_z16(np.repeat(z, 200, axis=0), np.random.default_rng(1))
    assert (out[:, 0] == 0).all() and (out[:, 1] == 0).all()
    assert (out[:, 4] == 0).all() and (out[:, 5] == 0).all()
    assert (out[:, 2] > 0).mean() > 0.9


def test_uav_frame_shows_the_roof_marker_where_the_geometry_says(assets):
    intr = uav_intrinsics(640, 360)
    veh = np.array([40.0, 2.0, 0.0])
    heading = math.radians(30.0)
    cam = np.array([30.0, -15.0, 50.0])
    target = veh + np.array([0, 0, 1.5])
    d = ned_from_enu(target - cam)
    from shared.geometry.camera import yaw_pitch_from_ned

    yaw, pitch = yaw_pitch_from_ned(d)
    pose = CameraPose(cam, yaw, pitch)
    res = assets.uav_renderer.render(pose, intr, assets.vehicle_planes(veh, heading), want_depth=False)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, ids, _ = det.detectMarkers(cv2.resize(res.colour_bgr, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC))
    assert ids is not None and 7 in ids.ravel()
    found = corners[list(ids.ravel()).index(7)][0] / 2.0
    expect = _project(marker_corners_enu(veh, heading), pose, intr)
    assert np.abs(found - expect).max() < 1.5


def test_occluded_preset_hides_signs_behind_trees_and_dark_preset_darkens():
    from sitl.render import apply_lighting
    from sitl.world import stop_points

    w = generate_world(3, "occluded")
    a = WorldAssets(w)
    hidden = 0
    for t in [t for t in w.trees if t["occludes"]][:3]:
        s = w.sign_by_id(t["occludes"])
        k = w.signs.index(s)
        node = np.array(next(sc["node_en_m"] for sc in w.scenes if sc["scene_id"] == s["scene_id"]))
        c, nrm = np.array(s["centre_enu_m"][:2]), np.array(s["normal_enu"][:2])
        d = np.array([-nrm[1], nrm[0]])
        if np.dot(c - node, d) > 0:
            d = -d
        cam = stop_points(w, node, d)
        v = np.array(s["centre_enu_m"]) - np.array([cam[0], cam[1], 1.6])
        pose = CameraPose(np.array([cam[0], cam[1], 1.6]), math.atan2(v[0], v[1]) % (2 * math.pi), 0.0)
        res = a.ground_renderer.render(pose, GROUND_INTRINSICS)
        uv = _project(np.array(s["corners_enu_m"]), pose, GROUND_INTRINSICS)
        ideal = _ideal_mask(uv, 480, 640).sum()
        assert ideal > 1000
        hidden += (res.ids == SIGN_ID0 + k).sum() < 0.3 * ideal
    assert hidden >= 2
    light = apply_lighting(res.colour_bgr, "light", np.random.default_rng(0))
    dark = apply_lighting(res.colour_bgr, "dark", np.random.default_rng(0))
    assert dark.mean() < 0.4 * light.mean()
    assert np.abs(light.astype(int) - res.colour_bgr).mean() < 3
