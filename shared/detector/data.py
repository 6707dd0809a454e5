"""YOLO-format datasets (Ultralytics layout): a ``data.yaml`` naming the splits and classes,
``images/`` and a parallel ``labels/`` tree of ``cls cx cy w h`` files. Loading, validation with
errors naming the file (and line), augmentation and CenterNet training targets. numpy + cv2.

``data.yaml`` keys: ``path`` (dataset root, relative to the yaml; default its folder), ``train``,
``val`` and optional ``test`` (a folder of images, a ``.txt`` list of image paths, or a list of
either, relative to the root), ``names`` (a list or an ``{id: name}`` map) and optional ``nc``.
The label file of ``.../images/x/a.png`` is ``.../labels/x/a.txt``; an empty or missing label
file is a background image (missing ones are counted and logged), but a split whose images have
no label file at all is an error.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from shared.detector.labels import LabelFormatError, read_yolo_labels

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


class DatasetError(ValueError):
    """A data.yaml, folder, image or label file that cannot be used; the message names it."""


# ---------------------------------------------------------------- data.yaml (PyYAML)


def parse_data_yaml(text: str, source: str = "data.yaml") -> dict:
    """A data.yaml's mapping, read with PyYAML's safe loader (any YAML a user writes); a
    document that is not a mapping, a syntax error or a duplicate key is a :class:`DatasetError`
    naming ``source`` and the line."""
    import yaml

    class _Loader(yaml.SafeLoader):
        pass

    def _mapping(loader, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = loader.construct_object(key_node, deep=deep)
            if key in seen:
                raise DatasetError(f"{source}:{key_node.start_mark.line + 1}: duplicate key {key!r}")
            seen.add(key)
        return loader.construct_mapping(node, deep)

    _Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping)
    try:
        data = yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        if mark is None or mark.line >= len(text.splitlines()):  # found only at the end: where it began
            mark = exc.context_mark or mark
        line = f":{mark.line + 1}" if mark is not None else ""
        raise DatasetError(f"{source}{line}: not valid YAML: {exc.problem or exc}") from None
    except yaml.YAMLError as exc:
        raise DatasetError(f"{source}: not valid YAML: {exc}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise DatasetError(f"{source}:1: expected 'key: value' lines (a mapping), got a {type(data).__name__}")
    return data


# ---------------------------------------------------------------- dataset spec and samples


@dataclass
class DatasetSpec:
    yaml_path: Path
    root: Path
    names: list[str]
    splits: dict[str, list[Path]] = field(default_factory=dict)  # split -> folders / list files


def _names_from(value, where: str, nc) -> list[str]:
    if isinstance(value, list):
        names = [str(v) for v in value]
    elif isinstance(value, dict):
        try:
            ids = sorted(int(k) for k in value)
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"{where}: 'names' map keys must be class ids 0..n-1") from exc
        if ids != list(range(len(ids))):
            raise DatasetError(f"{where}: 'names' ids must be 0..{len(ids) - 1} without gaps, got {ids}")
        names = [str(value[k] if k in value else value[str(k)]) for k in ids]
    else:
        raise DatasetError(f"{where}: 'names' must be a list or an id: name map")
    if not names:
        raise DatasetError(f"{where}: 'names' is empty")
    if nc is not None and int(nc) != len(names):
        raise DatasetError(f"{where}: nc: {nc} but {len(names)} names")
    return names


def load_data_yaml(path) -> DatasetSpec:
    """Read and check a data.yaml: every split it names must exist (raises :class:`DatasetError`)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: data.yaml not found")
    try:
        d = parse_data_yaml(path.read_text(encoding="utf-8"), str(path))
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: not a text file: {exc}") from exc
    if "names" not in d:
        raise DatasetError(f"{path}: no 'names' (the class names in id order)")
    names = _names_from(d["names"], str(path), d.get("nc"))
    root = Path(d["path"]) if d.get("path") else Path(".")
    if not root.is_absolute():
        root = path.parent / root
    spec = DatasetSpec(path, root, names)
    for split in ("train", "val", "test"):
        v = d.get(split)
        if v is None:
            continue
        entries = v if isinstance(v, list) else [v]
        paths = []
        for e in entries:
            p = Path(str(e))
            p = p if p.is_absolute() else root / p
            if not p.exists():
                raise DatasetError(f"{path}: {split}: {e!r} -> {p} does not exist")
            paths.append(p)
        spec.splits[split] = paths
    return spec


