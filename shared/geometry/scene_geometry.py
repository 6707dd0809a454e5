"""Ground-side geometry: Eq. 5 (scene centroid), Eq. 6-7 (depth), Eq. 8 (camera position from a
landmark), Eq. 9-10 (feature size and aerial range).

Local frame: ENU metres (x East, y North) around an explicit origin; headings clockwise from
North in rad. Pure numpy, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from shared.geometry.geodesy import GeodeticOrigin, enu_from_geodetic, geodetic_from_enu
from shared.geometry.units import wrap_2pi
from shared.geometry.validation import require_finite, require_positive

COLLINEAR_REL_AREA = 1e-9
"""Eq. 5: a polygon whose |area| is below this fraction of its bounding-box area is collinear."""


def polygon_centroid_m(points_xy_m) -> np.ndarray:
    """Eq. 5: centroid (x_c, y_c) of the polygon through the scene's feature points, in metres.

    Args:
        points_xy_m: (n, 2) feature coordinates in a local metric frame (ENU x East, y North),
            in polygon order (the ring is closed implicitly: x_n = x_0).

    A = 1/2 sum(x_i y_{i+1} - x_{i+1} y_i);
    x_c = 1/(6A) sum((x_i + x_{i+1})(x_i y_{i+1} - x_{i+1} y_i)), y_c likewise.
    Degenerate cases: one point -> the point; two -> the midpoint; collinear (|A| ~ 0, also any
    self-cancelling ring) -> the mean of the points. Works for either orientation.
    """
    pts = np.asarray(points_xy_m, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] == 0:
        raise ValueError(f"points_xy_m must be a non-empty (n, 2) array, got shape {pts.shape}")
    require_finite(points_xy_m=pts)
    n = pts.shape[0]
    if n == 1:
        return pts[0].copy()
    if n == 2:
        return pts.mean(axis=0)
    # Shift to the mean first: same centroid, far better conditioned far from the origin.
    mean = pts.mean(axis=0)
    p = pts - mean
    x, y = p[:, 0], p[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cross = x * y1 - x1 * y
    area = 0.5 * cross.sum()
    extent = np.ptp(p, axis=0)
    bbox_area = float(extent[0] * extent[1]) or float(max(extent) ** 2)
    if bbox_area == 0.0 or abs(area) <= COLLINEAR_REL_AREA * bbox_area:
        return mean
    cx = ((x + x1) * cross).sum() / (6.0 * area)
    cy = ((y + y1) * cross).sum() / (6.0 * area)
    return np.array([cx, cy]) + mean


def centroid_geodetic(lat_deg, lon_deg) -> tuple[float, float]:
    """Eq. 5 on WGS84 feature coordinates: computed in a local ENU plane anchored at the first
    point (never on raw degrees), returned as (lat_deg, lon_deg)."""
    lat = np.atleast_1d(np.asarray(lat_deg, dtype=float))
    lon = np.atleast_1d(np.asarray(lon_deg, dtype=float))
    if lat.shape != lon.shape or lat.ndim != 1 or lat.size == 0:
        raise ValueError(f"lat_deg and lon_deg must be equal-length 1-D, got {lat.shape}, {lon.shape}")
    origin = GeodeticOrigin(float(lat[0]), float(lon[0]), 0.0)
    enu = enu_from_geodetic(lat, lon, np.zeros_like(lat), origin)
    c = polygon_centroid_m(enu[:, :2])
    clat, clon, _ = geodetic_from_enu([c[0], c[1], 0.0], origin)
    return float(clat), float(clon)


def stereo_depth_m(focal_px: float, baseline_m: float, disparity_px):
    """Eq. 6: depth z = f * b / d (m) from focal length f (px), baseline b (m) and disparity
    d = x_l - x_r (px). A disparity <= 0 has no depth (point at or beyond infinity):
    ``ValueError``."""
    require_positive(focal_px=focal_px, baseline_m=baseline_m)
    require_finite(disparity_px=disparity_px)
    d = np.asarray(disparity_px, dtype=float)
    if np.any(d <= 0):
        raise ValueError(f"disparity_px must be > 0 for a finite depth, got {disparity_px!r}")
    z = focal_px * baseline_m / d
    return float(z) if z.ndim == 0 else z


def box_centre_px(x1_px: float, y1_px: float, x2_px: float, y2_px: float) -> tuple[float, float]:
    """Eq. 7: centre of a detection box: x3 = x1 + 0.5 (x2 - x1), y3 = y1 + 0.5 (y2 - y1) (px)."""
    require_finite(x1_px=x1_px, y1_px=y1_px, x2_px=x2_px, y2_px=y2_px)
    return x1_px + 0.5 * (x2_px - x1_px), y1_px + 0.5 * (y2_px - y1_px)


def depth_at_box_m(depth_raw, box_xyxy_px, depth_scale_m: float, window_px: int = 5,
                   min_valid_fraction: float = 0.3) -> float | None:
    """Eq. 7, robust: median depth (m) of the valid pixels in a ``window_px`` square at the
    box centre of a raw depth image (RealSense Z16: 0 = invalid, metres = raw * depth_scale_m).

    Returns None when fewer than ``min_valid_fraction`` of the window's pixels are valid, or
    the window lies outside the image: no depth is better than a wrong one.
    """
    depth = np.asarray(depth_raw)
    if depth.ndim != 2:
        raise ValueError(f"depth_raw must be a 2-D image, got shape {depth.shape}")
    require_positive(depth_scale_m=depth_scale_m, window_px=window_px)
    u, v = box_centre_px(*box_xyxy_px)
    half = int(window_px) // 2
    r0, r1 = int(round(v)) - half, int(round(v)) + half + 1
    c0, c1 = int(round(u)) - half, int(round(u)) + half + 1
    h, w = depth.shape
    r0, c0, r1, c1 = max(r0, 0), max(c0, 0), min(r1, h), min(c1, w)
    if r0 >= r1 or c0 >= c1:
        return None
    patch = depth[r0:r1, c0:c1].astype(float)
    valid = patch[(patch > 0) & np.isfinite(patch)]
    if valid.size < min_valid_fraction * patch.size or valid.size == 0:
        return None
    return float(np.median(valid)) * depth_scale_m


def lateral_offset_m(u_px: float, depth_m: float, fx_px: float, cx_px: float) -> float:
    """Lateral offset x_b (m, positive to the right of the optical axis) of a point at image
    column ``u_px`` and z-depth ``depth_m`` (pinhole: x_b = z (u - cx) / fx)."""
    require_finite(u_px=u_px, cx_px=cx_px)
    require_positive(depth_m=depth_m, fx_px=fx_px)
    return depth_m * (u_px - cx_px) / fx_px


def camera_position_from_landmark(landmark_en_m, range_m: float, lateral_m: float,
                                  heading_rad: float) -> np.ndarray:
    """Eq. 8, exact rotation form: camera position (E, N) in metres from a landmark.

    Args:
        landmark_en_m: landmark (scene coordinate) (x_I, y_I) in local ENU metres.
        range_m: forward distance z from camera to landmark along the (level) optical axis, m.
        lateral_m: offset x_b of the landmark to the right of the optical axis, m.
        heading_rad: camera heading theta_c, clockwise from North, rad (any value; normalised).

    With forward f = (sin th, cos th) and right r = (cos th, -sin th) in (E, N):
    ``camera = landmark - z * f - x_b * r``. At th = 0, 90, 180, 270 deg this is the paper's
    quadrant table with its lost minus signs restored: (x_I - x_b, y_I - z), (x_I - z, y_I + x_b),
    (x_I + x_b, y_I + z), (x_I + z, y_I - x_b). Unlike the table it is continuous in heading.
    """
    lm = np.asarray(landmark_en_m, dtype=float)
    if lm.shape != (2,):
        raise ValueError(f"landmark_en_m must be (E, N), got shape {lm.shape}")
    require_finite(landmark_en_m=lm, range_m=range_m, lateral_m=lateral_m, heading_rad=heading_rad)
    if range_m < 0:
        raise ValueError(f"range_m must be >= 0, got {range_m}")
    th = wrap_2pi(heading_rad)
    s, c = math.sin(th), math.cos(th)
    forward = np.array([s, c])
    right = np.array([c, -s])
    return lm - range_m * forward - lateral_m * right


def camera_position_quadrant_table(landmark_en_m, range_m: float, lateral_m: float,
                                   heading_rad: float) -> np.ndarray:
    """Eq. 8 as the paper tabulates it (signs restored): the rotation form snapped to the
    nearest of 0/90/180/270 deg by the quadrants [315, 45), [45, 135), [135, 225), [225, 315).
    Kept for comparison with the paper; the product uses :func:`camera_position_from_landmark`.
    """
    th = wrap_2pi(heading_rad)
    snapped = (round(th / (math.pi / 2)) % 4) * (math.pi / 2)
    return camera_position_from_landmark(landmark_en_m, range_m, lateral_m, snapped)


def feature_size_m(depth_ground_m: float, size_ground_px: float, focal_depth_px: float) -> float:
    """Eq. 9: real size of a feature (m) from the ground camera: S = z_ground * p_ground / f_depth
    with z the feature's depth (m), p its size in the image (px), f the focal length (px)."""
    require_positive(depth_ground_m=depth_ground_m, size_ground_px=size_ground_px,
                     focal_depth_px=focal_depth_px)
    return depth_ground_m * size_ground_px / focal_depth_px


