"""The detector interface every backend shares: letterbox -> normalise -> ``infer`` -> ``candidates`` -> NMS.

Backends (:mod:`shared.detector.backends` for onnxruntime, :mod:`shared.detector.torch_backend` for
torch eager) subclass :class:`DetectorBase` and supply ``infer`` and ``candidates``; this module
imports numpy and the numpy decoder only, so a backend never has to import another to get it.
"""

from __future__ import annotations

import numpy as np

from shared.detector.decode import Detections, Letterbox, letterbox, postprocess, to_tensor
from shared.detector.meta import DEFAULT_CONF, Normalisation


class DetectorBase:
    """Letterbox -> normalise -> ``infer`` (backend) -> ``candidates`` (decoder) -> NMS."""

    class_names: tuple[str, ...]
    input_size: tuple[int, int]
    normalisation: Normalisation
    backend = "base"

    def infer(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def candidates(self, raw: np.ndarray, conf: float):  # pragma: no cover - abstract
        raise NotImplementedError

    def preprocess(self, image_bgr: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        if image_bgr is None or np.ndim(image_bgr) != 3 or np.shape(image_bgr)[2] != 3:
            raise ValueError(f"expected a BGR image (H, W, 3), got shape {np.shape(image_bgr)}")
        img, lb = letterbox(image_bgr, self.input_size, self.normalisation.pad_value)
        return to_tensor(img, self.normalisation), lb

    def raw(self, image_bgr: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        x, lb = self.preprocess(image_bgr)
        return self.infer(x), lb

    def thresholds(self, conf: float | None = None) -> np.ndarray:
        """Per-class confidence thresholds: ``conf`` for every class, or (``None``) the model's own
        (chosen where F1 peaks on validation data; 0.25 for a model without them)."""
        meta = getattr(self, "meta", None)
        if conf is not None:
            return np.full(len(self.class_names), float(conf))
        return np.array([meta.conf_for(n) if meta is not None else DEFAULT_CONF for n in self.class_names])

    def detect(self, image_bgr: np.ndarray, conf: float | None = None, iou: float = 0.5, max_det: int = 100,
               min_size: bool = True) -> Detections:
        """Detections in ``image_bgr``: above ``conf`` (default: the model's per-class thresholds),
        NMS at ``iou``; with ``min_size``, boxes smaller than the model's per-class minimum side
        (its labels' rule, scaled to this frame's width) are dropped."""
        out, lb = self.raw(image_bgr)
        thr = self.thresholds(conf)
        boxes, scores, classes = self.candidates(out, float(thr.min()))
        keep = scores >= thr[classes]
        meta = getattr(self, "meta", None)
        if min_size and meta is not None and meta.min_side_per_640_px and len(boxes):
            mins = np.array([meta.min_side_px(n, lb.src_w) * lb.scale for n in self.class_names])  # input px
            keep &= np.minimum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]) >= mins[classes]
        return postprocess(boxes[keep], scores[keep], classes[keep], lb, self.class_names, float(thr.min()), iou,
                           max_det)
