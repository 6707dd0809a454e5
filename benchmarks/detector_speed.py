"""Detector CPU speed at 640x480: ms/frame for torch eager and onnxruntime (goal <= 30 ms with
onnxruntime on the 2-core target), end to end (letterbox, network, decode + NMS) and network
only; and the shipped model's recorded training wall time.

    python -m benchmarks.detector_speed [--model shared/detector/models/signs.pt] [--frames 50]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

MODELS = Path(__file__).resolve().parents[1] / "shared" / "detector" / "models"


def _frames(n: int, w: int = 640, h: int = 480) -> list[np.ndarray]:
    from sitl.synthetic_signs import render_image

    rng = np.random.default_rng(0)
    return [render_image(rng, (w, h), max_objects=5, min_px=16)[0] for _ in range(n)]


def _time(fn, frames, warmup: int = 3) -> float:
    for f in frames[:warmup]:
        fn(f)
    t0 = time.perf_counter()
    for f in frames:
        fn(f)
    return (time.perf_counter() - t0) / len(frames) * 1000.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(MODELS / "signs.pt"), help="a .pt checkpoint (exported to ONNX here)")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args(argv)

    import torch

    from shared.detector.backends import OnnxDetector
    from shared.detector.export import export_onnx
    from shared.detector.model import CenterNetDW, count_parameters, default_meta, save_checkpoint
    from shared.detector.torch_backend import TorchDetector

    torch.set_num_threads(args.threads)
    model_path = Path(args.model)
    tmp = Path(tempfile.mkdtemp(prefix="scenefix-bench-"))
    if not model_path.is_file():  # untrained weights time the same
        print(f"({model_path} not found: timing an untrained model of the same architecture)")
        meta = default_meta(("road_sign", "shop_sign", "ground_vehicle"), (640, 480))
        model_path = tmp / "untrained.pt"
        save_checkpoint(model_path, CenterNetDW(3), meta)
    tdet = TorchDetector.from_checkpoint(model_path, threads=args.threads)
    onnx_path, meta, diff = export_onnx(model_path, tmp / "model.onnx")
    odet = OnnxDetector(onnx_path, threads=args.threads)
    frames = _frames(args.frames, *meta.input_size)
    x = [tdet.preprocess(f)[0] for f in frames[:10]]

    rows = []
    for name, det in (("torch eager", tdet), ("onnxruntime", odet)):
        e2e = _time(lambda f, d=det: d.detect(f), frames)  # the model's own thresholds, as at run time
        net = _time(lambda t, d=det: d.infer(t), x, warmup=2)
        rows.append((name, e2e, net))
    w, h = meta.input_size
    print(f"\nsign detector {meta.arch['name']}: {count_parameters(tdet.model) / 1e6:.2f} M parameters, "
          f"input {w}x{h}, {args.threads} thread(s), {os.cpu_count()} CPU(s); onnx-torch max diff {diff:.1e}")
    print(f"{'backend':<14} {'ms/frame (end to end)':>22} {'ms (network only)':>18}")
    for name, e2e, net in rows:
        print(f"{name:<14} {e2e:>22.1f} {net:>18.1f}")
    ok = rows[1][1] <= 30.0
    print(f"goal onnxruntime <= 30 ms/frame: {'met' if ok else 'NOT met'}")

    from shared.detector.model import load_checkpoint

    _, _, extra = load_checkpoint(model_path)
    hist = extra.get("history") or []
    if hist:
        tr = sum(h.get("train_s", 0.0) for h in hist)
        print(f"last training run of {model_path.name}: {len(hist)} epochs recorded, {tr / 60:.1f} min in the "
              f"training loop (excluding validation); wall time {extra.get('wall_s', float('nan')) / 60:.1f} min "
              f"(all stages: shared/detector/models/README.md)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
