"""Frames larger than the network input (1360x800 road scenes, 1280x720 UAV frames): run the
detector on the whole frame (letterboxed, for the large signs) and on overlapping tiles of the
network's input size at native resolution (for the small ones), then merge with one class-aware
NMS. A small sign keeps its pixels instead of being halved by the letterbox.

Tiles overlap by at least ``min_overlap`` px (default 128, about the largest sign that still needs
native resolution), so a sign cut by one tile's edge is whole in its neighbour: detections touching
an inner tile edge are dropped. The model's minimum box sides (``ModelMeta.min_side_per_640_px``)
are applied per tile in network-input pixels (a tile is at scale 1: the size the network sees),
on the whole-frame pass as :meth:`DetectorBase.detect` does. A frame no larger than 1.1x the input
goes through the wrapped detector unchanged.
"""

from __future__ import annotations

import math

import numpy as np

from shared.detector.decode import Detections, batched_nms

EDGE_PX = 2.0  # a tile detection within this of an inner tile edge is cut: its neighbour has it whole


def tile_origins(length: int, tile: int, min_overlap: int) -> list[int]:
    """Evenly spaced tile starts covering ``length`` with tiles of ``tile`` px overlapping by at
    least ``min_overlap`` px (one tile when it fits)."""
    if length <= tile:
        return [0]
    n = max(2, math.ceil((length - min_overlap) / (tile - min_overlap)))
    return [round(i * (length - tile) / (n - 1)) for i in range(n)]


class TiledDetector:
    """``detect(image)`` of the wrapped detector, over the whole frame and its tiles (see module)."""

    def __init__(self, detector, min_overlap: int = 128, full_frame: bool = True, max_ratio: float = 1.1):
        self.detector = detector
        self.min_overlap = int(min_overlap)
        self.full_frame = full_frame
        self.max_ratio = float(max_ratio)
        self.class_names = detector.class_names
        self.input_size = detector.input_size
        self.meta = getattr(detector, "meta", None)
        self.backend = f"{getattr(detector, 'backend', '?')}+tiles"

    def thresholds(self, conf: float | None = None) -> np.ndarray:
        return self.detector.thresholds(conf)

    def n_passes(self, width: int, height: int) -> int:
        tw, th = self.input_size
        if width <= tw * self.max_ratio and height <= th * self.max_ratio:
            return 1
        return len(tile_origins(width, tw, self.min_overlap)) * len(tile_origins(height, th, self.min_overlap)) \
            + int(self.full_frame)

    def detect(self, image_bgr: np.ndarray, conf: float | None = None, iou: float = 0.5, max_det: int = 100,
               min_size: bool = True) -> Detections:
        h, w = image_bgr.shape[:2]
        tw, th = self.input_size
        if w <= tw * self.max_ratio and h <= th * self.max_ratio:
            return self.detector.detect(image_bgr, conf=conf, iou=iou, max_det=max_det, min_size=min_size)
        boxes, scores, classes = [], [], []
        if self.full_frame:
            d = self.detector.detect(image_bgr, conf=conf, iou=iou, max_det=max_det, min_size=min_size)
            boxes.append(d.boxes)
            scores.append(d.scores)
            classes.append(d.classes)
        meta = self.meta
        mins = None
        if min_size and meta is not None and meta.min_side_per_640_px:
            mins = np.array([meta.min_side_px(n, tw) for n in self.class_names])  # a tile is at scale 1
        xs, ys = tile_origins(w, tw, self.min_overlap), tile_origins(h, th, self.min_overlap)
        for y0 in ys:
            for x0 in xs:
                tile = image_bgr[y0:y0 + th, x0:x0 + tw]
                d = self.detector.detect(tile, conf=conf, iou=iou, max_det=max_det, min_size=False)
                if not len(d):
                    continue
                b = d.boxes.copy()
                keep = np.ones(len(b), bool)
                tw_, th_ = tile.shape[1], tile.shape[0]
                if x0 > 0:
                    keep &= b[:, 0] > EDGE_PX
                if x0 + tw_ < w:
                    keep &= b[:, 2] < tw_ - EDGE_PX
                if y0 > 0:
                    keep &= b[:, 1] > EDGE_PX
                if y0 + th_ < h:
                    keep &= b[:, 3] < th_ - EDGE_PX
                if mins is not None:
                    keep &= np.minimum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]) >= mins[d.classes]
                b[:, [0, 2]] += x0
                b[:, [1, 3]] += y0
                boxes.append(b[keep])
                scores.append(d.scores[keep])
                classes.append(d.classes[keep])
        b = np.concatenate(boxes) if boxes else np.zeros((0, 4))
        s = np.concatenate(scores) if scores else np.zeros(0)
        c = np.concatenate(classes).astype(int) if classes else np.zeros(0, int)
        keep = batched_nms(b, s, c, iou)[:max_det]
        return Detections(b[keep], s[keep], c[keep], tuple(self.class_names), (w, h))
