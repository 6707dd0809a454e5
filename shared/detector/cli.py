"""``scenefix-detector``: the sign detector's tools.

``score`` evaluates YOLO-format prediction files against ground-truth label files with the
paper's metrics (Eq. 1-3: precision, recall, F1) and mAP@0.5 / mAP@0.5:0.95, so the output of
any detector (ours or one trained with other tools) is measured the same way.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from shared.detector.labels import LabelFormatError, read_yolo_labels
from shared.metrics import ImageDetections, evaluate

DEFAULT_NAMES = "road_sign,shop_sign,ground_vehicle"


def _cmd_score(args: argparse.Namespace) -> int:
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
        print(f"images {len(images)}  conf >= {args.conf}")
        print(f"{'class':<16} {'n':>5} {'P':>6} {'R':>6} {'F1':>6} {'mAP50':>6} {'mAP50-95':>8}")
        for name, m in report.per_class.items():
            print(f"{name:<16} {m['n_true']:>5} {m['precision']:6.3f} {m['recall']:6.3f} {m['f1']:6.3f} "
                  f"{m['map50']:6.3f} {m['map50_95']:8.3f}")
        print(f"{'all':<16} {'':>5} {report.precision:6.3f} {report.recall:6.3f} {report.f1:6.3f} "
              f"{report.map50:6.3f} {report.map50_95:8.3f}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scenefix-detector",
        description="scenefix sign detector tools: finds shop signs and road signs so that scene matching "
                    "only looks where the distinctive features are (Wang et al. 2025, Sect. 2.1).",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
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
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except LabelFormatError as exc:
        print(f"scenefix-detector: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
