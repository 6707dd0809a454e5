"""Aerial ranging of signs by their size (Wang et al. 2025, section 3.1, Eq. 9-10), and the UAV
camera position it gives with the pixel -> world ray of Eq. 13-15.

- Eq. 9, :func:`sign_size_from_depth`: a sign's real width and height (m) from one ground-camera
  RGB-D photo and the sign's box in it, S = z_ground * p_ground / f_depth applied per pixel: the
  box's pixels are back-projected with their depth, a vertical plane is fitted to them (robustly),
  the box's left and right edges are intersected with it (width) and the nearer vertical edge's
  rows are scaled by its depth (height). The fitted plane also gives the sign's facing direction
  (its front normal). Assumes a level ground camera (the survey camera is) and a vertical sign.
- Eq. 10, :func:`aerial_range_m_from_outline`: the range UAV camera -> sign centre from the
  sign's outline in a UAV frame, z = S * f_UAV / p_aerial. A vertical sign seen from above is
  foreshortened (in height by the depression angle, in width by the azimuth off its normal): with
  the sign's stored normal, S * f_UAV is replaced by the size the sign's model would have in the
  image at unit range along the measured line of sight (the exact foreshortening of a small
  planar sign), iterated for perspective; without a normal the less foreshortened dimension's
  Eq. 10 range is used (an upper bound of the range: its bias is measured in
  ``benchmarks/aerial_ranging.py``).
- :func:`uav_camera_from_sign`: UAV camera = sign centre - z_aerial * ray (Eq. 13-15), with an
  honest covariance from the range error (pixel size error, size error, normal error) and the
  angle noise (gimbal attitude, pixel error).

Frames: camera x right, y down, z forward (OpenCV); world NED (m). Sign outlines are 4 pixel
corners TL, TR, BR, BL as seen from the sign's front.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.geometry.accuracy import horizontal_accuracy_m
from shared.geometry.camera import CameraIntrinsics
from shared.geometry.validation import as_vector, require_finite, require_positive

UP_NED = np.array([0.0, 0.0, -1.0])


class NoAerialSolution(ValueError):
    """No aerial range / position for this sign in this frame (the reason is the message): line
    of sight at or above the horizon, sign seen edge-on, degenerate outline,
    non-finite input. No position is better than a wrong one."""


# --- Eq. 9 on the ground camera's depth ---------------------------------------------------------

@dataclass(frozen=True)
class DepthSize:
    """Eq. 9 result of one ground photo: ``width_m``, ``height_m`` of the sign, its front normal
    in the camera frame (unit, horizontal: y = 0, pointing at the camera), the number of depth
    pixels the plane was fitted on and the depth (m) of the sign's centre."""

    width_m: float
    height_m: float
    normal_cam: np.ndarray
    n_points: int
    depth_m: float


def _robust_inverse_depth_line(a: np.ndarray, w: np.ndarray, rng: np.random.Generator,
                               iterations: int = 200) -> tuple[float, float, np.ndarray]:
    """RANSAC + iterated least squares of the inverse depth w = 1/z = A * a + B over the pixels'
    ray slopes a = (u - cx) / fx: a vertical plane m . p = 1, m = (A, 0, B), is linear in the
    inverse depth, and the stereo depth noise (sigma_z proportional to z^2) is constant in it."""
    n_pts = len(a)
    spread = float(np.median(np.abs(w - np.median(w)))) * 1.4826
    tol = max(3.0 * spread, 2e-3) if spread > 0 else 2e-3
    best = None
    for _ in range(iterations):
        i, j = (int(v) for v in rng.integers(0, n_pts, 2))
        if i == j or abs(a[j] - a[i]) < 1e-6:
            continue
        A = (w[j] - w[i]) / (a[j] - a[i])
        B = w[i] - A * a[i]
        inl = np.abs(w - (A * a + B)) <= tol
        if best is None or inl.sum() > best.sum():
            best = inl
    if best is None or best.sum() < 2:
        raise NoAerialSolution("depth points do not define a plane")
    inl = best
    A = B = 0.0
    for _ in range(6):
        X = np.column_stack([a[inl], np.ones(int(inl.sum()))])
        (A, B), *_ = np.linalg.lstsq(X, w[inl], rcond=None)
        res = w - (A * a + B)
        mad = float(np.median(np.abs(res[inl]))) * 1.4826
        new = np.abs(res) <= max(3.0 * mad, 1e-4)
        if new.sum() < 2 or np.array_equal(new, inl):
            break
        inl = new
    return float(A), float(B), inl


