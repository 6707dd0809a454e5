"""Stage: local features. RootSIFT keypoints and descriptors of one image.

SIFT (OpenCV) on an 8-bit grayscale working image, capped to the ``max_keypoints`` strongest,
with keypoint coordinates returned in the *original* image's pixels. Descriptors are kept as
OpenCV's uint8-valued SIFT (lossless, 128 B per keypoint on disk); :func:`root_sift` turns them
into RootSIFT (Arandjelovic & Zisserman 2012: L1-normalise, square root; the result has unit L2
norm, so Euclidean distance is ``sqrt(2 - 2 * dot)``).

Speed: OpenCV's SIFT always doubles its input before building the pyramid, so a 640x480 frame
costs a 1280x960 pyramid (~60 ms on two cores). ``detect_max_side_px`` (default 320) resizes the
frame first; the internal doubling brings the finest octave back to the frame's own resolution,
which keeps the keypoints that matter for recognition at a third of the cost.

Small signs: a sign 20-70 px wide in a 640x480 frame keeps almost no keypoints at that scale.
:func:`extract_boxes` runs SIFT on each feature box (plus a margin) cut out of the
full-resolution image and upsampled so that its shorter side reaches ``box_min_side_px``
(at most ``box_max_upscale`` times): the reference photos' feature boxes at build time, the
detector boxes of a frame at recognition time. Both sides normalise a box the same way, so a sign
is described at a similar scale in the photo and in the frame. A few ms per box.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from shared.scenedb.images import GrayImage, load_gray

DESCRIPTOR_DIM = 128


@dataclass(frozen=True)
class FeatureConfig:
    """SIFT settings. ``detect_max_side_px=None`` runs SIFT at the image's full resolution."""

    max_keypoints: int = 1000
    detect_max_side_px: int | None = 320
    contrast_threshold: float = 0.04
    edge_threshold: float = 10.0
    n_octave_layers: int = 3
    stretch_contrast: bool = True
    """Stretch the 0.5-99.5 % intensity range to 0-255 before SIFT: SIFT's contrast threshold is
    absolute, so a dark frame would otherwise lose most of its keypoints."""
    box_min_side_px: int = 64
    """:func:`extract_boxes`: a box crop is upsampled until its shorter side has this many pixels..."""
    box_max_upscale: float = 4.0
    """...but by at most this factor; crops are downscaled when their longer side exceeds
    ``box_max_side_px``."""
    box_max_side_px: int = 640
    box_margin_frac: float = 0.15
    """Context around each box, as a fraction of its size (at least 4 px)."""
    box_max_keypoints: int = 300
    """Keypoints kept per box (the strongest)."""

    def __post_init__(self) -> None:
        if self.max_keypoints < 1:
            raise ValueError(f"max_keypoints must be >= 1, got {self.max_keypoints}")
        if self.detect_max_side_px is not None and self.detect_max_side_px < 16:
            raise ValueError(f"detect_max_side_px must be >= 16 or None, got {self.detect_max_side_px}")
        if self.box_min_side_px < 1 or self.box_max_side_px < 16 or self.box_max_keypoints < 1:
            raise ValueError("box_min_side_px must be >= 1, box_max_side_px >= 16, box_max_keypoints >= 1")
        if not self.box_max_upscale >= 1.0 or self.box_margin_frac < 0:
            raise ValueError("box_max_upscale must be >= 1 and box_margin_frac >= 0")


@dataclass(frozen=True)
class LocalFeatures:
    """Keypoints of one image: ``xy_px`` (N, 2) float32 in original pixels, ``sift_u8`` (N, 128)
    uint8 SIFT descriptors, ``size_px`` keypoint diameters (original pixels)."""

    xy_px: np.ndarray
    sift_u8: np.ndarray
    size_px: np.ndarray
    width_px: int
    height_px: int

    def __len__(self) -> int:
        return int(self.xy_px.shape[0])

    def root_sift(self) -> np.ndarray:
        return root_sift(self.sift_u8)

    def subset(self, mask: np.ndarray) -> LocalFeatures:
        return LocalFeatures(
            self.xy_px[mask], self.sift_u8[mask], self.size_px[mask], self.width_px, self.height_px
        )


