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

from shared.camera import CameraIntrinsics
from shared.scene_geometry import (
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
