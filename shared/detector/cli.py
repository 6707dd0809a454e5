"""``scenefix-detector``: the sign detector's tools.

``score`` evaluates YOLO-format prediction files against ground-truth label files with the
paper's metrics (Eq. 1-3: precision, recall, F1) and mAP@0.5 / mAP@0.5:0.95, so the output of
any detector (ours or one trained with other tools) is measured the same way. ``train``,
``eval``, ``export`` and ``predict`` train, measure, deploy and run our detector. torch is only
imported by ``train``, ``export`` and a ``.pt`` model; ``.onnx`` models run in onnxruntime.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from shared.process.cli_common import (
    OUT_FILE_HELP,
    add_verbose,
    configure_logging,
    out_file,
    parse_command_line,
    sigterm_as_interrupt,
)

# numpy, OpenCV and the detector are imported by the commands, not here: --help stays fast
DEFAULT_MIN_VISIBLE = 0.35  # AugmentConfig.min_visible (a test checks that they agree)

DEFAULT_NAMES = "road_sign,shop_sign,ground_vehicle"
DEFAULT_CHECKPOINT = "signs.pt"
"""train's file name when --out is a folder (the shipped model's name)."""


class UsageError(ValueError):
    """Bad option values found after parsing (e.g. --crop larger than --imgsz)."""


def _cmd_score(args: argparse.Namespace) -> int:
    import numpy as np

    from shared.detector.labels import read_yolo_labels
    from shared.geometry.metrics import ImageDetections, evaluate

    names = [n.strip() for n in args.names.split(",") if n.strip()]
    truth_dir, pred_dir = Path(args.truth), Path(args.pred)
    for d, what in ((truth_dir, "--truth"), (pred_dir, "--pred")):
        if not d.is_dir():
            print(f"scenefix-detector: {what} {d} is not a directory", file=sys.stderr)
            return 2
    truth_files = sorted(truth_dir.glob("*.txt"))
    if not truth_files:
        print(f"scenefix-detector: no label files (*.txt) in {truth_dir}", file=sys.stderr)
        return 2
    truth_stems = {p.stem for p in truth_files}
    orphans = sorted(p.name for p in pred_dir.glob("*.txt") if p.stem not in truth_stems)
    if orphans:
        print(f"scenefix-detector: predictions without ground truth in {truth_dir}: {', '.join(orphans[:5])}",
              file=sys.stderr)
        return 2
    images = []
    for tf in truth_files:
        tc, tb, _ = read_yolo_labels(tf, len(names))
        pf = pred_dir / tf.name
        if pf.exists():
            pc, pb, ps = read_yolo_labels(pf, len(names), with_confidence=True)
        else:  # a detector that found nothing may write no file
            pc, pb, ps = np.zeros(0, dtype=int), np.zeros((0, 4)), np.zeros(0)
        images.append(ImageDetections(pb, ps, pc, tb, tc))
    report = evaluate(images, names, conf_threshold=args.conf)
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        _print_report(report, len(images), args.conf)
    return 0


def _size(text: str) -> tuple[int, int]:
    try:
        parts = [int(v) for v in text.replace("x", ",").split(",")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected W,H (e.g. 640,480), got {text!r}") from exc
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or min(parts) <= 0 or parts[0] % 32 or parts[1] % 32:
        raise argparse.ArgumentTypeError(f"expected W,H, positive multiples of 32 (e.g. 640,480), got {text!r}")
    return parts[0], parts[1]


def _min_side(text: str) -> dict:
    out = {}
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        name, sep, px = item.partition("=")
        try:
            v = float(px)
        except ValueError:
            v = -1.0
        if not sep or not name.strip() or not v >= 0:
            raise argparse.ArgumentTypeError(f"expected CLASS=PX[,CLASS=PX...] (e.g. road_sign=12), got {text!r}")
        out[name.strip()] = v
    return out


def _cmd_train(args: argparse.Namespace) -> int:
    from shared.detector.data import AugmentConfig
    from shared.detector.train import TrainConfig, train

    if args.stop_after is not None and not 1 <= args.stop_after <= args.epochs:
        raise UsageError(f"--stop-after must be in [1, --epochs {args.epochs}], got {args.stop_after}")
    if not 0.0 <= args.min_visible < 1.0:
        raise UsageError(f"--min-visible must be in [0, 1), got {args.min_visible}")
    args.out = str(out_file(args.out, DEFAULT_CHECKPOINT))
    cfg = TrainConfig(data=args.data, out=args.out, epochs=args.epochs, imgsz=args.imgsz, crop=args.crop,
                      batch=args.batch, lr=args.lr, seed=args.seed, augment=not args.no_augment,
                      val_max_images=args.val_max, progress=not (args.no_progress or args.quiet_log),
                      repeat_threshold=args.repeat_threshold, min_side=args.min_side or {},
                      calibrate=not args.no_calibrate, init=args.init,
                      min_side_after_augment=args.min_side_after_augment,
                      aug=AugmentConfig(min_visible=args.min_visible),
                      stop_after_epoch=None if args.stop_after is None else args.stop_after - 1)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    if args.crop and (args.crop[0] > args.imgsz[0] or args.crop[1] > args.imgsz[1]):
        raise UsageError(f"--crop {args.crop} is larger than --imgsz {args.imgsz}")
    res = train(cfg, resume=args.resume)
    m = res.best_metrics
    print(f"best epoch {res.best_epoch + 1}: val mAP50 {m['map50']:.4f} mAP50-95 {m['map50_95']:.4f} "
          f"F1 {m['f1']:.4f} -> {res.out}  ({res.params} parameters, {res.wall_s:.0f} s)")
    return 0


def _print_report(report, n_images: int, conf: float | None) -> None:
    print(f"images {n_images}  conf >= {conf if conf is not None else 'the model thresholds (column conf)'}")
    print(f"{'class':<16} {'n':>5} {'conf':>5} {'P':>6} {'R':>6} {'F1':>6} {'mAP50':>6} {'mAP50-95':>8}")
    for name, m in report.per_class.items():
        c = m.get("conf", conf)
        print(f"{name:<16} {m['n_true']:>5} {c:5.3f} {m['precision']:6.3f} {m['recall']:6.3f} {m['f1']:6.3f} "
              f"{m['map50']:6.3f} {m['map50_95']:8.3f}")
    print(f"{'all':<16} {'':>5} {'':>5} {report.precision:6.3f} {report.recall:6.3f} {report.f1:6.3f} "
          f"{report.map50:6.3f} {report.map50_95:8.3f}")


def _print_side_by_side(rows: list[tuple[str, object, int]]) -> None:
    """One table, a column block per evaluated set: n, conf, P, R, F1, mAP50 per class."""
    names = list(rows[0][1].per_class)
    w = 34
    print(f"{'':<16} " + " | ".join(f"{label[:w]:^{w}}" for label, _r, _n in rows))
    sub = f"{'n':>4} {'conf':>5} {'P':>5} {'R':>5} {'F1':>5} {'mAP50':>5}"
    print(f"{'class':<16} " + " | ".join(f"{sub:>{w}}" for _ in rows))
    for name in names:
        cells = []
        for _label, rep, _n in rows:
            m = rep.per_class[name]
            cell = (f"{m['n_true']:>4} {m.get('conf', 0):5.3f} {m['precision']:5.3f} {m['recall']:5.3f} "
                    f"{m['f1']:5.3f} {m['map50']:5.3f}") if m["n_true"] else f"{'-':>4}"
            cells.append(f"{cell:>{w}}")
        print(f"{name:<16} " + " | ".join(cells))
    print(f"{'images':<16} " + " | ".join(f"{n:>{w}}" for _label, _r, n in rows))


def _cmd_eval(args: argparse.Namespace) -> int:
    from shared.detector.backends import load_detector
    from shared.detector.data import check_images, load_data_yaml, load_split
    from shared.detector.evaluation import evaluate_samples

    datas = args.data if isinstance(args.data, list) else [args.data]
    names = [n.strip() for n in args.names.split(",")] if args.names else None
    det = None
    rows, results = [], []
    for data in datas:
        spec = load_data_yaml(data)
        split = args.split or ("test" if "test" in spec.splits else "val")
        samples = load_split(spec, split)
        check_images(samples)
        if det is None:
            det = load_detector(args.model, class_names=names or spec.names, threads=args.threads)
            if args.tile:
                from shared.detector.tiling import TiledDetector

                det = TiledDetector(det)
        if list(det.class_names) != list(spec.names):
            print(f"scenefix-detector: the model's classes {list(det.class_names)} differ from {spec.yaml_path}'s "
                  f"{spec.names}", file=sys.stderr)
            return 2
        report, images = evaluate_samples(det, samples, spec.names, conf_threshold=args.conf,
                                          progress=not args.json and sys.stderr.isatty())
        if args.plots:
            from shared.detector.plots import write_plots

            pdir = Path(args.plots) / Path(data).stem if len(datas) > 1 else args.plots
            paths = write_plots(images, spec.names, pdir, title=f"({Path(args.model).name}, {split})")
            if not args.json:
                print("plots: " + ", ".join(map(str, paths)))
        rows.append((f"{Path(data).stem} ({split})", report, len(images)))
        results.append({"data": str(data), "split": split, "images": len(images), **report.to_dict()})
        if not args.json and len(datas) == 1:
            print(f"model {args.model} ({det.backend}), {spec.yaml_path} split {split}")
            _print_report(report, len(images), args.conf)
    if args.json:
        print(json.dumps(rows[0][1].to_dict() if len(datas) == 1 else {"model": str(args.model), "sets": results}))
    elif len(datas) > 1:
        print(f"model {args.model} ({det.backend}); conf: "
              f"{args.conf if args.conf is not None else 'the model thresholds'}")
        _print_side_by_side(rows)
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from shared.detector.data import check_images, load_data_yaml, load_split
    from shared.detector.train import calibrate_checkpoint

    if args.out is not None:
        args.out = str(out_file(args.out, Path(args.model).name))
    spec = load_data_yaml(args.data)
    samples = load_split(spec, args.split)
    check_images(samples)
    classes = [c.strip() for c in args.classes.split(",") if c.strip()] if args.classes else None
    cal = calibrate_checkpoint(args.model, samples, args.out, args.min_side, tile=args.tile, classes=classes)
    print(f"{args.out or args.model}: confidence thresholds from the F1 peak on {len(samples)} {args.split} images: "
          + ", ".join(f"{k} {c:.3f} (F1 {f:.3f})" for k, (c, f) in cal.items()))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from shared.detector.export import ExportError, export_onnx

    try:
        path, meta, diff = export_onnx(args.model, out_file(args.out, Path(args.model).stem + ".onnx"))
    except ExportError as exc:
        raise UsageError(str(exc)) from exc
    print(f"{path}: input {meta.input_size[0]}x{meta.input_size[1]}, classes {list(meta.class_names)}, "
          f"max |onnxruntime - torch| = {diff:.2e}")
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    from shared.detector.backends import load_detector
    from shared.detector.data import IMAGE_SUFFIXES, read_image

    src = Path(args.source)
    files = sorted(p for p in src.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES) if src.is_dir() else [src]
    if not files or not files[0].exists():
        print(f"scenefix-detector: no images at {src}", file=sys.stderr)
        return 2
    names = [n.strip() for n in args.names.split(",")] if args.names else None
    det = load_detector(args.model, class_names=names, threads=args.threads)
    if args.tile:
        from shared.detector.tiling import TiledDetector

        det = TiledDetector(det)
    out = Path(args.out) if args.out else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    for f in files:
        d = det.detect(read_image(f), conf=args.conf, iou=args.iou)
        lines = d.to_yolo_lines()
        if out:
            (out / f"{f.stem}.txt").write_text("".join(line + "\n" for line in lines))
        else:
            for (x1, y1, x2, y2), s, n in zip(d.boxes, d.scores, d.names(), strict=True):
                print(f"{f.name} {n} {s:.3f} {x1:.1f} {y1:.1f} {x2:.1f} {y2:.1f}")
    return 0


def _cmd_convert(args: argparse.Namespace) -> int:
    from shared.detector.convert import coco_to_yolo, gtsdb_to_yolo, parse_class_map

    names = [n.strip() for n in args.names.split(",") if n.strip()]
    cmap = parse_class_map(args.map, names) if args.map else None
    fn = coco_to_yolo if args.format == "coco" else gtsdb_to_yolo
    res = fn(args.source, args.images, args.out, names, cmap, copy=args.copy)
    print(f"{res.out}: {res.images} images, {res.boxes} boxes ({res.skipped} annotations skipped: class not "
          f"mapped, crowd or empty) -> {res.data_yaml}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scenefix-detector",
        description="scenefix sign detector tools: finds shop signs and road signs so that scene matching "
                    "only looks where the distinctive features are (Wang et al. 2025, Sect. 2.1).",
    )
    add_verbose(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    score = sub.add_parser(
        "score", help="precision/recall/F1 (Eq. 1-3) and mAP of YOLO-format predictions",
        description="Compare prediction label files (cls cx cy w h conf, normalised) with ground-truth label "
                    "files (cls cx cy w h) of the same names. An image with no prediction file has no "
                    "detections; a prediction file without ground truth is an error.")
    score.add_argument("--pred", required=True, help="folder of prediction .txt files")
    score.add_argument("--truth", required=True, help="folder of ground-truth .txt files (YOLO labels/)")
    score.add_argument("--names", default=DEFAULT_NAMES, help=f"class names in id order (default {DEFAULT_NAMES})")
    score.add_argument("--conf", type=float, default=0.25, help="confidence threshold for P/R/F1 (default 0.25)")
    score.add_argument("--json", action="store_true",
                       help="one JSON object: precision, recall, f1, map50, map50_95, per_class")
    score.set_defaults(func=_cmd_score)

    tr = sub.add_parser(
        "train", help="train the detector on a YOLO dataset (data.yaml)",
        description="Train the CenterNet-style sign detector on CPU. Keeps the checkpoint with the best "
                    "validation fitness (0.1 mAP50 + 0.9 mAP50-95) at --out and the last state at "
                    "<out stem>.last.pt for --resume. Deterministic for a seed, dataset and thread count.")
    tr.add_argument("--data", required=True, help="data.yaml with train and val splits and names")
    tr.add_argument("--out", required=True, metavar="MODEL.pt",
                    help="the best checkpoint: " + OUT_FILE_HELP.format(default=DEFAULT_CHECKPOINT)
                    + "; the last state goes beside it as <stem>.last.pt")
    tr.add_argument("--epochs", type=int, default=30, help="epochs (default 30)")
    tr.add_argument("--imgsz", type=_size, default=(640, 480), help="network input W,H (default 640,480)")
    tr.add_argument("--crop", type=_size, default=None,
                    help="train on random W,H crops of the letterboxed frames (faster; same object scale)")
    tr.add_argument("--batch", type=int, default=8, help="batch size (default 8)")
    tr.add_argument("--lr", type=float, default=3e-3, help="peak learning rate (AdamW, cosine; default 3e-3)")
    tr.add_argument("--seed", type=int, default=0, help="seed for init, shuffling and augmentation (default 0)")
    tr.add_argument("--resume", action="store_true", help="continue from <out stem>.last.pt up to --epochs")
    tr.add_argument("--no-augment", action="store_true", help="no augmentation (for debugging)")
    tr.add_argument("--repeat-threshold", type=float, default=0.3,
                    help="oversample images of rare classes: repeat factor max(1, sqrt(t / image fraction)); "
                         "0 turns it off (default 0.3)")
    tr.add_argument("--val-max", type=int, default=None, help="validate on at most this many val images")
    tr.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    tr.add_argument("--min-side", type=_min_side, default=None, metavar="CLASS=PX[,CLASS=PX]",
                    help="the labels' minimum shorter box side per class, px per 640 px of frame width; stored in "
                         "the model, whose detections then follow the same rule (e.g. road_sign=12,shop_sign=12)")
    tr.add_argument("--min-side-after-augment", action="store_true",
                    help="apply --min-side to the boxes after scale augmentation and cropping as well (a sign "
                         "made smaller than the rule is no longer a positive)")
    tr.add_argument("--min-visible", type=float, default=DEFAULT_MIN_VISIBLE, metavar="F",
                    help="a box that the affine augmentation or the crop cuts to less than this fraction of its "
                         f"area is no longer a positive (default {DEFAULT_MIN_VISIBLE}; 0 with "
                         "--min-side-after-augment: kept while the --min-side rule keeps it, as the labels keep a "
                         "sign cut by the frame's edge; 0 without it: kept down to 2 px)")
    tr.add_argument("--init", default=None, metavar="MODEL.pt",
                    help="start from this checkpoint's weights (same classes and architecture; fine-tuning)")
    tr.add_argument("--stop-after", type=int, default=None, metavar="N",
                    help="end this run after epoch N (1-based) as if interrupted: the schedule stays that of --epochs "
                         "and --resume continues it")
    tr.add_argument("--no-calibrate", action="store_true",
                    help="do not choose per-class confidence thresholds (F1 peak on the val split) at the end")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.set_defaults(func=_cmd_train)

    ca = sub.add_parser(
        "calibrate", help="store per-class confidence thresholds (F1 peak on validation data) in a .pt",
        description="Run a .pt checkpoint on a split (val by default; never the test set) and store, per "
                    "class, the confidence where its F1 (Eq. 3) peaks as the model's default threshold. "
                    "train does this at its end; export carries the thresholds into the ONNX model.")
    ca.add_argument("--model", required=True, help="model.pt (rewritten unless --out)")
    ca.add_argument("--data", required=True, help="data.yaml")
    ca.add_argument("--split", choices=("train", "val", "test"), default="val", help="split (default val)")
    ca.add_argument("--out", default=None, metavar="MODEL.pt",
                    help="write the calibrated checkpoint here instead: "
                    + OUT_FILE_HELP.format(default="the --model file's name"))
    ca.add_argument("--min-side", type=_min_side, default=None, metavar="CLASS=PX[,CLASS=PX]",
                    help="first replace the model's minimum box sides (px per 640 px of frame width; detections "
                         "smaller are dropped), e.g. a little under the labels' rule to absorb box-size error")
    ca.add_argument("--tile", action="store_true",
                    help="frames larger than the network input: the whole frame plus overlapping native-resolution "
                         "tiles, merged by NMS (small signs keep their pixels; about 7 passes for 1360x800)")
    ca.add_argument("--classes", default=None, metavar="A,B",
                    help="choose only these classes' thresholds and keep the others (another data set per class)")
    ca.set_defaults(func=_cmd_calibrate)

    ev = sub.add_parser(
        "eval", help="precision/recall/F1 (Eq. 1-3) and mAP of a model on a dataset split",
        description="Run a model (.pt in torch, .onnx in onnxruntime: ours or a YOLOv8/YOLO11 export) on "
                    "the test split of data.yaml (val if there is none) and report P/R/F1 at --conf and "
                    "mAP@0.5, mAP@0.5:0.95 per class; --plots writes F1-vs-confidence and PR curves.")
    ev.add_argument("--model", required=True, help="model.pt or model.onnx")
    ev.add_argument("--data", required=True, action="append",
                    help="data.yaml; repeat it for several sets (real and simulator) in one side-by-side table")
    ev.add_argument("--split", choices=("train", "val", "test"), default=None, help="split (default test, else val)")
    ev.add_argument("--conf", type=float, default=None,
                    help="confidence threshold for P/R/F1 (default: the model's per-class thresholds, else 0.25)")
    ev.add_argument("--plots", default=None, metavar="DIR", help="write f1_confidence.png and pr_curve.png here")
    ev.add_argument("--names", default=None, help="class names for a YOLOv8 export without names metadata")
    ev.add_argument("--threads", type=int, default=None, help="inference threads (default: all cores)")
    ev.add_argument("--tile", action="store_true",
                    help="frames larger than the network input: the whole frame plus overlapping native-resolution "
                         "tiles, merged by NMS (small signs keep their pixels; about 7 passes for 1360x800)")
    ev.add_argument("--json", action="store_true",
                    help="one JSON object: precision, recall, f1, map50, map50_95, per_class")
    ev.set_defaults(func=_cmd_eval)

    ex = sub.add_parser("export", help="export a .pt checkpoint to ONNX (for onnxruntime)",
                        description="Export the network (decoding stays outside the graph) with the model "
                                    "metadata, and check it against torch.")
    ex.add_argument("--model", required=True, help="model.pt")
    ex.add_argument("--out", required=True, metavar="MODEL.onnx",
                    help="the ONNX model: " + OUT_FILE_HELP.format(default="the --model's stem + .onnx"))
    ex.set_defaults(func=_cmd_export)

    cv = sub.add_parser(
        "convert", help="convert COCO JSON or GTSDB gt.txt labels to the YOLO folders the other commands read",
        description="Write OUT/images (links to the source images, or copies with --copy), OUT/labels (one "
                    "'cls cx cy w h' file per image, empty for a background) and OUT/data.yaml. COCO: bbox "
                    "[x, y, w, h] pixels; categories map to classes by name unless --map. GTSDB: "
                    "'file;x0;y0;x1;y1;class' lines with inclusive corners, every class -> road_sign unless "
                    "--map; images without a line are backgrounds; a .ppm name matches any image of that stem.")
    cv.add_argument("format", choices=("coco", "gtsdb"), help="the source form")
    cv.add_argument("source", help="the COCO .json or the GTSDB gt.txt")
    cv.add_argument("--images", required=True, help="folder of the source images")
    cv.add_argument("--out", required=True, metavar="DIR", help="the output folder, YOLO layout (created)")
    cv.add_argument("--names", default=DEFAULT_NAMES, help=f"class names in id order (default {DEFAULT_NAMES})")
    cv.add_argument("--map", action="append", metavar="SRC=CLASS",
                    help="map a source category (COCO name or id, GTSDB class id, or * for the rest) to a "
                         "class; repeatable; unmapped categories are skipped")
    cv.add_argument("--copy", action="store_true", help="copy the images instead of linking them")
    cv.set_defaults(func=_cmd_convert)

    pr = sub.add_parser("predict", help="detect signs in images; print boxes or write YOLO prediction files",
                        description="With --out, writes one 'cls cx cy w h conf' file per image, the format "
                                    "'score --pred' reads.")
    pr.add_argument("--model", default=None, help="model .pt/.onnx (default: the shipped model)")
    pr.add_argument("--source", required=True, help="an image or a folder of images")
    pr.add_argument("--out", default=None, metavar="DIR",
                    help="the folder for prediction .txt files (created; default: print)")
    pr.add_argument("--conf", type=float, default=None,
                    help="confidence threshold (default: the model's per-class thresholds, else 0.25)")
    pr.add_argument("--iou", type=float, default=0.5, help="NMS IoU threshold (default 0.5)")
    pr.add_argument("--names", default=None, help="class names for a YOLOv8 export without names metadata")
    pr.add_argument("--threads", type=int, default=None, help="inference threads (default: all cores)")
    pr.add_argument("--tile", action="store_true",
                    help="frames larger than the network input: the whole frame plus overlapping native-resolution "
                         "tiles, merged by NMS (small signs keep their pixels; about 7 passes for 1360x800)")
    pr.set_defaults(func=_cmd_predict)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = parse_command_line(build_parser(), argv)
    configure_logging(args.verbose, args.quiet_log)
    from shared.detector.data import DatasetError
    from shared.detector.labels import LabelFormatError
    from shared.detector.meta import CheckpointError

    try:
        with sigterm_as_interrupt(argv is None):
            return int(args.func(args) or 0)
    except (LabelFormatError, DatasetError, CheckpointError, UsageError) as exc:
        print(f"scenefix-detector: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"scenefix-detector {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