def label_path_for(image_path: Path) -> Path:
    """Ultralytics rule: the last ``images`` path component becomes ``labels``, suffix ``.txt``."""
    parts = list(image_path.parts)
    for i in range(len(parts) - 2, -1, -1):
        if parts[i] == "images":
            parts[i] = "labels"
            return Path(*parts).with_suffix(".txt")
    return image_path.with_suffix(".txt")


def list_images(spec: DatasetSpec, split: str) -> list[Path]:
    if split not in spec.splits:
        raise DatasetError(f"{spec.yaml_path}: no {split!r} split (it has {', '.join(spec.splits) or 'none'})")
    images: list[Path] = []
    for p in spec.splits[split]:
        if p.is_dir():
            images += sorted(q for q in p.rglob("*") if q.suffix.lower() in IMAGE_SUFFIXES)
        elif p.suffix == ".txt":
            for lineno, line in enumerate(p.read_text(encoding="utf-8").splitlines(), start=1):
                if line.strip():
                    q = Path(line.strip())
                    q = q if q.is_absolute() else spec.root / q
                    if not q.is_file():
                        raise DatasetError(f"{p}:{lineno}: image {q} does not exist")
                    images.append(q)
        elif p.suffix.lower() in IMAGE_SUFFIXES:
            images.append(p)
        else:
            raise DatasetError(f"{spec.yaml_path}: {split}: {p} is neither a folder, an image nor a .txt list")
    if not images:
        where = ", ".join(map(str, spec.splits[split]))
        raise DatasetError(f"{spec.yaml_path}: {split} split has no images in {where}")
    return images


@dataclass
class Sample:
    image_path: Path
    label_path: Path
    classes: np.ndarray  # (N,)
    boxes_norm: np.ndarray  # (N, 4) xyxy normalised


def load_split(spec: DatasetSpec, split: str) -> list[Sample]:
    """Images and labels of a split; label errors raise :class:`LabelFormatError` (file:line)."""
    samples, missing = [], 0
    for img in list_images(spec, split):
        lp = label_path_for(img)
        if lp.is_file():
            c, b, _ = read_yolo_labels(lp, len(spec.names))
        else:
            missing += 1
            c, b = np.zeros(0, dtype=int), np.zeros((0, 4))
        samples.append(Sample(img, lp, c, b))
    if missing == len(samples):
        raise DatasetError(f"{spec.yaml_path}: {split} split: none of its {len(samples)} images has a label file "
                           f"(expected e.g. {samples[0].label_path})")
    if missing:
        log.warning("%s split: %d of %d images have no label file: treated as background", split, missing,
                    len(samples))
    return samples


def read_image(path) -> np.ndarray:
    """BGR uint8 (H, W, 3); :class:`DatasetError` naming the file when it cannot be decoded."""
    path = Path(path)
    data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
    if data is None:
        raise DatasetError(f"{path}: image file not found")
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise DatasetError(f"{path}: cannot decode image (corrupt or not an image)")
    return img


def check_images(samples: list[Sample]) -> tuple[int, int]:
    """Decode every image once (before training starts); raises naming the corrupt files."""
    bad = []
    size = None
    for s in samples:
        try:
            img = read_image(s.image_path)
            size = size or (img.shape[1], img.shape[0])
        except DatasetError as exc:
            bad.append(str(exc))
    if bad:
        more = f" (and {len(bad) - 5} more)" if len(bad) > 5 else ""
        raise DatasetError(f"{len(bad)} unreadable image(s): " + "; ".join(bad[:5]) + more)
    return size


