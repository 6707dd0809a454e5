"""Fast textured-plane renderer for the synthetic world.

Each textured quad (ground, facade, sign, tree, vehicle face) is drawn with one
``cv2.warpPerspective`` of its texture through the plane-induced homography
``H = K [R^T (TR - TL) / w, R^T (BL - TL) / h, R^T (TL - c) + ...]`` restricted to the quad's
projected bounding box, masked by its near-plane-clipped polygon, and composited through a
z-buffer whose per-pixel depth is analytic for a plane: ``z = d_c / (n_c . r)`` with ``r`` the
pixel's ray ``((u - cx) / fx, (v - cy) / fy, 1)`` (so the depth image is the exact z-depth of
what is drawn, like a RealSense's aligned depth). Textures are mip-mapped to avoid aliasing.

Pixel convention: OpenCV's, integer (u, v) at pixel centres, the projection of a camera-frame
point is ``u = fx x / z + cx`` (:func:`shared.geometry.camera.pixel_from_camera_point`). Texture pixel
centres sit at ``(col + 0.5) / width`` of the quad's TL -> TR edge, so the texture's outer edges map
exactly onto the quad's corners.

Camera poses are earth-frame gimbal angles (``shared.geometry.camera.R_ned_from_camera``: yaw clockwise from
North, pitch negative looking down, roll about the boresight) at an ENU position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from shared.geometry.camera import CameraIntrinsics, R_ned_from_camera
from shared.geometry.geodesy import ENU_FROM_NED

GROUND_INTRINSICS = CameraIntrinsics(fx_px=615.0, fy_px=615.0, cx_px=320.0, cy_px=240.0, width_px=640,
                                     height_px=480)
"""Ground camera: RealSense D435 colour stream at 640 x 480 (fx = fy = 615 px, principal point at the
centre, no distortion); the depth image is aligned to it (same intrinsics)."""

UAV_HFOV_RAD = math.radians(70.0)
"""UAV camera horizontal field of view (a typical gimbal camera at its widest zoom)."""

Z_NEAR_M = 0.05
FAR_M = 260.0

KIND_GROUND, KIND_FACADE, KIND_SIGN, KIND_TREE, KIND_VEHICLE = range(5)


def uav_intrinsics(width_px: int = 1280, height_px: int = 720, hfov_rad: float = UAV_HFOV_RAD) -> CameraIntrinsics:
    """UAV camera intrinsics: square pixels, centred principal point, horizontal FOV ``hfov_rad``."""
    return CameraIntrinsics.from_hfov(width_px, height_px, hfov_rad)


@dataclass(frozen=True)
class CameraPose:
    """Camera at ``position_enu_m`` with earth-frame gimbal angles (rad)."""

    position_enu_m: np.ndarray
    yaw_rad: float
    pitch_rad: float
    roll_rad: float = 0.0

    @property
    def R_enu_from_cam(self) -> np.ndarray:
        return ENU_FROM_NED @ R_ned_from_camera(self.yaw_rad, self.pitch_rad, self.roll_rad)


@dataclass
class Plane:
    """A textured quad: ``corners_enu_m`` ``[TL, TR, BR, BL]``; ``texture`` BGR or BGRA (alpha
    > 127 drawn); ``plane_id`` written in the id buffer; ``two_sided`` disables back-face culling."""

    corners_enu_m: np.ndarray
    texture: np.ndarray
    plane_id: int
    kind: int
    two_sided: bool = False
    mips: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.corners_enu_m = np.asarray(self.corners_enu_m, dtype=np.float64)
        c = self.corners_enu_m
        n = np.cross(c[3] - c[0], c[1] - c[0])
        self.normal = n / np.linalg.norm(n)
        if not self.mips:
            self.mips = build_mips(self.texture)


def build_mips(texture: np.ndarray, min_px: int = 8) -> list:
    """Mipmap pyramid (level 0 = the texture)."""
    mips = [texture]
    while min(mips[-1].shape[:2]) >= 2 * min_px and len(mips) < 8:
        mips.append(cv2.pyrDown(mips[-1]))
    return mips


@dataclass
class RenderResult:
    """``colour_bgr`` (H, W, 3) uint8; ``depth_m`` (H, W) float32 z-depth, 0 where nothing was
    drawn (sky); ``ids`` (H, W) int32 plane id, -1 for sky."""

    colour_bgr: np.ndarray
    depth_m: np.ndarray
    ids: np.ndarray


def convex_polygon_mask(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(height, width) bool: True where the pixel centre (col, row) lies inside the convex polygon
    ``uv`` (N, 2) (either orientation; points on an edge count as inside)."""
    x = uv[:, 0]
    y = uv[:, 1]
    area2 = float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    sgn = 1.0 if area2 >= 0 else -1.0
    n = len(uv)
    # Fast path: the polygon covers the whole region (e.g. the ground seen from the UAV).
    corners = np.array([[0.0, 0.0], [width - 1.0, 0.0], [0.0, height - 1.0], [width - 1.0, height - 1.0]])
    inside_all = True
    for i in range(n):
        a, b = uv[i], uv[(i + 1) % n]
        cr = sgn * ((b[0] - a[0]) * (corners[:, 1] - a[1]) - (b[1] - a[1]) * (corners[:, 0] - a[0]))
        if np.any(cr < 0):
            inside_all = False
            break
    if inside_all:
        return np.ones((height, width), bool)
    # Scanline form of the half-plane tests: per row, the inside columns form one interval.
    rows = np.arange(height, dtype=np.float64)
    lo = np.full(height, -np.inf)
    hi = np.full(height, np.inf)
    row_ok = np.ones(height, bool)
    for i in range(n):
        ax, ay = x[i], y[i]
        bx, by = x[(i + 1) % n], y[(i + 1) % n]
        A, B = sgn * (bx - ax), sgn * (by - ay)
        # inside: A (row - ay) - B (col - ax) >= 0
        lhs = A * (rows - ay)
        if B > 0:
            hi = np.minimum(hi, ax + lhs / B)
        elif B < 0:
            lo = np.maximum(lo, ax + lhs / B)
        else:
            row_ok &= lhs >= 0
    cols = np.arange(width, dtype=np.float64)[None, :]
    return (cols >= lo[:, None]) & (cols <= hi[:, None]) & row_ok[:, None]