def sign_size_from_depth(depth_m, box_px, intrinsics: CameraIntrinsics, min_points: int = 30,
                         seed: int = 0) -> DepthSize:
    """Eq. 9 (S = z_ground * p_ground / f_depth) for one sign box of a level RGB-D ground photo.

    Args:
        depth_m: depth image (m, optical-axis depth z, aligned with the colour image), 0 or NaN =
            invalid.
        box_px: (x0, y0, x1, y1) pixel-edge box of the sign's visible part (x0 <= u < x1).
        intrinsics: the depth (= aligned colour) camera's intrinsics.
        min_points: valid depth pixels needed inside the box.

    Raises :class:`NoAerialSolution` when the box has too few valid depth pixels, no vertical plane
    fits them, or the plane is seen edge-on; ``ValueError`` for bad arguments.
    """
    depth = np.asarray(depth_m, dtype=float)
    if depth.ndim != 2:
        raise ValueError(f"depth_m must be a 2-D image, got shape {depth.shape}")
    box = as_vector("box_px", box_px, 4)
    x0, y0, x1, y1 = (float(v) for v in box)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"box_px needs x0 < x1 and y0 < y1, got {box.tolist()}")
    h, w = depth.shape
    c0, c1 = max(int(math.floor(x0)), 0), min(int(math.ceil(x1)), w)
    r0, r1 = max(int(math.floor(y0)), 0), min(int(math.ceil(y1)), h)
    if c0 >= c1 or r0 >= r1:
        raise NoAerialSolution(f"box {box.tolist()} lies outside the {w}x{h} depth image")
    patch = depth[r0:r1, c0:c1]
    vv, uu = np.nonzero(np.isfinite(patch) & (patch > 0))
    if len(vv) < min_points:
        raise NoAerialSolution(f"{len(vv)} valid depth pixels in the box (need {min_points})")
    if len(vv) > 4000:  # plenty for a plane; keeps the fit fast on big boxes
        keep = np.random.default_rng(seed).choice(len(vv), 4000, replace=False)
        vv, uu = vv[keep], uu[keep]
    z = patch[vv, uu]
    slope = (uu + c0 + 0.5 - intrinsics.cx_px) / intrinsics.fx_px  # pixel centres, ray x / z
    A, B, inl = _robust_inverse_depth_line(slope, 1.0 / z, np.random.default_rng(seed))
    if inl.sum() < min_points:
        raise NoAerialSolution(f"{int(inl.sum())} depth pixels on the sign's plane (need {min_points})")

    def depth_at_column(u_edge_px: float) -> float:
        # Eq. 9 per pixel: the plane's depth on the ray through this column, z = 1 / (A a + B)
        w_edge = A * (u_edge_px - intrinsics.cx_px) / intrinsics.fx_px + B
        if w_edge <= 1e-6:
            raise NoAerialSolution("the sign's plane is seen edge-on")
        return 1.0 / w_edge

    z_left, z_right = depth_at_column(x0), depth_at_column(x1)
    p_left = np.array([z_left * (x0 - intrinsics.cx_px) / intrinsics.fx_px, z_left])
    p_right = np.array([z_right * (x1 - intrinsics.cx_px) / intrinsics.fx_px, z_right])
    width = float(np.linalg.norm(p_right - p_left))
    # Rows: with a level camera the sign's horizontal top and bottom edges are straight lines from
    # its left corner to its right one; the box's top row is the top edge's extreme end (the
    # nearer end when that edge is above the camera, the farther one below it), and the same for
    # the bottom. Eq. 9 on each: height above the camera = (cy - v) * z_end / f.
    z_near, z_far = min(z_left, z_right), max(z_left, z_right)
    dv_top, dv_bot = intrinsics.cy_px - y0, intrinsics.cy_px - y1
    up_top = dv_top * (z_near if dv_top > 0 else z_far) / intrinsics.fy_px
    up_bot = dv_bot * (z_far if dv_bot > 0 else z_near) / intrinsics.fy_px
    height = float(up_top - up_bot)
    if height <= 0:
        raise NoAerialSolution("the box gives no positive height")
    normal = -np.array([A, 0.0, B]) / math.hypot(A, B)  # the plane m . p = 1, m = (A, 0, B); towards the camera
    zc = depth_at_column(0.5 * (x0 + x1))
    require_finite(width_m=width, height_m=height)
    return DepthSize(width, height, normal, int(inl.sum()), float(zc))