# ---------------------------------------------------------------- augmentation


@dataclass
class AugmentConfig:
    """Scale/shift, flip, brightness/contrast (dark and bright scenes), blur, noise, occlusion."""

    scale: tuple[float, float] = (0.7, 1.6)
    shift: float = 0.2  # of the input size
    flip_p: float = 0.5
    gain: tuple[float, float] = (0.4, 1.4)  # brightness multiplier (dark / bright scenes)
    bias: tuple[float, float] = (-30.0, 30.0)  # brightness offset (pixel values)
    gamma: tuple[float, float] = (0.7, 1.5)
    hsv_p: float = 0.5
    blur_p: float = 0.3
    noise_p: float = 0.3
    occlusion_p: float = 0.4
    min_visible: float = 0.35  # a box cropped to less than this fraction of its area is dropped


def random_affine(image, boxes_px, classes, rng: np.random.Generator, cfg: AugmentConfig, pad_value: int = 114):
    h, w = image.shape[:2]
    s = math.exp(rng.uniform(math.log(cfg.scale[0]), math.log(cfg.scale[1])))
    tx = rng.uniform(-cfg.shift, cfg.shift) * w + (1 - s) * w / 2
    ty = rng.uniform(-cfg.shift, cfg.shift) * h + (1 - s) * h / 2
    flip = rng.random() < cfg.flip_p
    # x' = s x + tx, or mirrored x' = s (w - x) + tx
    a = np.array([[-s if flip else s, 0, tx + s * w if flip else tx], [0, s, ty]], dtype=np.float64)
    # ``a`` maps continuous coordinates (pixel i spans [i, i + 1)); cv2 maps pixel centres
    a_cv = a.copy()
    a_cv[:, 2] += a[:, :2] @ np.array([0.5, 0.5]) - 0.5
    out = cv2.warpAffine(image, a_cv, (w, h), flags=cv2.INTER_LINEAR, borderValue=(pad_value,) * 3)
    b = np.asarray(boxes_px, dtype=float).reshape(-1, 4)
    if len(b):
        xs = b[:, [0, 2]] * a[0, 0] + a[0, 2]
        ys = b[:, [1, 3]] * a[1, 1] + a[1, 2]
        nb = np.stack([xs.min(1), ys.min(1), xs.max(1), ys.max(1)], axis=1)
        area0 = (nb[:, 2] - nb[:, 0]) * (nb[:, 3] - nb[:, 1])
        nb[:, [0, 2]] = nb[:, [0, 2]].clip(0, w)
        nb[:, [1, 3]] = nb[:, [1, 3]].clip(0, h)
        area1 = (nb[:, 2] - nb[:, 0]) * (nb[:, 3] - nb[:, 1])
        keep = (area1 >= cfg.min_visible * np.maximum(area0, 1e-9)) & (nb[:, 2] - nb[:, 0] >= 2) & \
               (nb[:, 3] - nb[:, 1] >= 2)
        b, classes = nb[keep], np.asarray(classes)[keep]
    return out, b, np.asarray(classes, dtype=int)