def _clip_near(pts_cam: np.ndarray, z_near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (N, 3) against z >= z_near."""
    out = []
    n = len(pts_cam)
    for i in range(n):
        a, b = pts_cam[i], pts_cam[(i + 1) % n]
        ina, inb = a[2] >= z_near, b[2] >= z_near
        if ina:
            out.append(a)
        if ina != inb:
            t = (z_near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


class Renderer:
    """Renders the static planes of a world plus per-frame extra planes (the ground vehicle)."""

    def __init__(self, planes: list[Plane], sky_bgr=(235, 206, 160), horizon_bgr=(250, 240, 225)):
        self.planes = planes
        self.sky_bgr = np.array(sky_bgr, np.float32)
        self.horizon_bgr = np.array(horizon_bgr, np.float32)
        self._ray_cache: dict = {}

    def _rays(self, intr: CameraIntrinsics):
        key = (intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px, intr.width_px, intr.height_px)
        if key not in self._ray_cache:
            xr = ((np.arange(intr.width_px) - intr.cx_px) / intr.fx_px).astype(np.float32)
            yr = ((np.arange(intr.height_px) - intr.cy_px) / intr.fy_px).astype(np.float32)
            self._ray_cache[key] = (xr, yr)
        return self._ray_cache[key]

    def render(self, pose: CameraPose, intr: CameraIntrinsics, extra_planes: list[Plane] = (),
               far_m: float = FAR_M, want_depth: bool = True) -> RenderResult:
        """Render the planes seen from ``pose``. ``want_depth=False`` skips the ground plane's
        depth (the returned depth is then 0 on the ground), which is faster for the UAV view.

        The ground plane (kind ground) is drawn first without a depth test: for a camera above it,
        everything else stands in front of it."""
        W, H = intr.width_px, intr.height_px
        R = pose.R_enu_from_cam
        Rt = R.T
        c = np.asarray(pose.position_enu_m, dtype=np.float64)
        K = intr.K
        xr, yr = self._rays(intr)
        colour = self._sky(R, intr)
        zbuf = np.full((H, W), np.inf, np.float32)
        ids = np.full((H, W), -1, np.int32)
        planes = list(self.planes) + list(extra_planes)
        ground_plane = None
        for p in planes:
            corners = p.corners_enu_m
            to_cam = c - corners[0]
            facing = float(np.dot(p.normal, to_cam))
            if not p.two_sided and facing <= 1e-9:
                continue
            if p.kind != KIND_GROUND:
                # distance cull on the quad's bounding sphere
                centre = corners.mean(axis=0)
                radius = float(np.max(np.linalg.norm(corners - centre, axis=1)))
                if np.linalg.norm(centre - c) - radius > far_m:
                    continue
            pc = (corners - c) @ R  # camera-frame corners (rows: R^T (X - c))
            if np.all(pc[:, 2] < Z_NEAR_M):
                continue
            poly = _clip_near(pc, Z_NEAR_M) if np.any(pc[:, 2] < Z_NEAR_M) else pc
            if len(poly) < 3:
                continue
            uv = np.empty((len(poly), 2))
            uv[:, 0] = intr.fx_px * poly[:, 0] / poly[:, 2] + intr.cx_px
            uv[:, 1] = intr.fy_px * poly[:, 1] / poly[:, 2] + intr.cy_px
            x0 = max(int(math.floor(uv[:, 0].min())), 0)
            x1 = min(int(math.ceil(uv[:, 0].max())) + 1, W)
            y0 = max(int(math.floor(uv[:, 1].min())), 0)
            y1 = min(int(math.ceil(uv[:, 1].max())) + 1, H)
            if x0 >= x1 or y0 >= y1:
                continue
            rw, rh = x1 - x0, y1 - y0
            # Exact coverage: pixels whose centre lies inside the (convex) projected polygon.
            mask = convex_polygon_mask(uv - [x0, y0], rw, rh)
            # Analytic z of the plane over the ROI.
            n_c = Rt @ p.normal
            d_c = float(n_c @ (Rt @ (corners[0] - c)))
            if p.kind == KIND_GROUND:
                ground_plane = (n_c, d_c)
                valid = mask
                z = None
            else:
                denom = (np.float32(n_c[0]) * xr[None, x0:x1] + np.float32(n_c[1]) * yr[y0:y1, None]
                         + np.float32(n_c[2]))
                with np.errstate(divide="ignore", invalid="ignore"):
                    z = np.float32(d_c) / denom
                valid = mask & (z > 0) & (z < zbuf[y0:y1, x0:x1])
                if not valid.any():
                    continue
            # Mip level from the projected area.
            proj_area = max(float(cv2.contourArea(uv.astype(np.float32))), 1.0)
            tex0 = p.mips[0]
            scale = math.sqrt(tex0.shape[0] * tex0.shape[1] / proj_area)
            level = int(np.clip(math.floor(math.log2(scale)) if scale > 1.0 else 0, 0, len(p.mips) - 1))
            if p.kind == KIND_GROUND:
                level = 0
            tex = p.mips[level]
            th, tw = tex.shape[:2]
            e_r = Rt @ (corners[1] - corners[0]) / tw
            e_d = Rt @ (corners[3] - corners[0]) / th
            o = Rt @ (corners[0] - c) + 0.5 * e_r + 0.5 * e_d
            Hm = K @ np.column_stack([e_r, e_d, o])
            T = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
            Hroi = T @ Hm
            warped = cv2.warpPerspective(tex, Hroi, (rw, rh), flags=cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_REPLICATE)
            if warped.ndim == 3 and warped.shape[2] == 4:
                valid &= warped[..., 3] > 127
                warped = warped[..., :3]
            roi_c = colour[y0:y1, x0:x1]
            if p.kind == KIND_GROUND and valid.all():
                roi_c[:] = warped
                ids[y0:y1, x0:x1] = p.plane_id
                continue
            np.copyto(roi_c, warped, where=valid[..., None])
            if z is not None:
                np.copyto(zbuf[y0:y1, x0:x1], z, where=valid)
            ids[y0:y1, x0:x1][valid] = p.plane_id
        zbuf[np.isinf(zbuf)] = 0.0
        if want_depth and ground_plane is not None:
            n_c, d_c = ground_plane
            denom = (np.float32(n_c[0]) * xr[None, :] + np.float32(n_c[1]) * yr[:, None] + np.float32(n_c[2]))
            with np.errstate(divide="ignore", invalid="ignore"):
                zg = np.float32(d_c) / denom
            on_ground = ids == 0
            zbuf[on_ground] = zg[on_ground]
        return RenderResult(colour, zbuf, ids)

    def _sky(self, R_enu_from_cam: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
        # Elevation of the ray through each row at the centre column.
        v = (np.arange(intr.height_px) - intr.cy_px) / intr.fy_px
        rays = np.stack([np.zeros_like(v), v, np.ones_like(v)], axis=1) @ R_enu_from_cam.T
        up = rays[:, 2] / np.linalg.norm(rays, axis=1)
        t = np.clip(up * 3.0, 0.0, 1.0)[:, None]
        row = (1 - t) * self.horizon_bgr + t * self.sky_bgr
        col = row.astype(np.uint8)[:, None, :]
        return cv2.resize(col, (intr.width_px, intr.height_px), interpolation=cv2.INTER_NEAREST)


# ---- sensor effects --------------------------------------------------------------------------

D435_BASELINE_M = 0.050
D435_SUBPIXEL = 0.08
DEPTH_MIN_M = 0.3
DEPTH_MAX_M = 16.0
DEPTH_DROPOUT = 0.02


def depth_sigma_m(z_m, fx_px: float = GROUND_INTRINSICS.fx_px):
    """D435-like depth noise (1 sigma, m): ``sigma = z^2 * subpixel / (f * b)`` (Eq. 6's error
    propagation with a 0.08 px disparity error, 50 mm baseline)."""
    return np.asarray(z_m, dtype=np.float64) ** 2 * D435_SUBPIXEL / (fx_px * D435_BASELINE_M)


def depth_to_z16(depth_m: np.ndarray, rng: np.random.Generator, fx_px: float = GROUND_INTRINSICS.fx_px,
                 max_m: float = DEPTH_MAX_M) -> np.ndarray:
    """Noisy 16-bit depth (mm, 0 = invalid) from true z-depth: Gaussian noise with
    :func:`depth_sigma_m`, invalid below 0.3 m, beyond ``max_m``, where nothing was drawn and at
    a random 2 % of pixels."""
    z = depth_m.astype(np.float32, copy=False)
    k = np.float32(D435_SUBPIXEL / (fx_px * D435_BASELINE_M))
    zn = z + rng.standard_normal(z.shape, dtype=np.float32) * (z * z * k)
    valid = (z >= DEPTH_MIN_M) & (z <= max_m) & (rng.random(z.shape, dtype=np.float32) >= DEPTH_DROPOUT)
    mm = np.where(valid, np.rint(zn * np.float32(1000.0)), np.float32(0.0))
    return np.clip(mm, 0, 65535).astype(np.uint16)


_DARK_LUT = np.clip(255.0 * (np.arange(256)[:, None] / 255.0) ** 1.4 * 0.28 * np.array([1.15, 0.95, 0.8]),
                    0, 255).astype(np.uint8).reshape(256, 1, 3)


def apply_lighting(colour_bgr: np.ndarray, lighting: str, rng: np.random.Generator) -> np.ndarray:
    """Sensor/lighting effects: ``light`` adds mild sensor noise (sigma 1.5 grey levels);
    ``dark`` darkens (gain 0.28, gamma 1.4), tints blue and adds stronger noise (sigma 5), as a
    night street."""
    img = colour_bgr
    if lighting == "dark":
        img = cv2.LUT(img, _DARK_LUT)
        sigma = 5.0
    else:
        sigma = 1.5
    noise = np.rint(rng.standard_normal(img.shape[:2], dtype=np.float32) * sigma).astype(np.int16)
    out = img.astype(np.int16) + noise[..., None]
    return np.clip(out, 0, 255).astype(np.uint8)