def normal_enu_from_level_camera(normal_cam, heading_rad: float) -> np.ndarray:
    """A camera-frame direction of a level camera with heading ``heading_rad`` (clockwise from
    North) -> ENU (unit)."""
    v = as_vector("normal_cam", normal_cam, 3)
    require_finite(heading_rad=heading_rad)
    fwd = np.array([math.sin(heading_rad), math.cos(heading_rad), 0.0])
    right = np.array([math.cos(heading_rad), -math.sin(heading_rad), 0.0])
    out = v[0] * right + v[2] * fwd + v[1] * np.array([0.0, 0.0, -1.0])
    return out / np.linalg.norm(out)


# --- Eq. 10 from the outline in a UAV frame ------------------------------------------------------

def sign_corners_ned(centre_ned_m, normal_ned, width_m: float, height_m: float) -> np.ndarray:
    """The 4 corners (TL, TR, BR, BL seen from the front) of a vertical sign, NED (m)."""
    c = as_vector("centre_ned_m", centre_ned_m, 3)
    n = as_vector("normal_ned", normal_ned, 3)
    require_positive(width_m=width_m, height_m=height_m)
    n = n - UP_NED * float(n @ UP_NED)  # signs are vertical: their normal is horizontal
    nn = np.linalg.norm(n)
    if nn < 1e-6:
        raise ValueError("normal_ned is vertical: a vertical sign needs a horizontal normal")
    n = n / nn
    right = np.cross(UP_NED, n)
    hw, hh = 0.5 * width_m, 0.5 * height_m
    return np.array([c - right * hw + UP_NED * hh, c + right * hw + UP_NED * hh,
                     c + right * hw - UP_NED * hh, c - right * hw - UP_NED * hh])


