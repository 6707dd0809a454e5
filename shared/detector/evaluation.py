"""Run a detector over a dataset split and score it with Eq. 1-3 and mAP (``shared.metrics``)."""

from __future__ import annotations

import numpy as np

from shared.detector.data import Sample, read_image
from shared.metrics import DetectionReport, ImageDetections, evaluate

EVAL_CONF = 0.001  # keep (almost) every detection for AP; P/R/F1 use their own threshold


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


def evaluate_samples(detector, samples: list[Sample], class_names, conf_threshold: float = 0.25,
                     progress: bool = False) -> tuple[DetectionReport, list[ImageDetections]]:
    images = predict_samples(detector, samples, progress=progress)
    return evaluate(images, list(class_names), conf_threshold=conf_threshold), images


def fitness(report: DetectionReport) -> float:
    """The model-selection score (as Ultralytics): 0.1 mAP@0.5 + 0.9 mAP@0.5:0.95."""
    return 0.1 * report.map50 + 0.9 * report.map50_95
