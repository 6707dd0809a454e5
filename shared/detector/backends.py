"""Detector backends behind one interface: ``detect(image_bgr) -> Detections``.

- :class:`OnnxDetector`: our exported model in onnxruntime (the run-time default, no torch);
- :class:`YoloV8OnnxDetector`: a user-supplied YOLOv8/YOLO11-style ONNX export, output
  (1, 4 + nc, N), decoded with our NMS (no Ultralytics import);
- ``shared.detector.torch_backend.TorchDetector``: a ``.pt`` checkpoint in torch eager (imported
  only when a ``.pt`` is loaded).

Pre- and post-processing live in :mod:`shared.detector.decode`, shared by all of them.
"""

from __future__ import annotations

import ast
import logging
from pathlib import Path

import numpy as np

from shared.detector.base import DetectorBase
from shared.detector.decode import centernet_candidates, yolov8_candidates
from shared.detector.meta import ONNX_METADATA_KEY, CheckpointError, ModelMeta, Normalisation

log = logging.getLogger(__name__)

PACKAGE_MODELS = Path(__file__).resolve().parent / "models"
DEFAULT_MODEL = PACKAGE_MODELS / "signs.onnx"


def _session(path: Path, threads: int | None):
    import onnxruntime as ort

    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = int(threads)
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise CheckpointError(f"{path}: onnxruntime cannot load it: {str(exc).splitlines()[0]}") from exc


class OnnxDetector(DetectorBase):
    """Our exported model (metadata key ``scenefix``) in onnxruntime."""

    backend = "onnxruntime"

    def __init__(self, path, threads: int | None = None, session=None, meta: ModelMeta | None = None):
        self.path = Path(path)
        self.session = session or _session(self.path, threads)
        if meta is None:
            md = self.session.get_modelmeta().custom_metadata_map
            if ONNX_METADATA_KEY not in md:
                raise CheckpointError(f"{self.path}: no scenefix metadata (use YoloV8OnnxDetector for other models)")
            meta = ModelMeta.from_json(md[ONNX_METADATA_KEY], str(self.path))
        self.meta = meta
        self.class_names, self.input_size, self.normalisation = meta.class_names, meta.input_size, meta.normalisation
        self.input_name = self.session.get_inputs()[0].name

    def infer(self, x: np.ndarray) -> np.ndarray:
        return self.session.run(None, {self.input_name: x})[0]

    def candidates(self, raw, conf):
        return centernet_candidates(raw, self.meta.num_classes, self.meta.stride, conf)


def _yolo_names(md: dict, nc: int, class_names) -> tuple[str, ...]:
    if class_names:
        names = tuple(class_names)
    elif "names" in md:  # Ultralytics writes str({0: 'person', ...})
        try:
            d = ast.literal_eval(md["names"])
            names = tuple(str(d[k]) for k in sorted(d)) if isinstance(d, dict) else tuple(map(str, d))
        except (ValueError, SyntaxError) as exc:
            raise CheckpointError(f"unreadable 'names' metadata {md['names'][:80]!r}; pass class names") from exc
    else:
        names = tuple(f"class{i}" for i in range(nc))
    if len(names) != nc:
        raise CheckpointError(f"the model outputs {nc} classes but {len(names)} class names were given")
    return names


class YoloV8OnnxDetector(DetectorBase):
    """A YOLOv8/YOLO11 ONNX export: input (1, 3, H, W) RGB / 255, letterboxed with grey 114;
    output (1, 4 + nc, N) of cx, cy, w, h (input pixels) and per-class scores. Class names come
    from ``class_names``, else the export's ``names`` metadata, else ``class0..``."""

    backend = "onnxruntime-yolov8"

    def __init__(self, path, class_names=None, input_size=None, threads: int | None = None, multi_label=False,
                 session=None):
        self.path = Path(path)
        self.session = session or _session(self.path, threads)
        inp, out = self.session.get_inputs()[0], self.session.get_outputs()[0]
        self.input_name = inp.name
        md = self.session.get_modelmeta().custom_metadata_map
        if input_size is None:
            h, w = inp.shape[2:4]
            if not (isinstance(h, int) and isinstance(w, int)):
                try:
                    sz = ast.literal_eval(md.get("imgsz", "[640, 640]"))
                    h, w = (sz, sz) if isinstance(sz, int) else sz
                except (ValueError, SyntaxError):
                    h, w = 640, 640
            input_size = (int(w), int(h))
        self.input_size = tuple(input_size)
        oshape = out.shape
        if len(oshape) != 3 or not isinstance(oshape[1], int) or oshape[1] < 5:
            raise CheckpointError(f"{self.path}: output {out.name} has shape {oshape}, expected YOLOv8 layout "
                                  "(1, 4 + nc, N) (YOLOv5-style (1, N, 5 + nc) is not supported)")
        self.class_names = _yolo_names(md, oshape[1] - 4, class_names)
        self.normalisation = Normalisation()
        self.multi_label = multi_label

    def infer(self, x: np.ndarray) -> np.ndarray:
        return self.session.run(None, {self.input_name: x})[0]

    def candidates(self, raw, conf):
        return yolov8_candidates(raw, len(self.class_names), conf, multi_label=self.multi_label)


def load_detector(path=None, backend: str = "auto", class_names=None, threads: int | None = None):
    """A detector for ``path`` (default: the shipped ONNX model). ``.pt`` -> torch eager;
    ``.onnx`` -> onnxruntime, ours if it carries scenefix metadata, else the YOLOv8 layout."""
    path = Path(path) if path is not None else DEFAULT_MODEL
    if not path.is_file():
        raise CheckpointError(f"{path}: model file not found")
    if path.suffix == ".pt" or backend == "torch":
        if path.suffix != ".pt":
            raise CheckpointError(f"{path}: the torch backend reads .pt checkpoints")
        from shared.detector.torch_backend import TorchDetector

        return TorchDetector.from_checkpoint(path, threads=threads)
    if path.suffix != ".onnx":
        raise CheckpointError(f"{path}: unknown model type (expected .pt or .onnx)")
    session = _session(path, threads)
    md = session.get_modelmeta().custom_metadata_map
    if backend == "yolov8" or ONNX_METADATA_KEY not in md:
        log.info("%s: no scenefix metadata, reading it as a YOLOv8/YOLO11 export", path)
        return YoloV8OnnxDetector(path, class_names=class_names, session=session)
    return OnnxDetector(path, session=session)