def photometric(image, rng: np.random.Generator, cfg: AugmentConfig, boxes_px=None):
    img = image.astype(np.float32)
    if rng.random() < cfg.hsv_p:  # colour shift per channel
        img *= rng.uniform(0.8, 1.2, size=3).astype(np.float32)
    gain = math.exp(rng.uniform(math.log(cfg.gain[0]), math.log(cfg.gain[1])))
    mean = img.mean()
    img = (img - mean) * rng.uniform(0.7, 1.3) + mean  # contrast about the mean
    img = img * gain + rng.uniform(*cfg.bias)  # brightness (dark / bright)
    img = np.clip(img, 0, 255)
    g = math.exp(rng.uniform(math.log(cfg.gamma[0]), math.log(cfg.gamma[1])))
    img = 255.0 * (img / 255.0) ** g
    if rng.random() < cfg.noise_p:
        img += rng.normal(0, rng.uniform(2, 12), size=img.shape).astype(np.float32)
    img = np.clip(img, 0, 255).astype(np.uint8)
    if rng.random() < cfg.blur_p:
        k = int(rng.choice([3, 5, 7]))
        img = cv2.GaussianBlur(img, (k, k), 0)
    if boxes_px is not None and len(boxes_px) and rng.random() < cfg.occlusion_p:
        # occluders (trees, poles, cars) over part of a box: at most ~40 % of it
        for x1, y1, x2, y2 in np.asarray(boxes_px)[rng.random(len(boxes_px)) < 0.5]:
            bw, bh = x2 - x1, y2 - y1
            ow, oh = bw * rng.uniform(0.15, 0.6), bh * rng.uniform(0.15, 0.6)
            ox, oy = x1 + rng.uniform(-0.2, 1.0) * bw - ow / 2, y1 + rng.uniform(-0.2, 1.0) * bh - oh / 2
            colour = tuple(int(v) for v in rng.integers(0, 256, size=3))
            cv2.rectangle(img, (int(ox), int(oy)), (int(ox + ow), int(oy + oh)), colour, -1)
    return img


# ---------------------------------------------------------------- CenterNet targets

GAUSS_ALPHA = 0.54  # TTFNet: sigma = alpha * size / 6


MIN_TARGET_PX = 2.0  # boxes thinner than this (input pixels) are no training target


def build_targets(boxes_px, classes, num_classes: int, out_hw: tuple[int, int], stride: int):
    """Boxes in network-input pixels -> heat (nc, h, w) with a peak of exactly 1 at each centre
    cell, reg (4, h, w) = log(w/s), log(h/s), dx, dy at centre cells, mask (h, w). Boxes under
    :data:`MIN_TARGET_PX` wide or high are skipped (invisible at this resolution)."""
    h, w = out_hw
    heat = np.zeros((num_classes, h, w), dtype=np.float32)
    reg = np.zeros((4, h, w), dtype=np.float32)
    mask = np.zeros((h, w), dtype=np.float32)
    boxes = np.asarray(boxes_px, dtype=float).reshape(-1, 4) / stride
    order = np.argsort(-(boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]))  # small boxes win
    ys_grid, xs_grid = np.arange(h)[:, None], np.arange(w)[None, :]
    for i in order:
        x1, y1, x2, y2 = boxes[i]
        bw, bh = x2 - x1, y2 - y1
        if min(bw, bh) * stride < MIN_TARGET_PX:
            continue
        cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
        ix, iy = min(int(cx), w - 1), min(int(cy), h - 1)
        sx, sy = max(GAUSS_ALPHA * bw / 6, 0.4), max(GAUSS_ALPHA * bh / 6, 0.4)
        rx, ry = int(3 * sx) + 1, int(3 * sy) + 1
        ya, yb, xa, xb = max(0, iy - ry), min(h, iy + ry + 1), max(0, ix - rx), min(w, ix + rx + 1)
        g = np.exp(-((xs_grid[:, xa:xb] - ix) ** 2 / (2 * sx * sx) + (ys_grid[ya:yb] - iy) ** 2 / (2 * sy * sy)))
        c = int(classes[i])
        np.maximum(heat[c, ya:yb, xa:xb], g.astype(np.float32), out=heat[c, ya:yb, xa:xb])
        heat[c, iy, ix] = 1.0
        reg[:, iy, ix] = (math.log(bw), math.log(bh), cx - ix, cy - iy)
        mask[iy, ix] = 1.0
    return heat, reg, mask


__all__ = ["AugmentConfig", "DatasetError", "DatasetSpec", "LabelFormatError", "Sample", "build_targets",
           "check_images", "label_path_for", "list_images", "load_data_yaml", "load_split", "parse_data_yaml",
           "photometric", "random_affine", "read_image"]
