"""Sign detector capacity against speed (issue #22): onnxruntime ms per 640x480 frame on the
target's thread count for network sizes (widths of the backbone), and what the large inputs cost
tiled (1360x800 road scenes, 1280x720 UAV frames: ``TiledDetector`` passes); with ``--eval``,
the real validation mAP@0.5 per class of trained checkpoints beside it.

    python -m benchmarks.detector_capacity [--threads 2] [--frames 30] \
        [--eval NAME=MODEL.onnx ...] [--real-dir /tmp/det22/real]

Untrained weights time the same as trained ones of the size; the sizes without a trained model
get no mAP column (training each size is what it costs: shared/detector/models/README.md).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

SIZES = {  # name -> (widths, depths, neck_ch, head_ch)
    "S (shipped)": ((16, 32, 64, 128, 256), (1, 2, 3, 2), 64, 48),
    "M": ((24, 48, 96, 192, 384), (1, 2, 3, 2), 96, 64),
    "L": ((32, 64, 128, 256, 512), (1, 2, 4, 2), 128, 96),
}
NAMES = ("road_sign", "shop_sign", "ground_vehicle")


def _frames(n: int, w: int, h: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, size=(h, w, 3), dtype=np.uint8) for _ in range(n)]


def _ms(det, frames) -> tuple[float, float]:
    """(wall ms, CPU ms of this process) per frame: on a shared machine the CPU time is the steadier
    measure of what the frame costs (a quiet 2-core target runs it in about CPU / threads ... CPU)."""
    for f in frames[:2]:
        det.detect(f)
    t0, c0 = time.perf_counter(), time.process_time()
    for f in frames:
        det.detect(f)
    return ((time.perf_counter() - t0) / len(frames) * 1000.0, (time.process_time() - c0) / len(frames) * 1000.0)


def _real_map(model: str, real_dir: Path, threads: int) -> dict:
    from shared.detector.backends import load_detector
    from shared.detector.data import load_data_yaml, load_split
    from shared.detector.evaluation import evaluate_samples
    from shared.detector.tiling import TiledDetector

    det = load_detector(model, threads=threads)
    out = {}
    for key, yaml, tile in (("road", "gtsdb_val.yaml", False), ("road tiled", "gtsdb_val.yaml", True),
                            ("shop street", "signboards_val_street.yaml", False)):
        spec = load_data_yaml(real_dir / yaml)
        rep, _ = evaluate_samples(TiledDetector(det) if tile else det, load_split(spec, "val"), spec.names)
        out[key] = rep.per_class["shop_sign" if key.startswith("shop") else "road_sign"]["map50"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--eval", action="append", default=[], metavar="SIZE=MODEL.onnx",
                    help="a trained model of one of the sizes: its real val mAP@0.5 goes in the table")
    ap.add_argument("--real-dir", default="/tmp/det22/real", help="python -m shared.detector.realdata --out")
    args = ap.parse_args(argv)

    from shared.detector.backends import OnnxDetector
    from shared.detector.export import export_onnx
    from shared.detector.model import CenterNetDW, count_parameters, default_meta, save_checkpoint
    from shared.detector.tiling import TiledDetector

    tmp = Path(tempfile.mkdtemp(prefix="scenefix-capacity-"))
    trained = dict(e.split("=", 1) for e in args.eval)
    f640, f1360, f1280 = _frames(args.frames, 640, 480), _frames(8, 1360, 800), _frames(8, 1280, 720)
    print(f"onnxruntime, {args.threads} thread(s), {os.cpu_count()} CPU(s), load {os.getloadavg()[0]:.1f}")
    print("ms: wall / CPU per frame (CPU: both threads' time; wall is inflated by other jobs on a shared machine)")
    print(f"{'size':<12} {'params':>7} {'ms 640x480':>12} {'ms 1360x800 tiled':>17} {'ms 1280x720 tiled':>17} "
          f"{'road mAP50':>10} {'road tiled':>10} {'shop street':>11}")
    for name, (widths, depths, neck, head) in SIZES.items():
        arch = {"widths": widths, "depths": depths, "neck_ch": neck, "head_ch": head}
        meta = default_meta(NAMES, (640, 480), **arch)
        model = CenterNetDW(3, widths, depths, neck, head)
        pt = tmp / f"{name[0]}.pt"
        save_checkpoint(pt, model, meta)
        onnx_path, _, _ = export_onnx(pt, tmp / f"{name[0]}.onnx")
        det = OnnxDetector(onnx_path, threads=args.threads)
        ms = _ms(det, f640)
        tiled = TiledDetector(det)
        ms_big, ms_uav = _ms(tiled, f1360), _ms(tiled, f1280)
        cols = ["-", "-", "-"]
        key = next((k for k in trained if name.startswith(k)), None)
        if key:
            m = _real_map(trained[key], Path(args.real_dir), args.threads)
            cols = [f"{m['road']:.3f}", f"{m['road tiled']:.3f}", f"{m['shop street']:.3f}"]
        ms, ms_big, ms_uav = (f"{a:.0f} / {b:.0f}" for a, b in (ms, ms_big, ms_uav))
        print(f"{name:<12} {count_parameters(model) / 1e6:>6.2f}M {ms:>12} {ms_big:>17} {ms_uav:>17} "
              f"{cols[0]:>10} {cols[1]:>10} {cols[2]:>11}")
    print(f"tiled passes: 1360x800 {TiledDetector(det).n_passes(1360, 800)}, "
          f"1280x720 {TiledDetector(det).n_passes(1280, 720)} (whole frame + 640x480 tiles)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
