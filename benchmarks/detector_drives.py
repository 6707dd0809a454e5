"""Sign detector on driven frames of fresh worlds: per preset, per class and per road-sign pass.

    python -m benchmarks.detector_drives [--seeds 56-64] [--duration-s 240] [--work DIR]
                                         [--model A.onnx --model B.pt ...] [--json OUT] [--quick]

A driven scenario passes about one road sign a minute (a road sign faces one approach street), so
one short scenario measures one or two physical road signs and a few of its frames decide the
road_sign F1. This renders one long drive per seed (``sitl.scenario``, presets street / occluded /
dark in turn over the seeds as given; ground camera 5 fps, every 4th frame labelled, UAV 0.5 fps, no
survey) and scores each model on them, as the processes run it (its own calibrated thresholds):

* P / R / F1 (Eq. 1-3) and mAP@0.5 per sign class on the labelled ground frames, per preset and in
  all (``shared.detector.evaluation``, IoU 0.5);
* sign false positives in the UAV frames (which carry no sign labels, models/README.md);
* road-sign passes: runs of labelled ground frames holding a road-sign label, consecutive up to a
  gap of 3 labelled frames (2.4 s); a pass is *found* when at least one of its road-sign labels is
  matched by a road_sign detection (IoU >= 0.5, at the threshold). A pass may hold two signs seen
  together; it then counts once.

Renders are kept in ``--work`` and reused when their recorded parameters (``benchmark_drive.json``)
match (the scenario generator is deterministic for its arguments); a folder holding anything else is
refused. Seeds 56-64 are the driven test worlds of the shipped model (stage I) in
``shared/detector/models/README.md``; 41-55 chose between models there (41-46 chose stage H, 47-55
were its test). None of them was ever trained on.
"""

from __future__ import annotations

import argparse
import json
import re
import tempfile
from pathlib import Path

import numpy as np

PRESETS = ("street", "occluded", "dark")
SIGN_CLASSES = ("road_sign", "shop_sign")
PASS_GAP_LABELLED = 3  # labelled frames without a road sign that still continue a pass
RENDER_MARKER = "benchmark_drive.json"  # the render's parameters, checked before a render is reused


def parse_seeds(text: str) -> list[int]:
    """``"47-55"``, ``"41,43,45"`` or a mix (``"41-43,50"``), in the order given."""
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        m = re.fullmatch(r"(\d+)-(\d+)", part)
        if m:
            a, b = int(m.group(1)), int(m.group(2))
            if b < a:
                raise argparse.ArgumentTypeError(f"seed range {part!r} runs backwards")
            out.extend(range(a, b + 1))
        elif part.isdigit():
            out.append(int(part))
        else:
            raise argparse.ArgumentTypeError(f"not a seed or seed range: {part!r}")
    if not out:
        raise argparse.ArgumentTypeError("no seeds")
    return out


def render_drives(work: Path, seeds: list[int], duration_s: float) -> list[tuple[int, str, Path]]:
    """(seed, preset, scenario folder) per seed; renders what ``work`` does not hold yet."""
    from tqdm import tqdm

    from sitl.scenario import ScenarioConfig, generate_scenario

    out = []
    for i, seed in enumerate(tqdm(seeds, desc="drives", unit="world")):
        preset = PRESETS[i % len(PRESETS)]
        folder = work / f"te_{preset}_{seed}"
        params = {"seed": seed, "preset": preset, "duration_s": float(duration_s), "ground_fps": 5.0, "uav_fps": 0.5}
        marker = folder / RENDER_MARKER
        if folder.exists():
            try:
                held = json.loads(marker.read_text())
            except (OSError, ValueError):
                held = None
            if held != params:
                raise SystemExit(f"{folder}: holds another render than {params} (no or another {RENDER_MARKER}); "
                                 "use another --work folder")
        else:
            generate_scenario(ScenarioConfig(out=folder, seed=seed, duration_s=duration_s, preset=preset,
                                             ground_fps=params["ground_fps"], uav_fps=params["uav_fps"],
                                             survey=False), progress=False)
            marker.write_text(json.dumps(params))
        out.append((seed, preset, folder))
    return out


def _samples(folder: Path):
    from shared.detector.data import load_data_yaml, load_split

    spec = load_data_yaml(folder / "labels" / "data.yaml")
    samples = load_split(spec, "train") + load_split(spec, "val")
    return sorted(samples, key=lambda s: s.image_path.name), spec.names


def _frame_no(sample) -> int:
    return int(re.search(r"_(\d+)$", sample.image_path.stem).group(1))


def road_sign_passes(has_road: list[bool], gap: int = PASS_GAP_LABELLED) -> list[list[int]]:
    """Indices (into ``has_road``: per labelled frame in frame order, whether it holds a road-sign
    label) of each road-sign pass: runs of frames with a road-sign label, continued across at most
    ``gap`` labelled frames without one."""
    passes, last = [], None
    for k, road in enumerate(has_road):
        if not road:
            continue
        if last is not None and k - last <= gap + 1:
            passes[-1].append(k)
        else:
            passes.append([k])
        last = k
    return passes


