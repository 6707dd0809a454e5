"""Converters from the forms users have their labels in to the YOLO folders ``scenefix-detector``
reads (``images/`` + a parallel ``labels/`` of ``cls cx cy w h`` files + a ``data.yaml``):

- COCO JSON (``images``, ``annotations`` with ``bbox`` = [x, y, w, h] pixels, ``categories``);
- the GTSDB ``gt.txt`` form (``file;x0;y0;x1;y1;class`` per line, inclusive pixel corners, one
  line per sign; images without a line are backgrounds).

Images are linked (symlinks, default) or copied into ``OUT/images``; the source is never
modified. Errors name the file (and line or annotation) as :class:`ConvertError`.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from shared.detector.data import IMAGE_SUFFIXES, DatasetError


class ConvertError(DatasetError):
    """A source label file that cannot be converted; the message names it."""


@dataclass
class ConvertResult:
    out: Path
    images: int
    boxes: int
    skipped: int  # annotations dropped (class not mapped, crowd, degenerate)
    data_yaml: Path


def _image_size(path: Path) -> tuple[int, int]:
    try:  # Pillow (when installed) reads the header only
        from PIL import Image

        with Image.open(path) as im:
            return im.size
    except ImportError:
        pass
    except Exception as exc:  # Pillow's errors for a file that is not an image
        raise ConvertError(f"{path}: cannot read image: {exc}") from exc
    import cv2
    import numpy as np

    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise ConvertError(f"{path}: cannot decode image")
    return img.shape[1], img.shape[0]


def _place_image(src: Path, dst: Path, copy: bool) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists() or dst.is_symlink():
        dst.unlink()
    if copy:
        shutil.copy2(src, dst)
    else:
        os.symlink(src.resolve(), dst)


def _yolo_line(cls: int, x0: float, y0: float, x1: float, y1: float, w: int, h: int) -> str | None:
    x0, x1 = max(0.0, min(x0, w)), max(0.0, min(x1, w))
    y0, y1 = max(0.0, min(y0, h)), max(0.0, min(y1, h))
    if x1 - x0 <= 0 or y1 - y0 <= 0:
        return None
    return (f"{cls} {(x0 + x1) / 2 / w:.6f} {(y0 + y1) / 2 / h:.6f} {(x1 - x0) / w:.6f} {(y1 - y0) / h:.6f}")


def _write_yaml(out: Path, names: list[str]) -> Path:
    p = out / "data.yaml"
    p.write_text("path: .\ntrain: images\nval: images\nnames: [" + ", ".join(names) + "]\n", encoding="utf-8")
    return p


def parse_class_map(items, names: list[str]) -> dict:
    """``["SRC=NAME", ...]`` (SRC a source category name or id, ``*`` for every other one) ->
    {SRC: class id in ``names``}."""
    out = {}
    for item in items or []:
        src, sep, dst = str(item).partition("=")
        if not sep or not src.strip() or dst.strip() not in names:
            raise ConvertError(f"--map {item!r}: expected SOURCE=CLASS with CLASS one of {names}")
        out[src.strip()] = names.index(dst.strip())
    return out


def _mapped(class_map: dict, *keys) -> int | None:
    for k in keys:
        if str(k) in class_map:
            return class_map[str(k)]
    return class_map.get("*")


def coco_to_yolo(json_path, images_dir, out, names: list[str], class_map: dict | None = None,
                 copy: bool = False) -> ConvertResult:
    """COCO detection JSON -> YOLO folders. ``class_map`` maps a COCO category name or id (or
    ``*``) to a class id in ``names``; without it, categories whose name is one of ``names`` map
    to it. Unmapped categories and ``iscrowd`` boxes are skipped (counted)."""
    json_path, images_dir, out = Path(json_path), Path(images_dir), Path(out)
    try:
        d = json.loads(json_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConvertError(f"{json_path}: not a readable JSON file: {exc}") from exc
    if not isinstance(d, dict) or not isinstance(d.get("images"), list) or not isinstance(d.get("annotations"), list):
        raise ConvertError(f"{json_path}: not COCO detection JSON (needs 'images' and 'annotations' lists)")
    cats = {}
    for c in d.get("categories", []):
        try:
            cats[int(c["id"])] = str(c["name"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ConvertError(f"{json_path}: category without id/name: {c!r}") from exc
    if class_map is None:
        class_map = {n: i for i, n in enumerate(names)}
    images = {}
    for im in d["images"]:
        try:
            images[int(im["id"])] = (str(im["file_name"]), im.get("width"), im.get("height"))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConvertError(f"{json_path}: image entry without id/file_name: {im!r}") from exc
    lines: dict[int, list[str]] = {i: [] for i in images}
    skipped = n_boxes = 0
    sizes: dict[int, tuple[int, int]] = {}
    for k, a in enumerate(d["annotations"]):
        try:
            iid, cid = int(a["image_id"]), int(a["category_id"])
            x, y, bw, bh = (float(v) for v in a["bbox"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ConvertError(f"{json_path}: annotation {k} needs image_id, category_id and bbox [x, y, w, h]") \
                from exc
        if iid not in images:
            raise ConvertError(f"{json_path}: annotation {k} refers to image_id {iid}, which is not in 'images'")
        cls = _mapped(class_map, cats.get(cid, cid), cid)
        if cls is None or a.get("iscrowd"):
            skipped += 1
            continue
        if iid not in sizes:
            fn, w, h = images[iid]
            sizes[iid] = (int(w), int(h)) if w and h else _image_size(images_dir / fn)
        line = _yolo_line(cls, x, y, x + bw, y + bh, *sizes[iid])
        if line is None:
            skipped += 1
            continue
        lines[iid].append(line)
        n_boxes += 1
    for iid, (fn, _w, _h) in images.items():
        src = images_dir / fn
        if not src.is_file():
            raise ConvertError(f"{json_path}: image {fn!r} not found in {images_dir}")
        rel = Path(fn)
        _place_image(src, out / "images" / rel, copy)
        lp = out / "labels" / rel.with_suffix(".txt")
        lp.parent.mkdir(parents=True, exist_ok=True)
        lp.write_text("".join(s + "\n" for s in lines[iid]), encoding="utf-8")
    return ConvertResult(out, len(images), n_boxes, skipped, _write_yaml(out, names))


def gtsdb_to_yolo(gt_path, images_dir, out, names: list[str], class_map: dict | None = None,
                  copy: bool = False, suffix: str | None = None) -> ConvertResult:
    """GTSDB ``gt.txt`` (``file;x0;y0;x1;y1;class``, inclusive corners) -> YOLO folders. Every
    image in ``images_dir`` is written (one without a line is a background, as in GTSDB); a
    ``gt.txt`` file name is matched by its stem, so ``00001.ppm`` finds ``00001.jpg`` too.
    ``class_map`` maps the GTSDB class id (0-42, or ``*``) to a class id in ``names``; default every
    sign -> ``road_sign``."""
    gt_path, images_dir, out = Path(gt_path), Path(images_dir), Path(out)
    if class_map is None:
        if "road_sign" not in names:
            raise ConvertError(f"no class map given and no 'road_sign' in {names}")
        class_map = {"*": names.index("road_sign")}
    files = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) \
        if images_dir.is_dir() else []
    if suffix:
        files = [p for p in files if p.suffix.lower() == suffix.lower()]
    if not files:
        raise ConvertError(f"{images_dir}: no images")
    by_stem = {p.stem: p for p in files}
    try:
        text = gt_path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConvertError(f"{gt_path}: cannot read: {exc}") from exc
    lines: dict[str, list[str]] = {s: [] for s in by_stem}
    sizes: dict[str, tuple[int, int]] = {}
    skipped = n_boxes = 0
    for lineno, raw in enumerate(text.splitlines(), start=1):
        if not raw.strip():
            continue
        parts = raw.strip().split(";")
        where = f"{gt_path}:{lineno}"
        if len(parts) != 6:
            raise ConvertError(f"{where}: expected file;x0;y0;x1;y1;class, got {raw.strip()!r}")
        try:
            x0, y0, x1, y1 = (float(v) for v in parts[1:5])
            gid = int(parts[5])
        except ValueError as exc:
            raise ConvertError(f"{where}: not a number in {raw.strip()!r}") from exc
        stem = Path(parts[0]).stem
        if stem not in by_stem:
            raise ConvertError(f"{where}: image {parts[0]!r} not found in {images_dir}")
        cls = _mapped(class_map, gid)
        if cls is None:
            skipped += 1
            continue
        if stem not in sizes:
            sizes[stem] = _image_size(by_stem[stem])
        line = _yolo_line(cls, x0, y0, x1 + 1, y1 + 1, *sizes[stem])  # inclusive pixel corners
        if line is None:
            raise ConvertError(f"{where}: empty box {raw.strip()!r}")
        lines[stem].append(line)
        n_boxes += 1
    for stem, src in by_stem.items():
        _place_image(src, out / "images" / src.name, copy)
        lp = out / "labels" / f"{stem}.txt"
        lp.parent.mkdir(parents=True, exist_ok=True)
        lp.write_text("".join(s + "\n" for s in lines[stem]), encoding="utf-8")
    return ConvertResult(out, len(by_stem), n_boxes, skipped, _write_yaml(out, names))
