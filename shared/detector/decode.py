"""Pre- and post-processing shared by every detector backend, in numpy: letterboxing,
normalisation, decoding of our CenterNet-style output map and of a YOLOv8/YOLO11 ONNX output
(1, 4 + nc, N), and one class-aware NMS. Boxes are (x1, y1, x2, y2) pixels of the source frame.

Our network output, (1, nc + 4, H / s, W / s) at stride ``s``: channels ``0..nc-1`` are class
heatmaps (after sigmoid), then ``log(w / s)``, ``log(h / s)``, and the sub-cell offset of the
object centre ``dx``, ``dy`` in cells. An object is a local maximum (3 x 3) of its heatmap.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from shared.detector.meta import Normalisation

MAX_LOG_SIZE = 10.0  # clamp before exp(): a box is never wider than e^10 cells


@dataclass(frozen=True)
class Letterbox:
    """Source frame -> network input mapping: ``input = source * scale + (pad_x, pad_y)``."""

    scale: float
    pad_x: float
    pad_y: float
    src_w: int
    src_h: int

    def to_source(self, boxes_input_px: np.ndarray) -> np.ndarray:
        b = np.asarray(boxes_input_px, dtype=float).reshape(-1, 4).copy()
        b[:, [0, 2]] = (b[:, [0, 2]] - self.pad_x) / self.scale
        b[:, [1, 3]] = (b[:, [1, 3]] - self.pad_y) / self.scale
        b[:, [0, 2]] = b[:, [0, 2]].clip(0, self.src_w)
        b[:, [1, 3]] = b[:, [1, 3]].clip(0, self.src_h)
        return b

    def to_input(self, boxes_src_px: np.ndarray) -> np.ndarray:
        b = np.asarray(boxes_src_px, dtype=float).reshape(-1, 4).copy()
        b[:, [0, 2]] = b[:, [0, 2]] * self.scale + self.pad_x
        b[:, [1, 3]] = b[:, [1, 3]] * self.scale + self.pad_y
        return b


def letterbox(image: np.ndarray, size_wh: tuple[int, int], pad_value: int = 114) -> tuple[np.ndarray, Letterbox]:
    """Resize keeping the aspect ratio and pad (centred) to ``size_wh`` = (width, height)."""
    h0, w0 = image.shape[:2]
    w, h = size_wh
    scale = min(w / w0, h / h0)
    nw, nh = max(1, round(w0 * scale)), max(1, round(h0 * scale))
    pad_x, pad_y = (w - nw) // 2, (h - nh) // 2
    if (nw, nh) == (w0, h0):
        resized = image
    else:
        resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    if (nw, nh) == (w, h):
        out = np.ascontiguousarray(resized)
    else:
        out = np.full((h, w, 3), pad_value, dtype=np.uint8)
        out[pad_y:pad_y + nh, pad_x:pad_x + nw] = resized
    return out, Letterbox(scale, float(pad_x), float(pad_y), w0, h0)


def to_tensor(images_bgr: np.ndarray | list, norm: Normalisation) -> np.ndarray:
    """uint8 BGR (H, W, 3) or (B, H, W, 3) -> float32 (B, 3, H, W) normalised network input."""
    x = np.asarray(images_bgr)
    if x.ndim == 3:
        x = x[None]
    if norm.channel_order.upper() == "RGB":
        x = x[..., ::-1]
    x = x.astype(np.float32) * np.float32(1.0 / 255.0)
    x = (x - np.asarray(norm.mean, np.float32)) / np.asarray(norm.std, np.float32)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


@dataclass
class Detections:
    """Detections in one frame: ``boxes`` (N, 4) xyxy source pixels, ``scores`` (N,), ``classes`` (N,)."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    class_names: tuple[str, ...]
    image_size: tuple[int, int]  # (width, height) of the source frame

    def __len__(self) -> int:
        return len(self.scores)

    def names(self) -> list[str]:
        return [self.class_names[int(c)] for c in self.classes]

    def select(self, mask) -> Detections:
        return Detections(self.boxes[mask], self.scores[mask], self.classes[mask], self.class_names, self.image_size)

    def crops(self, image: np.ndarray, margin: float = 0.1) -> list[np.ndarray]:
        """Image patches of each detection, grown by ``margin`` of the box size on each side: the
        features of the frame handed to the scene recogniser."""
        h, w = image.shape[:2]
        out = []
        for x1, y1, x2, y2 in self.boxes:
            mx, my = margin * (x2 - x1), margin * (y2 - y1)
            a, b = int(max(0, np.floor(x1 - mx))), int(max(0, np.floor(y1 - my)))
            c, d = int(min(w, np.ceil(x2 + mx))), int(min(h, np.ceil(y2 + my)))
            out.append(image[b:max(d, b + 1), a:max(c, a + 1)])
        return out

    def sign_regions(self, classes=("road_sign", "shop_sign"), iou_threshold: float = 0.5) -> list[tuple]:
        """The boxes of ``classes`` as regions for the scene recogniser, best first, as
        (x0, y0, x1, y1) source pixels: NMS across those classes, so a sign that the detector
        scores as both a road and a shop sign is one region (the recogniser matches keypoints,
        not classes). NMS at ``iou_threshold``."""
        names = self.names()
        sel = np.array([n in classes for n in names], dtype=bool)
        if not sel.any():
            return []
        idx = np.flatnonzero(sel)
        keep = idx[nms(self.boxes[idx], self.scores[idx], iou_threshold)]
        return [tuple(float(v) for v in self.boxes[i]) for i in keep]

    def to_yolo_lines(self) -> list[str]:
        """``cls cx cy w h conf`` normalised lines (the format ``scenefix-detector score`` reads)."""
        w, h = self.image_size
        lines = []
        for (x1, y1, x2, y2), s, c in zip(self.boxes, self.scores, self.classes, strict=True):
            lines.append(f"{int(c)} {(x1 + x2) / 2 / w:.6f} {(y1 + y2) / 2 / h:.6f} {(x2 - x1) / w:.6f} "
                         f"{(y2 - y1) / h:.6f} {float(s):.5f}")
        return lines


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy non-maximum suppression -> indices kept, by descending score."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    order = np.argsort(-np.asarray(scores, dtype=float), kind="stable")
    x1, y1, x2, y2 = boxes.T
    areas = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    keep = []
    while order.size:
        i = order[0]
        keep.append(i)
        rest = order[1:]
        iw = np.clip(np.minimum(x2[i], x2[rest]) - np.maximum(x1[i], x1[rest]), 0, None)
        ih = np.clip(np.minimum(y2[i], y2[rest]) - np.maximum(y1[i], y1[rest]), 0, None)
        inter = iw * ih
        union = areas[i] + areas[rest] - inter
        iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
        order = rest[iou <= iou_threshold]
    return np.asarray(keep, dtype=int)