def _road_hits(im, road_id: int, thr: float) -> int:
    """Road-sign labels of one image matched by a road_sign detection at ``thr`` (IoU >= 0.5)."""
    from shared.geometry.metrics import iou_matrix

    t = np.asarray(im.true_boxes).reshape(-1, 4)[np.asarray(im.true_classes) == road_id]
    keep = (np.asarray(im.pred_classes) == road_id) & (np.asarray(im.pred_scores) >= thr)
    p = np.asarray(im.pred_boxes).reshape(-1, 4)[keep]
    if not len(t) or not len(p):
        return 0
    return int((iou_matrix(t, p) >= 0.5).any(axis=1).sum())


def score_model(model_path, drives) -> dict:
    """The benchmark's numbers for one model over ``drives`` (see the module docstring)."""
    from tqdm import tqdm

    from shared.detector.backends import load_detector
    from shared.detector.evaluation import evaluate_at, predict_samples

    det = load_detector(model_path)
    names = list(det.class_names)
    thr = det.thresholds(None)
    road = names.index("road_sign")
    ground, uav_fp, passes = {p: [] for p in PRESETS}, 0, []
    n_uav = 0
    for seed, preset, folder in tqdm(drives, desc=Path(str(model_path)).name, unit="world"):
        samples, label_names = _samples(folder)
        if list(label_names) != names:
            raise SystemExit(f"{folder}: label classes {label_names} differ from the model's {names}")
        images = predict_samples(det, samples)
        g = [(s, im) for s, im in zip(samples, images, strict=True) if s.image_path.stem.startswith("ground_")]
        for s, im in zip(samples, images, strict=True):
            if s.image_path.stem.startswith("uav_"):
                n_uav += 1
                pc, ps = np.asarray(im.pred_classes, int), np.asarray(im.pred_scores)
                uav_fp += int(sum(((pc == names.index(c)) & (ps >= thr[names.index(c)])).sum() for c in SIGN_CLASSES))
        ground[preset].extend(im for _, im in g)
        has_road = [bool((np.asarray(im.true_classes) == road).any()) for _, im in g]
        for idx in road_sign_passes(has_road):
            labels = sum(int((np.asarray(g[k][1].true_classes) == road).sum()) for k in idx)
            hits = sum(_road_hits(g[k][1], road, thr[road]) for k in idx)
            passes.append({"seed": seed, "preset": preset, "first_frame": _frame_no(g[idx[0]][0]),
                           "labels": labels, "hits": hits})
    sets = dict(ground)
    sets["all"] = [im for p in PRESETS for im in ground[p]]
    out = {"model": str(model_path), "thresholds": {n: float(t) for n, t in zip(names, thr, strict=True)}, "ground": {},
           "uav_images": n_uav, "uav_sign_false_positives": uav_fp, "road_sign_passes": passes}
    for key, ims in sets.items():
        if not ims:
            continue
        rep = evaluate_at(ims, names, thr)
        out["ground"][key] = {"images": len(ims), **{c: rep.per_class[c] for c in SIGN_CLASSES}}
    return out


def _table(results: list[dict]) -> str:
    rows = ["| model | set | class | n | P | R | F1 | mAP@0.5 |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        name = Path(r["model"]).name
        for key, d in r["ground"].items():
            for c in SIGN_CLASSES:
                m = d[c]
                if not m["n_true"]:
                    rows.append(f"| {name} | ground, {key} | {c} | 0 | - | - | - | - |")
                    continue
                rows.append(f"| {name} | ground, {key} | {c} | {m['n_true']} | {m['precision']:.3f} | "
                            f"{m['recall']:.3f} | {m['f1']:.3f} | {m['map50']:.3f} |")
    rows.append("")
    rows.append("| model | road-sign passes found | their labels found | UAV frames | sign FP in UAV frames |")
    rows.append("|---|---|---|---|---|")
    for r in results:
        ps = r["road_sign_passes"]
        found = sum(p["hits"] > 0 for p in ps)
        rows.append(f"| {Path(r['model']).name} | {found} / {len(ps)} | {sum(p['hits'] for p in ps)} / "
                    f"{sum(p['labels'] for p in ps)} | {r['uav_images']} | {r['uav_sign_false_positives']} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=parse_seeds, default=parse_seeds("56-64"),
                    help="worlds to drive, e.g. 47-55 or 41,43 (presets in turn, in this order; default 56-64)")
    ap.add_argument("--duration-s", type=float, default=240.0, help="drive length per world, s (default 240)")
    ap.add_argument("--work", type=Path, default=None,
                    help="keep / reuse the renders here (default: a temporary folder, removed at the end)")
    ap.add_argument("--model", action="append", default=None,
                    help="a .onnx or .pt model (repeat for several; default the shipped signs.onnx)")
    ap.add_argument("--json", type=Path, default=None, help="also write every number (and each pass) here")
    ap.add_argument("--quick", action="store_true", help="two worlds (47, 48), 60 s each")
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.duration_s = [47, 48], 60.0
    if args.duration_s <= 0:
        ap.error("--duration-s must be positive")

    from shared.detector.backends import DEFAULT_MODEL

    with tempfile.TemporaryDirectory(prefix="scenefix-drives-") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        drives = render_drives(work, args.seeds, args.duration_s)
        results = [score_model(m, drives) for m in (args.model or [DEFAULT_MODEL])]
    kept = f", renders kept in {work}" if args.work else ""
    print(f"driven frames of worlds {args.seeds} ({args.duration_s:g} s each){kept}")
    print(_table(results))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