def root_sift(sift) -> np.ndarray:
    """SIFT descriptors (N, 128), any numeric dtype -> RootSIFT float32 (N, 128), unit L2 norm."""
    d = np.asarray(sift, dtype=np.float32)
    if d.ndim != 2 or d.shape[1] != DESCRIPTOR_DIM:
        raise ValueError(f"descriptors must be (N, {DESCRIPTOR_DIM}), got {d.shape}")
    l1 = d.sum(axis=1, keepdims=True)
    np.maximum(l1, 1e-12, out=l1)
    return np.sqrt(d / l1)


_SIFT_CACHE: dict[tuple, cv2.SIFT] = {}


def _sift(config: FeatureConfig) -> cv2.SIFT:
    key = (config.max_keypoints, config.n_octave_layers, config.contrast_threshold, config.edge_threshold)
    det = _SIFT_CACHE.get(key)
    if det is None:
        det = cv2.SIFT_create(
            nfeatures=config.max_keypoints,
            nOctaveLayers=config.n_octave_layers,
            contrastThreshold=config.contrast_threshold,
            edgeThreshold=config.edge_threshold,
        )
        _SIFT_CACHE[key] = det
    return det


def _stretch(gray: np.ndarray) -> np.ndarray:
    hist = np.bincount(gray.ravel(), minlength=256).cumsum()
    n = hist[-1]
    lo = int(np.searchsorted(hist, 0.005 * n))
    hi = int(np.searchsorted(hist, 0.995 * n))
    if hi - lo < 8 or (lo == 0 and hi >= 255):
        return gray
    lut = np.clip((np.arange(256) - lo) * (255.0 / (hi - lo)) + 0.5, 0, 255).astype(np.uint8)
    return cv2.LUT(gray, lut)


def _empty(width_px: int, height_px: int) -> LocalFeatures:
    return LocalFeatures(
        np.zeros((0, 2), np.float32),
        np.zeros((0, DESCRIPTOR_DIM), np.uint8),
        np.zeros(0, np.float32),
        width_px,
        height_px,
    )


def _detect(gray: np.ndarray, det: cv2.SIFT, max_keypoints: int):
    kps, desc = det.detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        return [], None
    if len(kps) > max_keypoints:  # OpenCV may keep ties beyond nfeatures
        order = np.argsort([-k.response for k in kps])[:max_keypoints]
        kps = [kps[i] for i in order]
        desc = desc[order]
    return kps, desc


def box_crop_geometry(box_px, width_px: int, height_px: int, config: FeatureConfig = FeatureConfig()):
    """Where :func:`extract_boxes` cuts a box out of a ``width_px`` x ``height_px`` image:
    ``(x0, y0, x1, y1, factor)``, the integer crop (pixel edges, clipped to the image) and its
    resampling factor; None when the box lies outside the image or is empty. Pure arithmetic."""
    bx0, by0, bx1, by1 = (float(v) for v in box_px)
    if bx1 < bx0:
        bx0, bx1 = bx1, bx0
    if by1 < by0:
        by0, by1 = by1, by0
    mx = max(4.0, config.box_margin_frac * (bx1 - bx0))
    my = max(4.0, config.box_margin_frac * (by1 - by0))
    x0, y0 = max(0, int(np.floor(bx0 - mx))), max(0, int(np.floor(by0 - my)))
    x1, y1 = min(width_px, int(np.ceil(bx1 + mx))), min(height_px, int(np.ceil(by1 + my)))
    if x1 - x0 < 4 or y1 - y0 < 4:
        return None
    short, long_ = min(x1 - x0, y1 - y0), max(x1 - x0, y1 - y0)
    factor = min(config.box_max_upscale, max(1.0, config.box_min_side_px / short))
    factor = min(factor, config.box_max_side_px / long_)
    return x0, y0, x1, y1, float(factor)


