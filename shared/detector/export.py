"""ONNX export of a ``.pt`` checkpoint: the network only (decoding stays outside the graph, in
:mod:`shared.detector.decode`), a fixed input size, and the model metadata (class names, input
size, normalisation, format version) under the ONNX metadata key ``scenefix``. Needs the
``onnx`` package (torch's exporter writes through it); checks the export against torch."""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np
import torch

from shared.detector.meta import ONNX_METADATA_KEY, ModelMeta
from shared.detector.model import load_checkpoint

OPSET = 17


class ExportError(RuntimeError):
    """The export cannot run (missing ``onnx`` package) or does not match torch."""


def _onnx():
    try:
        import onnx
    except ImportError as exc:
        raise ExportError("ONNX export needs the 'onnx' package (pip install onnx)") from exc
    return onnx


def export_module(module: torch.nn.Module, example: torch.Tensor, out, metadata: dict[str, str] | None = None,
                  output_name: str = "output") -> Path:
    """Export ``module`` (eval mode) with input ``images`` and one output; attach ``metadata``."""
    onnx = _onnx()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    module.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation notice and tracer warnings
        torch.onnx.export(module, (example,), buf, dynamo=False, opset_version=OPSET, input_names=["images"],
                          output_names=[output_name], do_constant_folding=True)
    proto = onnx.load_from_string(buf.getvalue())
    for k, v in (metadata or {}).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    proto.producer_name = "scenefix"
    tmp = out.with_name(out.name + ".tmp")
    onnx.save(proto, str(tmp))
    tmp.replace(out)
    return out


def export_onnx(model_path, out, check: bool = True) -> tuple[Path, ModelMeta, float]:
    """``.pt`` -> ``.onnx``; returns (path, meta, max |onnx - torch| on a random input)."""
    model, meta, _ = load_checkpoint(model_path)
    w, h = meta.input_size
    x = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (1, 3, h, w)).astype(np.float32))
    path = export_module(model, x, out, {ONNX_METADATA_KEY: meta.to_json()})
    diff = float("nan")
    if check:
        import onnxruntime as ort

        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        got = sess.run(None, {"images": x.numpy()})[0]
        with torch.inference_mode():
            want = model(x).numpy()
        diff = float(np.abs(got - want).max())
    return path, meta, diff
