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
"""

from __future__ import annotations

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

    def __post_init__(self) -> None:
        if self.max_keypoints < 1:
            raise ValueError(f"max_keypoints must be >= 1, got {self.max_keypoints}")
        if self.detect_max_side_px is not None and self.detect_max_side_px < 16:
            raise ValueError(f"detect_max_side_px must be >= 16 or None, got {self.detect_max_side_px}")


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
    kps, desc = _sift(config).detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        return LocalFeatures(
            np.zeros((0, 2), np.float32),
            np.zeros((0, DESCRIPTOR_DIM), np.uint8),
            np.zeros(0, np.float32),
            img.original_width_px,
            img.original_height_px,
        )
    if len(kps) > config.max_keypoints:  # OpenCV may keep ties beyond nfeatures
        order = np.argsort([-k.response for k in kps])[: config.max_keypoints]
        kps = [kps[i] for i in order]
        desc = desc[order]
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
