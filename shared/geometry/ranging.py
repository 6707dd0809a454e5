"""Ranging a recognised scene's features in a depth frame (Eq. 6-8 as one step).

Given the detection boxes of the features that belong to the matched scene (features of other
scenes are dropped before this), read each box's robust depth (Eq. 7), its lateral offset from the
optical axis, and combine them into the frame's range (the mean over the scene's features, as the
paper does) and, when at least two features have known positions, a full resection (position and
heading, no magnetometer). Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.geometry.camera import CameraIntrinsics
from shared.geometry.scene_geometry import (
    aerial_range_m,
    box_centre_px,
    camera_pose_from_landmarks,
    camera_position_from_landmark,
    depth_at_box_m,
    lateral_offset_m,
)


@dataclass(frozen=True)
class RangedFeature:
    """One feature seen in the frame: its ``feature_id``, box (x1, y1, x2, y2) px, depth z (m)
    along the optical axis, lateral offset x_b (m, right positive), and its landmark position
    (E, N) m in the local frame when the database has one."""

    feature_id: str
    box_xyxy_px: tuple
    depth_m: float
    lateral_m: float
    landmark_en_m: tuple | None


def range_features(depth_raw, depth_scale_m: float, intrinsics: CameraIntrinsics, features,
                   window_px: int = 7, min_depth_m: float = 0.3, max_depth_m: float = 20.0) -> list[RangedFeature]:
    """Eq. 7 for each ``(feature_id, box_xyxy_px, landmark_en_m | None)`` of the matched scene;
    features without a valid depth in [min_depth_m, max_depth_m] are left out (never guessed)."""
    out = []
    for feature_id, box, landmark in features:
        z = depth_at_box_m(depth_raw, box, depth_scale_m, window_px=window_px)
        if z is None or not min_depth_m <= z <= max_depth_m:
            continue
        u, _ = box_centre_px(*box)
        out.append(RangedFeature(str(feature_id), tuple(float(b) for b in box), z,
                                 lateral_offset_m(u, z, intrinsics.fx_px, intrinsics.cx_px),
                                 None if landmark is None else (float(landmark[0]), float(landmark[1]))))
    return out


def size_range_feature(feature_id: str, box_ref_px, H_query_from_ref, height_m: float, intrinsics: CameraIntrinsics,
                       landmark_en_m, sigma_edge_px: float = 1.5, sigma_size_rel: float = 0.03,
                       min_height_px: float = 10.0, max_range_m: float = 40.0, width_m: float = 0.0,
                       min_range_m: float = 0.0, min_ref_height_px: float = 20.0) -> tuple[RangedFeature, float] | None:
    """Eq. 10 on the ground camera: a sign of known height ``height_m`` (m, from the database)
    ranged by its height in the frame, z = S * f / p, where depth gives none.

    The sign's box in the reference photo (``box_ref_px`` x0, y0, x1, y1) is mapped into the frame
    by the feature's homography ``H_query_from_ref`` (3x3, reference -> query px); for a level
    camera and a vertical sign the box's left and right edges are vertical segments whose image
    length is exactly S f_y / z at their own depth, so p = the mean of the two mapped edges gives z
    at the box's centre column. But the survey's box is the bounding box of the sign as the survey
    camera saw it: seen obliquely, its height is the sign's near end, and its far edge stands for a
    segment longer than the sign (measured: 15-30 % short ranges on near, oblique signs). That error
    shrinks with range: it is taken as 0.45 ``width_m`` / z (a sign up to 60 deg off facing) and only
    ranges of at least ``min_range_m`` are given. Returns (RangedFeature with z along the optical
    axis and the lateral offset of the mapped centre, 1-sigma of z in m: the edges' pixel error over
    p, the size's relative error and that slant term), or None when the mapping is degenerate, the
    sign is under ``min_height_px`` tall (or under ``min_ref_height_px`` in the survey photo: a
    homography fitted on a few keypoints of a tiny sign gets its scale wrong, measured 2x once), the
    range is outside [``min_range_m``, ``max_range_m``], or anything is not finite."""
    H = np.asarray(H_query_from_ref, dtype=float)
    x0, y0, x1, y1 = (float(v) for v in box_ref_px)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)) or not (math.isfinite(height_m) and height_m > 0):
        return None
    if not y1 - y0 >= min_ref_height_px:
        return None
    c = np.array([[x0, y0, 1.0], [x1, y0, 1.0], [x1, y1, 1.0], [x0, y1, 1.0]]) @ H.T
    if np.any(np.abs(c[:, 2]) < 1e-9):
        return None
    q = c[:, :2] / c[:, 2:3]
    if not np.all(np.isfinite(q)):
        return None
    left, right = float(np.linalg.norm(q[3] - q[0])), float(np.linalg.norm(q[2] - q[1]))
    p_h = 0.5 * (left + right)
    if p_h < min_height_px or min(left, right) < 0.5 * max(left, right):  # a sheared, implausible mapping
        return None
    z = aerial_range_m(height_m, intrinsics.fy_px, p_h)
    if not (0.0 < z <= max_range_m and z >= min_range_m):
        return None
    u = float(np.mean(q[:, 0]))
    slant_rel = 0.45 * max(float(width_m), 0.0) / z
    sigma_z = z * math.sqrt((sigma_edge_px / math.sqrt(2.0) / p_h) ** 2 + sigma_size_rel ** 2 + slant_rel ** 2)
    box = (float(q[:, 0].min()), float(q[:, 1].min()), float(q[:, 0].max()), float(q[:, 1].max()))
    rf = RangedFeature(str(feature_id), box, z, lateral_offset_m(u, z, intrinsics.fx_px, intrinsics.cx_px),
                       None if landmark_en_m is None else (float(landmark_en_m[0]), float(landmark_en_m[1])))
    return rf, float(sigma_z)


@dataclass(frozen=True)
class CameraFix:
    """The camera's horizontal position (E, N) m in the local frame, the heading used or found
    (rad), how it was obtained (``"resection"`` or ``"eq8"``), the number of features and the
    RMS residual of the resection (m; 0 for Eq. 8)."""

    position_en_m: np.ndarray
    heading_rad: float
    method: str
    n_features: int
    rms_residual_m: float


def locate_camera(ranged: list[RangedFeature], scene_en_m, heading_rad: float | None,
                  min_spread_m: float = 1.0) -> CameraFix | None:
    """Camera position from the ranged features of one scene.

    With >= 2 features of known position whose camera-frame spread is at least ``min_spread_m``,
    a resection gives position and heading. Otherwise Eq. 8 from the scene coordinate
    ``scene_en_m`` (the Eq. 5 centroid), the mean depth and mean lateral offset of the features,
    and ``heading_rad`` (from the filter); None when there is no heading or no feature."""
    if not ranged:
        return None
    known = [f for f in ranged if f.landmark_en_m is not None]
    if len(known) >= 2:
        cam = np.array([[f.lateral_m, f.depth_m] for f in known])
        if float(np.max(np.ptp(cam, axis=0))) >= min_spread_m:
            pos, hdg, rms = camera_pose_from_landmarks([f.landmark_en_m for f in known], cam[:, 1], cam[:, 0])
            return CameraFix(pos, hdg, "resection", len(known), rms)
    if heading_rad is None or not math.isfinite(heading_rad):
        return None
    z = float(np.mean([f.depth_m for f in ranged]))
    xb = float(np.mean([f.lateral_m for f in ranged]))
    pos = camera_position_from_landmark(np.asarray(scene_en_m, dtype=float), z, xb, heading_rad)
    return CameraFix(pos, heading_rad % (2 * math.pi), "eq8", len(ranged), 0.0)