def batched_nms(boxes, scores, classes, iou_threshold: float) -> np.ndarray:
    """NMS within each class (boxes of different classes never suppress each other)."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    if len(boxes) == 0:
        return np.zeros(0, dtype=int)
    offset = (np.asarray(classes, dtype=float) * (boxes.max() + 1.0))[:, None]
    return nms(boxes + offset, scores, iou_threshold)


def postprocess(boxes_input_px, scores, classes, lb: Letterbox, class_names, conf: float = 0.25,
                iou: float = 0.5, max_det: int = 100) -> Detections:
    """Candidates in network-input pixels -> thresholded, NMS-ed detections in source pixels."""
    boxes = np.asarray(boxes_input_px, dtype=float).reshape(-1, 4)
    scores = np.asarray(scores, dtype=float).reshape(-1)
    classes = np.asarray(classes, dtype=int).reshape(-1)
    m = scores >= conf
    boxes, scores, classes = boxes[m], scores[m], classes[m]
    keep = batched_nms(boxes, scores, classes, iou)[:max_det]
    return Detections(lb.to_source(boxes[keep]), scores[keep], classes[keep], tuple(class_names),
                      (lb.src_w, lb.src_h))


def local_maxima(heat: np.ndarray) -> np.ndarray:
    """(C, H, W) -> bool mask of cells equal to the maximum of their 3 x 3 neighbourhood."""
    c, h, w = heat.shape
    p = np.full((c, h + 2, w + 2), -np.inf, dtype=heat.dtype)
    p[:, 1:-1, 1:-1] = heat
    m = heat.copy()
    for dy in range(3):
        for dx in range(3):
            np.maximum(m, p[:, dy:dy + h, dx:dx + w], out=m)
    return heat == m


def centernet_candidates(output: np.ndarray, num_classes: int, stride: int, conf: float = 0.01,
                         top_k: int = 300):
    """Our output map (1, nc + 4, h, w) -> candidate boxes (K, 4) in input pixels, scores, classes."""
    out = np.asarray(output, dtype=np.float32)
    if out.ndim == 4:
        out = out[0]
    if out.shape[0] != num_classes + 4:
        raise ValueError(f"model output has {out.shape[0]} channels, expected {num_classes} classes + 4")
    heat = out[:num_classes]
    peaks = local_maxima(heat) & (heat >= conf)
    cls, ys, xs = np.nonzero(peaks)
    sc = heat[cls, ys, xs]
    if len(sc) > top_k:
        sel = np.argsort(-sc, kind="stable")[:top_k]
        cls, ys, xs, sc = cls[sel], ys[sel], xs[sel], sc[sel]
    lw = np.clip(out[num_classes, ys, xs], -MAX_LOG_SIZE, MAX_LOG_SIZE)
    lh = np.clip(out[num_classes + 1, ys, xs], -MAX_LOG_SIZE, MAX_LOG_SIZE)
    cx = (xs + out[num_classes + 2, ys, xs]) * stride
    cy = (ys + out[num_classes + 3, ys, xs]) * stride
    bw, bh = np.exp(lw) * stride, np.exp(lh) * stride
    boxes = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1).astype(float)
    return boxes, sc.astype(float), cls.astype(int)


def yolov8_candidates(output: np.ndarray, num_classes: int | None = None, conf: float = 0.01,
                      multi_label: bool = False, top_k: int = 3000):
    """A YOLOv8/YOLO11 ONNX output (1, 4 + nc, N) (cx, cy, w, h in input pixels, then class
    scores after sigmoid) -> candidate boxes (K, 4) xyxy input pixels, scores, classes. With
    ``multi_label`` every class above ``conf`` of an anchor is a candidate, otherwise its best."""
    out = np.asarray(output, dtype=np.float32)
    if out.ndim == 3:
        if out.shape[0] != 1:
            raise ValueError(f"YOLOv8-layout output must have batch 1, got shape {out.shape}")
        out = out[0]
    if out.ndim != 2 or out.shape[0] < 5:
        raise ValueError(f"YOLOv8-layout output must be (1, 4 + nc, N), got shape {np.shape(output)}")
    nc = out.shape[0] - 4
    if num_classes is not None and nc != num_classes:
        raise ValueError(f"YOLOv8-layout output has {nc} classes, the model's names list has {num_classes}")
    xywh, cls_scores = out[:4].T, out[4:].T
    if multi_label:
        a, c = np.nonzero(cls_scores >= conf)
        sc = cls_scores[a, c]
    else:
        c = cls_scores.argmax(axis=1)
        sc = cls_scores[np.arange(len(c)), c]
        a = np.nonzero(sc >= conf)[0]
        c, sc = c[a], sc[a]
    if len(sc) > top_k:
        sel = np.argsort(-sc, kind="stable")[:top_k]
        a, c, sc = a[sel], c[sel], sc[sel]
    cx, cy, w, h = xywh[a].T
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1).astype(float)
    return boxes, sc.astype(float), c.astype(int)
