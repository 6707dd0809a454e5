"""Synthetic street scenes for tests and benchmarks (no data files needed).

Test data, not product: it lives in ``sitl`` (it was ``shared.scenedb.synthetic``), and no product
module (``shared``, ``ground``, ``companion``) may import it (``tests/test_architecture.py``).

A scene is a facade (plaster noise, a grid of windows - deliberately alike across scenes, as real
streets are) with 1..n distinctive signs: coloured panels with random text, logos and stripes.
:func:`render_scene` draws the reference photo and returns the sign boxes in priority order;
:func:`render_view` re-photographs it under a random perspective, scale, rotation, brightness,
blur and noise - the "live frame". Deterministic for a given seed. Pure numpy + OpenCV.
"""

from __future__ import annotations

import string
from dataclasses import dataclass

import cv2
import numpy as np

FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
    cv2.FONT_HERSHEY_SCRIPT_SIMPLEX,
)


@dataclass(frozen=True)
class SyntheticScene:
    """A reference photo (BGR uint8) and its sign boxes (x0, y0, x1, y1), priority order."""

    image_bgr: np.ndarray
    boxes_px: tuple[tuple[float, float, float, float], ...]
    seed: int


def _facade(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    base = rng.integers(90, 200, 3)
    noise = cv2.resize(
        rng.normal(0, 18, (h // 16 + 1, w // 16 + 1, 3)).astype(np.float32),
        (w, h),
        interpolation=cv2.INTER_CUBIC,
    )
    fine = rng.normal(0, 6, (h, w, 3)).astype(np.float32)
    img = np.clip(base[None, None, :] + noise + fine, 0, 255).astype(np.uint8)
    # Window grid: the same kind of pattern in every scene (a realistic confuser).
    ww, wh = int(rng.integers(40, 60)), int(rng.integers(55, 80))
    gx, gy = int(rng.integers(25, 45)), int(rng.integers(30, 50))
    ox, oy = int(rng.integers(0, 30)), int(rng.integers(0, 30))
    dark = tuple(int(v) for v in rng.integers(20, 70, 3))
    for y in range(oy, h - wh, wh + gy):
        for x in range(ox, w - ww, ww + gx):
            cv2.rectangle(img, (x, y), (x + ww, y + wh), dark, -1)
            cv2.rectangle(img, (x, y), (x + ww, y + wh), (230, 230, 230), 2)
            cv2.line(img, (x + ww // 2, y), (x + ww // 2, y + wh), (230, 230, 230), 2)
    return img


def _sign(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    # Background and text colours with a clear luminance difference (signs are made to be read).
    bg_l, fg_l = (int(rng.integers(150, 240)), int(rng.integers(10, 80)))
    if rng.random() < 0.5:
        bg_l, fg_l = fg_l, bg_l

    def colour(lum: int) -> tuple[int, int, int]:
        c = np.clip(lum + rng.integers(-60, 61, 3), 0, 255)
        c = np.clip(c + (lum - (0.114 * c[0] + 0.587 * c[1] + 0.299 * c[2])), 0, 255)
        return tuple(int(v) for v in c)

    bg, fg = colour(bg_l), colour(fg_l)
    sign = np.full((h, w, 3), bg, np.uint8)
    for _ in range(int(rng.integers(2, 5))):  # logo shapes
        c = tuple(int(v) for v in rng.integers(0, 256, 3))
        kind = int(rng.integers(0, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        if kind == 0:
            cv2.circle(sign, (x, y), int(rng.integers(5, max(6, h // 2))), c, -1)
        elif kind == 1:
            pts = rng.integers(0, [w, h], (int(rng.integers(3, 6)), 2)).astype(np.int32)
            cv2.fillPoly(sign, [pts], c)
        else:
            cv2.line(
                sign, (x, y), (int(rng.integers(0, w)), int(rng.integers(0, h))), c, int(rng.integers(2, 6))
            )
    lines = int(rng.integers(1, 3))
    for k in range(lines):
        text = "".join(
            rng.choice(list(string.ascii_uppercase + string.digits + "  "), int(rng.integers(4, 9)))
        )
        font = FONTS[int(rng.integers(0, len(FONTS)))]
        thick = int(rng.integers(2, 4))
        (tw, th), _ = cv2.getTextSize(text, font, 1.0, thick)
        scale = min(0.9 * w / max(tw, 1), 0.8 * h / lines / max(th, 1))
        y = int((k + 0.75) * h / lines)
        cv2.putText(sign, text, (int(0.05 * w), y), font, scale, fg, thick, cv2.LINE_AA)
    cv2.rectangle(sign, (0, 0), (w - 1, h - 1), fg, 3)
    return sign


def render_scene(seed: int, n_signs: int = 2, width_px: int = 640, height_px: int = 480) -> SyntheticScene:
    """Reference photo of scene ``seed`` with ``n_signs`` non-overlapping signs."""
    rng = np.random.default_rng(seed)
    img = _facade(rng, width_px, height_px)
    boxes: list[tuple[float, float, float, float]] = []
    tries = 0
    while len(boxes) < n_signs and tries < 200:
        tries += 1
        sw = int(rng.integers(width_px // 4, width_px // 2))
        sh = int(rng.integers(height_px // 7, height_px // 3.5))
        x0 = int(rng.integers(10, width_px - sw - 10))
        y0 = int(rng.integers(10, height_px - sh - 10))
        box = (x0, y0, x0 + sw, y0 + sh)
        if any(
            not (box[2] + 8 < b[0] or b[2] + 8 < box[0] or box[3] + 8 < b[1] or b[3] + 8 < box[1])
            for b in boxes
        ):
            continue
        img[y0 : y0 + sh, x0 : x0 + sw] = _sign(rng, sw, sh)
        boxes.append(tuple(float(v) for v in box))
    return SyntheticScene(img, tuple(boxes), seed)


def random_homography(
    rng: np.random.Generator,
    width_px: int,
    height_px: int,
    perspective: float = 0.12,
    scale_range: tuple[float, float] = (0.75, 1.15),
    max_rotation_deg: float = 10.0,
) -> np.ndarray:
    """A random camera change: rotation, scale about the centre, corner jitter (perspective)."""
    c = np.array([width_px / 2.0, height_px / 2.0])
    s = rng.uniform(*scale_range)
    a = np.radians(rng.uniform(-max_rotation_deg, max_rotation_deg))
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) * s
    src = np.array([[0, 0], [width_px, 0], [width_px, height_px], [0, height_px]], float)
    dst = (src - c) @ R.T + c
    dst += rng.uniform(-perspective, perspective, (4, 2)) * [width_px, height_px]
    dst += rng.uniform(-0.05, 0.05, 2) * [width_px, height_px]
    return cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))


def photometric(
    img: np.ndarray,
    rng: np.random.Generator,
    gain_range=(0.6, 1.4),
    offset_range=(-30, 30),
    noise_sigma_range=(1.0, 5.0),
    blur_probability: float = 0.3,
) -> np.ndarray:
    """Brightness/contrast change, optional blur, sensor noise."""
    f = img.astype(np.float32) * rng.uniform(*gain_range) + rng.uniform(*offset_range)
    if rng.random() < blur_probability:
        f = cv2.GaussianBlur(f, (0, 0), rng.uniform(0.5, 1.2))
    f += rng.normal(0, rng.uniform(*noise_sigma_range), f.shape)
    return np.clip(f, 0, 255).astype(np.uint8)


def render_view(
    scene: SyntheticScene, seed: int, width_px: int = 640, height_px: int = 480, **kw
) -> tuple[np.ndarray, np.ndarray]:
    """A live frame of ``scene``: (BGR uint8, H_query_from_ref). ``kw`` go to
    :func:`random_homography`. Border pixels come from a replicated facade (no black frame)."""
    rng = np.random.default_rng(seed)
    h, w = scene.image_bgr.shape[:2]
    H = random_homography(rng, w, h, **kw)
    warped = cv2.warpPerspective(
        scene.image_bgr, H, (width_px, height_px), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )
    return photometric(warped, rng), H


def preset(img: np.ndarray, kind: str) -> np.ndarray:
    """ "dark" (gain 0.35, gamma 1.6) or "light" (gain 1.25, +25 offset) lighting presets, for the
    Tables 1-3 comparison."""
    f = img.astype(np.float32) / 255.0
    if kind == "dark":
        f = 0.35 * f**1.6
    elif kind == "light":
        f = np.clip(1.25 * f + 0.1, 0, 1)
    else:
        raise ValueError(f"preset must be 'dark' or 'light', got {kind!r}")
    return np.clip(f * 255 + 0.5, 0, 255).astype(np.uint8)
