"""Image loading and normalisation for the scene database: anything in, 8-bit grayscale out.

Accepts a path or an array. Handles 8-bit and 16-bit, float, grayscale, BGR and BGRA images;
downscales huge ones (longest side above ``max_side_px``) with area interpolation and reports
the scale so keypoints can be mapped back to the original pixel grid. Fails with
:class:`~shared.scenedb.errors.ImageError` naming the image when it cannot be used.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from shared.scenedb.errors import ImageError

log = logging.getLogger(__name__)

MAX_DECODE_BYTES = 256 * 1024 * 1024
"""Files larger than this are decoded at reduced resolution (JPEG/PNG via IMREAD_REDUCED_*)."""


@dataclass(frozen=True)
class GrayImage:
    """An 8-bit grayscale working image and its relation to the original.

    ``scale`` maps original pixels to working pixels: ``working_px = original_px * scale``.
    """

    gray_u8: np.ndarray
    scale: float
    original_width_px: int
    original_height_px: int
    name: str = "<array>"


def _to_u8(img: np.ndarray, name: str) -> np.ndarray:
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.bool_:
        return img.astype(np.uint8) * 255
    if np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating):
        f = img.astype(np.float32)
        if not np.all(np.isfinite(f)):
            f = np.nan_to_num(f, nan=0.0, posinf=0.0, neginf=0.0)
        if np.issubdtype(img.dtype, np.floating) and f.min() >= 0.0 and f.max() <= 1.0:
            return np.clip(f * 255.0 + 0.5, 0, 255).astype(np.uint8)
        lo, hi = float(f.min()), float(f.max())
        if hi <= lo:
            return np.zeros(f.shape, np.uint8)
        # Stretch the used range (16-bit sensors often fill 10-12 bits only).
        return np.clip((f - lo) * (255.0 / (hi - lo)) + 0.5, 0, 255).astype(np.uint8)
    raise ImageError(f"{name}: unsupported pixel type {img.dtype}")


def to_gray_u8(img: np.ndarray, name: str = "<array>") -> np.ndarray:
    """Any supported image array (H x W, H x W x 1/3/4; uint8/uint16/float) -> uint8 gray."""
    if not isinstance(img, np.ndarray):
        raise ImageError(f"{name}: expected a numpy array, got {type(img).__name__}")
    if img.size == 0 or img.ndim < 2 or img.shape[0] == 0 or img.shape[1] == 0:
        raise ImageError(f"{name}: empty image (shape {img.shape})")
    if img.ndim == 3:
        channels = img.shape[2]
        if channels == 1:
            img = img[:, :, 0]
        elif channels in (3, 4):
            img = _to_u8(img, name)
            code = cv2.COLOR_BGR2GRAY if channels == 3 else cv2.COLOR_BGRA2GRAY
            return cv2.cvtColor(np.ascontiguousarray(img), code)
        else:
            raise ImageError(f"{name}: unsupported channel count {channels}")
    elif img.ndim != 2:
        raise ImageError(f"{name}: unsupported image shape {img.shape}")
    return np.ascontiguousarray(_to_u8(img, name))


def read_image(path: str | Path) -> tuple[np.ndarray, float]:
    """Decode an image file with every channel and its bit depth (cv2.IMREAD_UNCHANGED).

    Returns the array and the decode factor (1.0, or 0.25 for files over MAX_DECODE_BYTES,
    which are decoded at reduced resolution). Raises ``FileNotFoundError`` when the file is
    missing and :class:`ImageError` when it is empty or not a decodable image.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"image not found: {p}")
    size = p.stat().st_size
    if size == 0:
        raise ImageError(f"{p}: empty file (0 bytes)")
    data = np.fromfile(str(p), dtype=np.uint8)
    flags, factor = cv2.IMREAD_UNCHANGED, 1.0
    if size > MAX_DECODE_BYTES:
        flags, factor = cv2.IMREAD_REDUCED_GRAYSCALE_4, 0.25
        log.warning("%s: %d bytes, decoding at 1/4 resolution", p, size)
    try:
        img = cv2.imdecode(data, flags)
    except cv2.error as exc:  # e.g. above OpenCV's pixel limit
        raise ImageError(f"{p}: cannot decode image ({exc})") from exc
    if img is None:
        raise ImageError(f"{p}: not a readable image (unknown format or corrupted data)")
    return img, factor


def load_gray(image, max_side_px: int | None = None, name: str | None = None) -> GrayImage:
    """Path or array -> :class:`GrayImage`, downscaled so the longest side <= ``max_side_px``."""
    if isinstance(image, (str, Path)):
        label = name or str(image)
        arr, factor = read_image(image)
    else:
        label = name or "<array>"
        arr, factor = image, 1.0
    gray = to_gray_u8(arr, label)
    h, w = gray.shape
    orig_w, orig_h = round(w / factor), round(h / factor)
    scale = factor
    if max_side_px is not None and max(h, w) > max_side_px:
        scale = max_side_px / float(max(h, w))
        new_w, new_h = max(1, round(w * scale)), max(1, round(h * scale))
        gray = cv2.resize(gray, (new_w, new_h), interpolation=cv2.INTER_AREA)
        # Exact per-axis factors differ from `scale` by < 1 px; use the mean of both.
        scale = factor * 0.5 * (new_w / w + new_h / h)
    return GrayImage(gray, scale, orig_w, orig_h, label)
