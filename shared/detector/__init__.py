"""Sign detector: finds road signs and shop signs (and the ground vehicle from the UAV) so that
scene matching only looks where the distinctive features are (Wang et al. 2025, Sect. 2.1).

Modules: ``labels`` and ``data`` (YOLO datasets), ``decode`` (letterbox, decoding, NMS; numpy),
``base`` (the interface every backend shares), ``backends`` (onnxruntime: ours and YOLOv8/YOLO11
exports; :func:`load_detector`), ``torch_backend``, ``model``, ``train``, ``export`` (torch),
``evaluation`` and ``plots`` (Eq. 1-3 and mAP via :mod:`shared.geometry.metrics`), ``cli``. The toy dataset
generator the tests train on is :mod:`sitl.synthetic_signs` (test data, not product).
Only ``model``, ``train``, ``export`` and ``torch_backend`` import torch.

May import: :mod:`shared` (:mod:`shared.geometry.metrics`), numpy, OpenCV, onnxruntime (the vehicles' run
time), torch and onnx (training and export, the ``[train]`` extra). Never ``ground``,
``companion`` or ``sitl``.
"""