def extract_boxes(
    img: GrayImage, boxes_px, config: FeatureConfig = FeatureConfig(), clip_to_box: bool = False
) -> tuple[LocalFeatures, np.ndarray]:
    """SIFT inside each box of ``boxes_px`` ((x0, y0, x1, y1) in *original* image pixels), each
    box cut from the working image with a margin and resampled (:func:`box_crop_geometry`).
    Returns the features (original-pixel coordinates) and, per keypoint, the index of the box it
    came from (int8). ``clip_to_box`` keeps only keypoints inside their box (the margin then only
    gives context to the descriptors; a reference photo's feature is its box), and the keypoints
    of overlapping boxes once, for the first box."""
    gray_full = img.gray_u8
    h, w = gray_full.shape
    det = _sift(dataclasses.replace(config, max_keypoints=config.box_max_keypoints))
    xy_all, desc_all, size_all, owner_all = [], [], [], []
    for j, box in enumerate(boxes_px):
        geo = box_crop_geometry([float(v) * img.scale for v in box], w, h, config)
        if geo is None:
            continue
        x0, y0, x1, y1, f = geo
        crop = gray_full[y0:y1, x0:x1]
        if f != 1.0:
            size = (max(1, round((x1 - x0) * f)), max(1, round((y1 - y0) * f)))
            crop = cv2.resize(crop, size, interpolation=cv2.INTER_CUBIC if f > 1 else cv2.INTER_AREA)
        fx, fy = crop.shape[1] / (x1 - x0), crop.shape[0] / (y1 - y0)
        if config.stretch_contrast:
            crop = _stretch(crop)
        kps, desc = _detect(crop, det, config.box_max_keypoints)
        if not kps:
            continue
        xy = np.array([k.pt for k in kps], dtype=np.float32)
        # crop pixel centres -> working image pixel centres -> original pixels
        wx = (xy[:, 0] + 0.5) / fx - 0.5 + x0
        wy = (xy[:, 1] + 0.5) / fy - 0.5 + y0
        xy_o = np.stack([(wx + 0.5) / img.scale - 0.5, (wy + 0.5) / img.scale - 0.5], axis=1)
        keep = np.ones(len(kps), bool)
        if clip_to_box:
            bx0, by0, bx1, by1 = (float(v) for v in box)
            x, y = xy_o[:, 0], xy_o[:, 1]
            keep = (x >= min(bx0, bx1)) & (x < max(bx0, bx1)) & (y >= min(by0, by1)) & (y < max(by0, by1))
            for pb in boxes_px[:j]:
                px0, py0, px1, py1 = (float(v) for v in pb)
                keep &= ~((x >= min(px0, px1)) & (x < max(px0, px1)) & (y >= min(py0, py1)) & (y < max(py0, py1)))
        if not keep.any():
            continue
        xy_all.append(xy_o[keep].astype(np.float32))
        desc_all.append(np.clip(np.rint(desc[keep]), 0, 255).astype(np.uint8))
        size_all.append((np.array([k.size for k in kps], np.float32) / (0.5 * (fx + fy)) / img.scale)[keep])
        owner_all.append(np.full(int(keep.sum()), j, np.int8))
    if not xy_all:
        return _empty(img.original_width_px, img.original_height_px), np.zeros(0, np.int8)
    local = LocalFeatures(
        np.concatenate(xy_all),
        np.concatenate(desc_all),
        np.concatenate(size_all),
        img.original_width_px,
        img.original_height_px,
    )
    return local, np.concatenate(owner_all)


def extract_gray(img: GrayImage, config: FeatureConfig = FeatureConfig()) -> LocalFeatures:
    """RootSIFT-ready SIFT features of a loaded :class:`GrayImage` (coordinates mapped back to
    the original image)."""
    gray = img.gray_u8
    scale = img.scale
    if config.detect_max_side_px is not None and max(gray.shape) > config.detect_max_side_px:
        s = config.detect_max_side_px / float(max(gray.shape))
        h, w = gray.shape
        gray = cv2.resize(gray, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
        scale = scale * 0.5 * (gray.shape[1] / w + gray.shape[0] / h)
    if config.stretch_contrast:
        gray = _stretch(gray)
    kps, desc = _detect(gray, _sift(config), config.max_keypoints)
    if not kps:
        return _empty(img.original_width_px, img.original_height_px)
    # Pixel centres: OpenCV keypoints are in pixel-centre coordinates of the working image.
    xy = np.array([k.pt for k in kps], dtype=np.float32)
    xy = (xy + 0.5) / scale - 0.5
    size = np.array([k.size for k in kps], dtype=np.float32) / scale
    sift_u8 = np.clip(np.rint(desc), 0, 255).astype(np.uint8)
    return LocalFeatures(xy, sift_u8, size, img.original_width_px, img.original_height_px)


def extract(image, config: FeatureConfig = FeatureConfig(), max_side_px: int | None = 4096) -> LocalFeatures:
    """Path or image array -> :class:`LocalFeatures`. ``max_side_px`` bounds the decoded image
    (huge photos are downscaled before anything else)."""
    return extract_gray(load_gray(image, max_side_px=max_side_px), config)