def _poly_area_px2(q: np.ndarray) -> float:
    x, y = q[:, 0], q[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def outline_centre_px(outline_px) -> np.ndarray:
    """Image of a planar rectangle's centre: the intersection of its outline's diagonals (exact
    under perspective, unlike the mean of the corners)."""
    q = np.asarray(outline_px, float)
    p1, p3, p2, p4 = q[0], q[2], q[1], q[3]
    d1, d2 = p3 - p1, p4 - p2
    den = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(den) < 1e-9:
        raise NoAerialSolution("degenerate sign outline (parallel diagonals)")
    t = ((p2[0] - p1[0]) * d2[1] - (p2[1] - p1[1]) * d2[0]) / den
    return p1 + t * d1


@dataclass(frozen=True)
class AerialRange:
    """Eq. 10 result: ``range_m`` (camera -> sign centre), the unit ray to the centre (NED), the
    centre pixel, ``p_aerial_px`` (the measured size: sqrt of the outline's area, or the length of
    the dimension used), ``facing_cos`` (|cos| of the angle between the line of sight and the
    sign's normal; None without a normal), ``depression_rad`` of the line of sight and
    ``method`` (``"normal"``: foreshortening corrected with the stored normal;
    ``"less_foreshortened"``: no normal, Eq. 10 on the dimension giving the shorter range)."""

    range_m: float
    ray_ned: np.ndarray
    centre_px: np.ndarray
    p_aerial_px: float
    facing_cos: float | None
    depression_rad: float
    method: str
    range_less_foreshortened_m: float = float("nan")
    """The range without the normal (the less foreshortened dimension's Eq. 10), for comparison."""


def aerial_range_m_from_outline(outline_px, intrinsics: CameraIntrinsics, R_ned_from_cam, width_m: float,
                                height_m: float, normal_ned=None, min_depression_rad: float = math.radians(2.0),
                                min_facing_cos: float = 0.25, min_size_px: float = 8.0,
                                iterations: int = 4) -> AerialRange:
    """Eq. 10, z_aerial = S_feature * f_UAV / p_aerial, for a vertical sign of known ``width_m`` x
    ``height_m`` whose outline (4 corners TL, TR, BR, BL, px) is measured in a UAV frame.

    With ``normal_ned`` (the sign's front normal, from the database) the foreshortening is exact:
    the sign's model is placed on the measured line of sight at the current range estimate,
    projected, and the range scaled by sqrt(model area / measured area) until it converges (Eq. 10
    with S * f_UAV the model's image size at unit range). Without it: the smaller of the two
    Eq. 10 ranges (width, height), the less foreshortened one.

    Raises :class:`NoAerialSolution` for a line of sight less than ``min_depression_rad`` below
    the horizon (at or above it: a UAV sees signs below it), a sign seen more edge-on than
    ``min_facing_cos`` (|cos| of the line of sight to its normal axis), an outline smaller than
    ``min_size_px`` or degenerate, and any non-finite input.
    """
    try:
        q = np.asarray(outline_px, dtype=float).reshape(4, 2)
        R = np.asarray(R_ned_from_cam, dtype=float).reshape(3, 3)
        require_finite(outline_px=q, R_ned_from_cam=R, width_m=width_m, height_m=height_m)
        require_positive(width_m=width_m, height_m=height_m)
        if normal_ned is not None:
            require_finite(normal_ned=normal_ned)
    except ValueError as exc:
        raise NoAerialSolution(f"bad input: {exc}") from None
    f_px = 0.5 * (intrinsics.fx_px + intrinsics.fy_px)
    centre = outline_centre_px(q)
    ray_cam = np.array([(centre[0] - intrinsics.cx_px) / intrinsics.fx_px,
                        (centre[1] - intrinsics.cy_px) / intrinsics.fy_px, 1.0])
    ray_cam /= np.linalg.norm(ray_cam)
    ray = R @ ray_cam
    depression = math.asin(max(-1.0, min(1.0, float(ray[2]))))
    if depression < min_depression_rad:
        raise NoAerialSolution(f"line of sight {math.degrees(depression):.1f} deg below the horizon (need "
                               f"{math.degrees(min_depression_rad):.1f}): at or above it there is no aerial fix")
    p_w = 0.5 * (np.linalg.norm(q[1] - q[0]) + np.linalg.norm(q[2] - q[3]))
    p_h = 0.5 * (np.linalg.norm(q[3] - q[0]) + np.linalg.norm(q[2] - q[1]))
    area = _poly_area_px2(q)
    if min(p_w, p_h) < 1e-6 or math.sqrt(area) < min_size_px:
        raise NoAerialSolution(f"sign outline too small ({p_w:.1f} x {p_h:.1f} px, need sqrt(area) >= {min_size_px})")
    # Eq. 10 per dimension: S * f / p is the sign's depth along the optical axis (its image scale
    # is f / z for a sign parallel to the image plane); the range along the line of sight to its
    # centre is that depth / cos(angle off the axis) = z / ray_cam[2] (6 % more at 20 deg off axis)
    off_axis = float(ray_cam[2])
    z_w = width_m * f_px / p_w / off_axis
    z_h = height_m * f_px / p_h / off_axis
    if normal_ned is None:
        z = min(z_w, z_h)
        return AerialRange(float(z), ray, centre, float(p_w if z_w <= z_h else p_h), None, depression,
                           "less_foreshortened", float(z))
    n = np.asarray(normal_ned, float) - UP_NED * float(np.asarray(normal_ned, float) @ UP_NED)
    if np.linalg.norm(n) < 1e-6:
        raise NoAerialSolution("the stored normal is vertical")
    n /= np.linalg.norm(n)
    # Foreshortening depends on |cos| only, and a normal from depth is an axis (depth cannot tell
    # a sign's front from its back): the recogniser matched the sign's face, so it faces us.
    facing = abs(float(n @ ray))
    if facing < min_facing_cos:
        raise NoAerialSolution(f"the sign is seen edge-on (cos {facing:.2f} < {min_facing_cos})")
    z = min(z_w, z_h)
    Rt = R.T
    for _ in range(iterations):
        corners = sign_corners_ned(ray * z, n, width_m, height_m)  # camera at the origin
        pc = corners @ Rt.T  # camera frame
        if np.any(pc[:, 2] <= 1e-6):
            raise NoAerialSolution("the sign's model is behind the camera at this range")
        model = np.column_stack([intrinsics.fx_px * pc[:, 0] / pc[:, 2] + intrinsics.cx_px,
                                 intrinsics.fy_px * pc[:, 1] / pc[:, 2] + intrinsics.cy_px])
        z_new = z * math.sqrt(_poly_area_px2(model) / area)
        if abs(z_new - z) < 1e-4 * z:
            z = z_new
            break
        z = z_new
    if not math.isfinite(z) or z <= 0:
        raise NoAerialSolution("no finite range")
    return AerialRange(float(z), ray, centre, float(math.sqrt(area)), facing, depression, "normal",
                       float(min(z_w, z_h)))


@dataclass(frozen=True)
class AerialNoise:
    """1-sigma errors of an aerial-sign fix: ``sigma_outline_px`` (each corner of the outline),
    ``sigma_size_rel`` (the sign's size, relative), ``sigma_normal_rad`` (its stored normal's
    direction), ``sigma_angle_rad`` (gimbal attitude: the ray's direction), ``sigma_sign_position_m``
    (the sign's surveyed coordinate, horizontal)."""

    sigma_outline_px: float = 1.5
    sigma_size_rel: float = 0.03
    sigma_normal_rad: float = math.radians(5.0)
    sigma_angle_rad: float = math.radians(1.0)
    sigma_sign_position_m: float = 0.3

    def __post_init__(self) -> None:
        require_positive(sigma_outline_px=self.sigma_outline_px, sigma_size_rel=self.sigma_size_rel,
                         sigma_normal_rad=self.sigma_normal_rad, sigma_angle_rad=self.sigma_angle_rad,
                         sigma_sign_position_m=self.sigma_sign_position_m)


@dataclass(frozen=True)
class AerialFix:
    """The UAV camera's position (NED, m) from one sign, its 3x3 covariance (m^2), the range and
    its 1-sigma (m) and the sign's id."""

    camera_ned_m: np.ndarray
    cov_ned_m2: np.ndarray
    range_m: float
    sigma_range_m: float
    feature_id: str
    method: str
    range_less_foreshortened_m: float = float("nan")

    @property
    def sigma_horizontal_m(self) -> float:
        return horizontal_accuracy_m(self.cov_ned_m2)


def range_sigma_m(rng: AerialRange, noise: AerialNoise, intrinsics: CameraIntrinsics) -> float:
    """1-sigma of the Eq. 10 range: the relative error of the measured size (outline corners:
    sigma_outline_px over the size in px), of the sign's size, and of the foreshortening (the normal's
    error times tan of the facing angle; without a normal the unknown foreshortening of the dimension
    used, taken as uniform in [0, 1 - its cosine] -> conservative 30 %)."""
    rel_p = noise.sigma_outline_px / rng.p_aerial_px
    if rng.facing_cos is not None:
        c = min(max(rng.facing_cos, 1e-3), 1.0)
        rel_f = math.tan(math.acos(c)) * noise.sigma_normal_rad
    else:
        rel_f = 0.3
    return rng.range_m * math.sqrt(rel_p ** 2 + noise.sigma_size_rel ** 2 + rel_f ** 2)


def uav_camera_from_sign(sign_ned_m, rng: AerialRange, noise: AerialNoise, intrinsics: CameraIntrinsics,
                         feature_id: str = "") -> AerialFix:
    """UAV camera position = sign centre - z_aerial * ray (Eq. 10 range on the Eq. 13-15 ray),
    with covariance sigma_z^2 * r r^T + z^2 * sigma_theta^2 * (I - r r^T) + the sign's coordinate
    error (horizontal), sigma_theta = the gimbal attitude error and the centre pixel's error.
    Raises :class:`NoAerialSolution` when anything is not finite."""
    try:
        s = as_vector("sign_ned_m", sign_ned_m, 3)
        require_finite(sign_ned_m=s, ray_ned=rng.ray_ned, range_m=rng.range_m)
    except ValueError as exc:
        raise NoAerialSolution(f"bad input: {exc}") from None
    r = rng.ray_ned / np.linalg.norm(rng.ray_ned)
    z = rng.range_m
    cam = s - z * r
    sz = range_sigma_m(rng, noise, intrinsics)
    f_px = 0.5 * (intrinsics.fx_px + intrinsics.fy_px)
    s_theta = math.hypot(noise.sigma_angle_rad, noise.sigma_outline_px / f_px)
    rr = np.outer(r, r)
    cov = sz ** 2 * rr + (z * s_theta) ** 2 * (np.eye(3) - rr)
    cov[:2, :2] += np.eye(2) * noise.sigma_sign_position_m ** 2
    if not (np.all(np.isfinite(cam)) and np.all(np.isfinite(cov))):
        raise NoAerialSolution("non-finite aerial fix")
    return AerialFix(cam, cov, float(z), float(sz), feature_id, rng.method, rng.range_less_foreshortened_m)
