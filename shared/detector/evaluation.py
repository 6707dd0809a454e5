"""Run a detector over a dataset split and score it with Eq. 1-3 and mAP (``shared.geometry.metrics``);
choose per-class confidence thresholds where F1 peaks (the paper's Fig. 8 curve)."""

from __future__ import annotations

import numpy as np

from shared.detector.data import Sample, read_image
from shared.geometry.metrics import DetectionReport, ImageDetections, evaluate

EVAL_CONF = 0.001  # keep (almost) every detection for AP; P/R/F1 use their own threshold
MIN_CALIBRATED_CONF = 0.05  # a calibrated threshold is never below this


def predict_samples(detector, samples: list[Sample], conf: float = EVAL_CONF, iou: float = 0.5,
                    max_det: int = 100, progress: bool = False) -> list[ImageDetections]:
    """Detections and truth of each sample, in source-image pixels."""
    it = samples
    if progress:
        from tqdm import tqdm

        it = tqdm(samples, desc="eval", unit="img", leave=False)
    out = []
    for s in it:
        img = read_image(s.image_path)
        h, w = img.shape[:2]
        det = detector.detect(img, conf=conf, iou=iou, max_det=max_det)
        truth = np.asarray(s.boxes_norm, dtype=float).reshape(-1, 4) * np.array([w, h, w, h], dtype=float)
        out.append(ImageDetections(det.boxes, det.scores, det.classes, truth, np.asarray(s.classes, dtype=int)))
    return out


def above_thresholds(images: list[ImageDetections], thresholds) -> list[ImageDetections]:
    """Each image's predictions with score >= the threshold of their class."""
    thr = np.asarray(thresholds, dtype=float)
    out = []
    for im in images:
        pc = np.asarray(im.pred_classes, dtype=int)
        keep = np.asarray(im.pred_scores) >= thr[pc] if len(pc) else np.zeros(0, bool)
        out.append(ImageDetections(np.asarray(im.pred_boxes).reshape(-1, 4)[keep], np.asarray(im.pred_scores)[keep],
                                   pc[keep], im.true_boxes, im.true_classes))
    return out


def evaluate_at(images: list[ImageDetections], class_names, thresholds) -> DetectionReport:
    """Like :func:`shared.geometry.metrics.evaluate`, with P/R/F1 at a per-class confidence threshold
    (mAP over every detection); each class entry also records its ``conf``."""
    thr = np.asarray(thresholds, dtype=float).reshape(-1)
    names = list(class_names)
    if thr.size == 1:
        thr = np.full(len(names), float(thr[0]))
    full = evaluate(images, names, conf_threshold=0.0)
    at = evaluate(above_thresholds(images, thr), names, conf_threshold=0.0)
    per_class = {}
    for i, n in enumerate(names):
        d = dict(at.per_class[n])
        d["map50"], d["map50_95"], d["conf"] = full.per_class[n]["map50"], full.per_class[n]["map50_95"], float(thr[i])
        per_class[n] = d
    return DetectionReport(at.precision, at.recall, at.f1, full.map50, full.map50_95, per_class)


def evaluate_samples(detector, samples: list[Sample], class_names, conf_threshold: float | None = None,
                     progress: bool = False) -> tuple[DetectionReport, list[ImageDetections]]:
    """Run ``detector`` on ``samples``; P/R/F1 at ``conf_threshold`` (``None``: the detector's
    per-class thresholds, see ``DetectorBase.thresholds``)."""
    images = predict_samples(detector, samples, progress=progress)
    if hasattr(detector, "thresholds"):
        thr = detector.thresholds(conf_threshold)
    else:
        thr = np.full(len(class_names), 0.25 if conf_threshold is None else float(conf_threshold))
    return evaluate_at(images, class_names, thr), images


def best_f1_thresholds(images: list[ImageDetections], class_names, floor: float = MIN_CALIBRATED_CONF) -> dict:
    """Per class: the confidence where its F1 (Eq. 3) peaks on these images (the first of equal
    maxima, never below ``floor``), with the F1 there: ``{name: (conf, f1)}``; classes without
    truth are left out."""
    from shared.detector.plots import class_curves

    out = {}
    for i, name in enumerate(class_names):
        c = class_curves(images, i)
        if not c["n_true"]:
            continue
        ok = c["conf"] >= floor
        k = int(np.argmax(np.where(ok, c["f1"], -1.0)))
        out[name] = (round(float(c["conf"][k]), 3), float(c["f1"][k]))
    return out


def fitness(report: DetectionReport) -> float:
    """The model-selection score (as Ultralytics): 0.1 mAP@0.5 + 0.9 mAP@0.5:0.95."""
    return 0.1 * report.map50 + 0.9 * report.map50_95
