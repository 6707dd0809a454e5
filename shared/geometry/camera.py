"""Camera and gimbal geometry: Eq. 13 (pixel -> ray), its inverse, Eq. 14-15 (camera -> gimbal
-> world), and the gimbal yaw/pitch that would centre a pixel.

Frames:
- camera (optical) frame: x right, y down, z forward (OpenCV); pixels (u, v) with u to the
  right and v down, origin at the top-left pixel's corner convention of OpenCV (cx, cy).
- gimbal frame: x forward (boresight), y right, z down (FRD, as a vehicle body).
- world frame: NED. Gimbal angles are yaw from North (clockwise), pitch from the horizon
  (negative looking down, as MAVLink), roll about the boresight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.geometry.rotations import R_ned_from_body_euler
from shared.geometry.validation import as_vector, require_finite, require_positive

R_GIMBAL_FROM_CAMERA = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""Eq. 14's R_I: camera (x right, y down, z fwd) -> gimbal (x fwd, y right, z down)."""


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels: focal lengths ``fx_px``, ``fy_px``; principal point
    ``cx_px``, ``cy_px``; image size ``width_px`` x ``height_px``. No distortion (rectified)."""

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int

    def __post_init__(self) -> None:
        require_positive(fx_px=self.fx_px, fy_px=self.fy_px, width_px=self.width_px,
                         height_px=self.height_px)
        require_finite(cx_px=self.cx_px, cy_px=self.cy_px)

    @classmethod
    def from_hfov(cls, width_px: int, height_px: int, hfov_rad: float) -> CameraIntrinsics:
        """Square pixels, principal point at the image centre, horizontal FOV ``hfov_rad``.

        This is the camera Eq. 13 assumes: f = (W / 2) / tan(FOV / 2).
        """
        require_positive(width_px=width_px, height_px=height_px, hfov_rad=hfov_rad)
        if hfov_rad >= math.pi:
            raise ValueError(f"hfov_rad must be < pi for a pinhole camera, got {hfov_rad}")
        f_px = (width_px / 2.0) / math.tan(hfov_rad / 2.0)
        return cls(f_px, f_px, width_px / 2.0, height_px / 2.0, int(width_px), int(height_px))

    @property
    def K(self) -> np.ndarray:
        """3x3 OpenCV camera matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def hfov_rad(self) -> float:
        """Horizontal field of view (rad)."""
        return 2.0 * math.atan(self.width_px / (2.0 * self.fx_px))