def aerial_range_m(feature_size_m_: float, focal_uav_px: float, size_aerial_px: float) -> float:
    """Eq. 10: range (m) from the UAV camera to a feature of known size: z = S * f_UAV / p_aerial
    with S the feature size (m, Eq. 9), f_UAV the UAV focal length (px), p its size in the
    UAV image (px). Valid for a feature roughly facing the camera (size measured across the
    line of sight)."""
    require_positive(feature_size_m=feature_size_m_, focal_uav_px=focal_uav_px,
                     size_aerial_px=size_aerial_px)
    return feature_size_m_ * focal_uav_px / size_aerial_px


def camera_pose_from_landmarks(landmarks_en_m, ranges_m, laterals_m) -> tuple[np.ndarray, float, float]:
    """Camera position *and* heading from two or more landmarks of known position (a 2-D
    resection, no magnetometer needed): the rigid transform that best maps the landmarks' camera
    coordinates (lateral x_b to the right, forward z: Eq. 7-8 measurements) onto their local ENU
    positions (least squares, Kabsch in 2-D).

    Args:
        landmarks_en_m: (n, 2) landmark positions (E, N), m, n >= 2.
        ranges_m: (n,) forward depth z of each landmark, m.
        laterals_m: (n,) lateral offset x_b of each landmark, m (right positive).

    Returns ``(camera_en_m, heading_rad, rms_residual_m)``; heading clockwise from North in
    [0, 2 pi). With exact inputs this inverts :func:`camera_position_from_landmark` for every
    landmark at once. Raises ``ValueError`` when the landmarks are (nearly) coincident.
    """
    world = np.asarray(landmarks_en_m, dtype=float)
    z = np.asarray(ranges_m, dtype=float).reshape(-1)
    xb = np.asarray(laterals_m, dtype=float).reshape(-1)
    if world.ndim != 2 or world.shape[1] != 2 or world.shape[0] < 2 or z.shape != (world.shape[0],) \
            or xb.shape != z.shape:
        raise ValueError("need n >= 2 landmarks (n, 2) with n ranges and n lateral offsets")
    require_finite(landmarks_en_m=world, ranges_m=z, laterals_m=xb)
    # camera-frame points in a right-handed (right, forward) = (x, y) plane, like (E, N) at heading 0
    cam = np.stack([xb, z], axis=1)
    wc, cc = world.mean(axis=0), cam.mean(axis=0)
    W, C = world - wc, cam - cc
    if np.sum(C * C) < 1e-6:
        raise ValueError("landmarks coincide in the camera frame: heading is unobservable")
    # rotation R (2x2) minimising |R C - W|: world = R cam + t
    M = C.T @ W
    angle = math.atan2(M[0, 1] - M[1, 0], M[0, 0] + M[1, 1])
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s], [s, c]])
    t = wc - R @ cc
    resid = world - (cam @ R.T + t)
    # R rotates (right, forward) into (E, N): forward (0, 1) -> (sin th, cos th) means R = rot(-th)
    heading = wrap_2pi(-angle)
    return t, heading, float(np.sqrt(np.mean(np.sum(resid * resid, axis=1))))


def heading_change_from_homography(H, intrinsics_K) -> float:
    """Rotation about the camera's vertical axis (rad, positive = turned right/clockwise seen
    from above) between a reference photo and a live frame related by the homography ``H``
    (reference pixels -> live pixels), assuming the camera mostly rotated: R = K^-1 H K,
    projected onto the nearest rotation. Adds to the reference photo's heading."""
    Hm = np.asarray(H, dtype=float)
    K = np.asarray(intrinsics_K, dtype=float)
    if Hm.shape != (3, 3) or K.shape != (3, 3):
        raise ValueError("H and intrinsics_K must be 3x3")
    require_finite(H=Hm, intrinsics_K=K)
    A = np.linalg.inv(K) @ Hm @ K
    det = np.linalg.det(A)
    if abs(det) < 1e-12:
        raise ValueError("degenerate homography")
    A = A / np.cbrt(det)
    U, _, Vt = np.linalg.svd(A)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1, 1, -1]) @ Vt
    # R maps reference-camera rays to live-camera rays: live = R ref. A heading change of +d (turn
    # right) makes a fixed world ray appear rotated by -d about the camera y (down) axis.
    return -math.atan2(R[0, 2], R[2, 2])
