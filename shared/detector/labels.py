"""YOLO-format label files (Ultralytics layout): one ``cls cx cy w h [conf]`` line per object,
coordinates normalised to [0, 1]. Errors name the file and the line."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


class LabelFormatError(ValueError):
    """A label file line that is not ``cls cx cy w h [conf]`` with values in range."""


def read_yolo_labels(path: Path, n_classes: int, with_confidence: bool = False):
    """Read one label file -> (classes (N,), boxes xyxy normalised (N, 4), scores (N,)).

    An empty file is a valid background image. Truth files have 5 columns, prediction files 6
    (``with_confidence``). Raises :class:`LabelFormatError` naming ``path:line``.
    """
    path = Path(path)
    classes, boxes, scores = [], [], []
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise LabelFormatError(f"{path}: cannot read label file: {exc}") from exc
    want = 6 if with_confidence else 5
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split()
        where = f"{path}:{lineno}"
        if len(parts) != want:
            fields = "cls cx cy w h conf" if with_confidence else "cls cx cy w h"
            raise LabelFormatError(f"{where}: expected {want} values ({fields}), got {len(parts)}")
        try:
            cls_f = float(parts[0])
            vals = [float(v) for v in parts[1:]]
        except ValueError as exc:
            raise LabelFormatError(f"{where}: not a number: {line.strip()!r}") from exc
        if not cls_f.is_integer() or not 0 <= cls_f < n_classes:
            raise LabelFormatError(f"{where}: unknown class id {parts[0]} (dataset has {n_classes} classes)")
        if not all(math.isfinite(v) for v in vals):
            raise LabelFormatError(f"{where}: non-finite value in {line.strip()!r}")
        cx, cy, w, h = vals[:4]
        if not all(0.0 <= v <= 1.0 for v in (cx, cy, w, h)) or w <= 0 or h <= 0:
            raise LabelFormatError(f"{where}: cx, cy, w, h must lie in [0, 1] with w, h > 0, got {vals[:4]}")
        if with_confidence and not 0.0 <= vals[4] <= 1.0:
            raise LabelFormatError(f"{where}: confidence must lie in [0, 1], got {vals[4]}")
        classes.append(int(cls_f))
        boxes.append([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
        scores.append(vals[4] if with_confidence else 1.0)
    return (np.array(classes, dtype=int), np.array(boxes, dtype=float).reshape(-1, 4),
            np.array(scores, dtype=float))