def ray_from_pixel_fov(u_px, v_px, width_px: float, height_px: float, hfov_rad: float) -> np.ndarray:
    """Eq. 13 as printed: pixel -> ray in the camera frame with focal distance 1 (z = 1).

    ``x = 2 * x_ta / W * tan(FOV / 2)``, ``y = 2 * y_ta / W * tan(FOV / 2)``, ``z = 1`` where
    ``(x_ta, y_ta) = (u - W/2, v - H/2)`` is the target's offset from the image centre (px),
    W the width (px) and FOV the horizontal field of view (rad); square pixels. Both offsets
    are scaled by W (not H) because pixels are square.
    Returns shape (..., 3), camera frame (x right, y down, z forward).
    """
    require_finite(u_px=u_px, v_px=v_px)
    require_positive(width_px=width_px, height_px=height_px, hfov_rad=hfov_rad)
    k = 2.0 * math.tan(hfov_rad / 2.0) / width_px
    x = (np.asarray(u_px, dtype=float) - width_px / 2.0) * k
    y = (np.asarray(v_px, dtype=float) - height_px / 2.0) * k
    x, y = np.broadcast_arrays(x, y)
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def ray_from_pixel(u_px, v_px, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Eq. 13 with calibrated intrinsics: ((u - cx) / fx, (v - cy) / fy, 1), camera frame.

    Equal to :func:`ray_from_pixel_fov` for an ideal camera built with
    :meth:`CameraIntrinsics.from_hfov`. Returns shape (..., 3).
    """
    require_finite(u_px=u_px, v_px=v_px)
    x = (np.asarray(u_px, dtype=float) - intrinsics.cx_px) / intrinsics.fx_px
    y = (np.asarray(v_px, dtype=float) - intrinsics.cy_px) / intrinsics.fy_px
    x, y = np.broadcast_arrays(x, y)
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def pixel_from_camera_point(p_cam_m, intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of Eq. 13: camera-frame point(s) (..., 3) -> pixels (..., 2) and a validity mask.

    Points with z <= 1e-9 m (behind the camera, or within a nanometre of its plane, where u, v
    overflow) have no image: their pixel is NaN and their mask entry False. Points in front but
    outside the image are returned with mask True; use :func:`in_image` to test the bounds.
    """
    p = as_vector("p_cam_m", p_cam_m, 3)
    z = p[..., 2]
    valid = z > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(valid, intrinsics.fx_px * p[..., 0] / z + intrinsics.cx_px, np.nan)
        v = np.where(valid, intrinsics.fy_px * p[..., 1] / z + intrinsics.cy_px, np.nan)
    return np.stack([u, v], axis=-1), valid


def in_image(uv_px, intrinsics: CameraIntrinsics) -> np.ndarray:
    """True where pixel coordinates (..., 2) fall inside [0, W) x [0, H)."""
    uv = np.asarray(uv_px, dtype=float)
    with np.errstate(invalid="ignore"):
        return ((uv[..., 0] >= 0) & (uv[..., 0] < intrinsics.width_px)
                & (uv[..., 1] >= 0) & (uv[..., 1] < intrinsics.height_px))


def R_ned_from_camera(yaw_rad: float, pitch_rad: float, roll_rad: float = 0.0) -> np.ndarray:
    """Eq. 14-15 rotation: camera frame -> NED for a gimbal at earth-frame yaw/pitch/roll.

    ``R_ned_from_camera = R_z(yaw) @ R_y(pitch) @ R_x(roll) @ R_I``. ``yaw_rad`` from North
    clockwise, ``pitch_rad`` from the horizon (negative looking down), ``roll_rad`` about the
    boresight, all rad. With yaw = pitch = roll = 0 the camera looks North, image right = East.
    """
    return R_ned_from_body_euler(roll_rad, pitch_rad, yaw_rad) @ R_GIMBAL_FROM_CAMERA


def ray_ned_from_pixel(u_px, v_px, intrinsics: CameraIntrinsics, yaw_rad: float, pitch_rad: float,
                       roll_rad: float = 0.0) -> np.ndarray:
    """Eq. 15: unit ray(s) in NED through pixel(s) (u, v) of a camera on a gimbal at
    earth-frame ``yaw_rad``, ``pitch_rad``, ``roll_rad``. Returns shape (..., 3)."""
    ray_cam = ray_from_pixel(u_px, v_px, intrinsics)
    ray = ray_cam @ R_ned_from_camera(yaw_rad, pitch_rad, roll_rad).T
    return ray / np.linalg.norm(ray, axis=-1, keepdims=True)


def yaw_pitch_from_ned(direction_ned) -> tuple[float, float]:
    """Azimuth (yaw from North, clockwise, in [0, 2 pi)) and elevation (pitch from the horizon,
    negative below) of a NED direction, in rad. The zero vector raises ``ValueError``."""
    d = as_vector("direction_ned", direction_ned, 3)
    horiz = math.hypot(d[0], d[1])
    if horiz == 0.0 and d[2] == 0.0:
        raise ValueError("direction_ned is the zero vector: it has no direction")
    yaw = math.atan2(d[1], d[0]) % (2 * math.pi)
    pitch = math.atan2(-d[2], horiz)
    return yaw, pitch


def gimbal_angles_to_centre(u_px: float, v_px: float, intrinsics: CameraIntrinsics, yaw_rad: float,
                            pitch_rad: float, roll_rad: float = 0.0) -> tuple[float, float]:
    """Eq. 15 used as the tracking command: the earth-frame (yaw_rad, pitch_rad) that would put
    the target now seen at pixel (u, v) on the boresight (image centre).

    The returned yaw is in [0, 2 pi); pitch in [-pi/2, pi/2]. Straight down (pitch -90 deg)
    leaves yaw undefined: the current yaw is kept then.
    """
    d = ray_ned_from_pixel(u_px, v_px, intrinsics, yaw_rad, pitch_rad, roll_rad)
    if math.hypot(d[0], d[1]) < 1e-9:
        return yaw_rad % (2 * math.pi), math.copysign(math.pi / 2, -d[2])
    return yaw_pitch_from_ned(d)


def pixel_from_ned_point(p_ned_m, camera_ned_m, intrinsics: CameraIntrinsics, yaw_rad: float,
                         pitch_rad: float, roll_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """World point(s) in NED -> pixel(s) of a camera at ``camera_ned_m`` on a gimbal at the
    earth-frame angles given (the inverse of Eq. 15). Returns (uv_px, valid_mask)."""
    p = as_vector("p_ned_m", p_ned_m, 3)
    c = as_vector("camera_ned_m", camera_ned_m, 3)
    R = R_ned_from_camera(yaw_rad, pitch_rad, roll_rad)
    p_cam = (p - c) @ R  # row-vector form of R.T @ (p - c)
    return pixel_from_camera_point(p_cam, intrinsics)
