"""Detector metrics: Eq. 1-3 (precision, recall, F1), IoU matching, AP / mAP@0.5 and
mAP@0.5:0.95 (COCO-style 101-point interpolated precision envelope).

Boxes are (x1, y1, x2, y2) in any consistent unit (pixels or normalised). Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

IOU_THRESHOLDS_50_95 = np.round(np.arange(0.5, 0.951, 0.05), 2)


def precision(tp: int, fp: int) -> float:
    """Eq. 1: TP / (TP + FP); 0 when nothing was predicted."""
    return tp / (tp + fp) if tp + fp else 0.0


def recall(tp: int, fn: int) -> float:
    """Eq. 2: TP / (TP + FN); 0 when there is nothing to find."""
    return tp / (tp + fn) if tp + fn else 0.0


def f1_score(precision_: float, recall_: float) -> float:
    """Eq. 3: 2 P R / (P + R); 0 when both are 0."""
    return 2.0 * precision_ * recall_ / (precision_ + recall_) if precision_ + recall_ else 0.0


def iou_matrix(boxes_a, boxes_b) -> np.ndarray:
    """Pairwise intersection over union of (N, 4) and (M, 4) xyxy boxes -> (N, M)."""
    a = np.asarray(boxes_a, dtype=float).reshape(-1, 4)
    b = np.asarray(boxes_b, dtype=float).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0.0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0.0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0.0, None), axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / union, 0.0)


def match_detections(pred_boxes, pred_scores, true_boxes, iou_threshold: float) -> np.ndarray:
    """Greedy matching in descending score order: True where a prediction is a true positive
    (IoU >= threshold with a not-yet-matched ground-truth box). Returned in input order."""
    pred_boxes = np.asarray(pred_boxes, dtype=float).reshape(-1, 4)
    scores = np.asarray(pred_scores, dtype=float).reshape(-1)
    tp = np.zeros(len(pred_boxes), dtype=bool)
    if len(pred_boxes) == 0 or len(np.asarray(true_boxes).reshape(-1, 4)) == 0:
        return tp
    ious = iou_matrix(pred_boxes, true_boxes)
    taken = np.zeros(ious.shape[1], dtype=bool)
    for i in np.argsort(-scores, kind="stable"):
        cand = np.where(~taken, ious[i], -1.0)
        j = int(np.argmax(cand))
        if cand[j] >= iou_threshold:
            tp[i] = True
            taken[j] = True
    return tp


def average_precision(scores, is_tp, n_true: int) -> float:
    """Area under the interpolated precision-recall curve (101 recall points, COCO)."""
    if n_true == 0:
        return float("nan")
    scores = np.asarray(scores, dtype=float)
    order = np.argsort(-scores, kind="stable")
    tp = np.asarray(is_tp, dtype=bool)[order]
    if tp.size == 0:
        return 0.0
    ctp = np.cumsum(tp)
    cfp = np.cumsum(~tp)
    rec = ctp / n_true
    prec = ctp / np.maximum(ctp + cfp, 1)
    envelope = np.maximum.accumulate(prec[::-1])[::-1]
    points = np.linspace(0.0, 1.0, 101)
    idx = np.searchsorted(rec, points, side="left")
    sampled = np.where(idx < len(envelope), envelope[np.minimum(idx, len(envelope) - 1)], 0.0)
    return float(sampled.mean())


@dataclass
class ImageDetections:
    """One image: predictions (boxes (N, 4), scores (N,), classes (N,)) and truth (boxes, classes)."""

    pred_boxes: np.ndarray
    pred_scores: np.ndarray
    pred_classes: np.ndarray
    true_boxes: np.ndarray
    true_classes: np.ndarray


@dataclass
class DetectionReport:
    """Eq. 1-3 at ``conf_threshold`` and IoU 0.5, plus mAP, overall and per class."""

    precision: float
    recall: float
    f1: float
    map50: float
    map50_95: float
    per_class: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"precision": self.precision, "recall": self.recall, "f1": self.f1, "map50": self.map50,
                "map50_95": self.map50_95, "per_class": self.per_class}


def evaluate(images: list[ImageDetections], class_names: list[str], conf_threshold: float = 0.25) -> DetectionReport:
    """Precision/recall/F1 (Eq. 1-3) of detections above ``conf_threshold`` at IoU 0.5, and
    AP@0.5 / AP@0.5:0.95 per class over all detections; means over the classes present."""
    per_class = {}
    tp_all = fp_all = fn_all = 0
    ap50s, ap5095s = [], []
    for c, name in enumerate(class_names):
        scores_c, tp_c = [], {t: [] for t in IOU_THRESHOLDS_50_95}
        n_true = 0
        tp_conf = fp_conf = 0
        for im in images:
            pm = np.asarray(im.pred_classes) == c
            tm = np.asarray(im.true_classes) == c
            pb, ps = np.asarray(im.pred_boxes).reshape(-1, 4)[pm], np.asarray(im.pred_scores)[pm]
            tb = np.asarray(im.true_boxes).reshape(-1, 4)[tm]
            n_true += len(tb)
            scores_c.append(ps)
            for t in IOU_THRESHOLDS_50_95:
                tp_c[t].append(match_detections(pb, ps, tb, t))
            keep = ps >= conf_threshold
            m = match_detections(pb[keep], ps[keep], tb, 0.5)
            tp_conf += int(m.sum())
            fp_conf += int((~m).sum())
        fn_conf = n_true - tp_conf
        scores_all = np.concatenate(scores_c) if scores_c else np.zeros(0)
        aps = [average_precision(scores_all, np.concatenate(tp_c[t]) if tp_c[t] else np.zeros(0, bool), n_true)
               for t in IOU_THRESHOLDS_50_95]
        p, r = precision(tp_conf, fp_conf), recall(tp_conf, fn_conf)
        per_class[name] = {"precision": p, "recall": r, "f1": f1_score(p, r), "map50": aps[0],
                           "map50_95": float(np.mean(aps)) if n_true else float("nan"), "n_true": n_true,
                           "tp": tp_conf, "fp": fp_conf, "fn": fn_conf}
        tp_all, fp_all, fn_all = tp_all + tp_conf, fp_all + fp_conf, fn_all + fn_conf
        if n_true:
            ap50s.append(aps[0])
            ap5095s.append(float(np.mean(aps)))
    p, r = precision(tp_all, fp_all), recall(tp_all, fn_all)
    return DetectionReport(p, r, f1_score(p, r), float(np.mean(ap50s)) if ap50s else 0.0,
                           float(np.mean(ap5095s)) if ap5095s else 0.0, per_class)
