"""A tiny synthetic YOLO dataset generator (cv2): sign-like objects on cluttered random
backgrounds. Dataset-generic (any class list; a class's look is picked from its name: ``*sign``
with ``road`` -> round/triangular/square road signs, other ``*sign`` -> wide lettered panels,
``*vehicle`` / ``car`` -> cars, anything else -> textured patches). Used by the tests and as a
stand-in when no simulator data is available; it is not the simulator.

Test data, not product: it lives in ``sitl`` (it was ``shared.detector.synthetic``), and no product
module (``shared``, ``ground``, ``companion``) may import it (``tests/test_architecture.py``)."""

from __future__ import annotations

import string
from pathlib import Path

import cv2
import numpy as np

DEFAULT_CLASSES = ("road_sign", "shop_sign", "ground_vehicle")


def _colour(rng) -> tuple[int, int, int]:
    return tuple(int(v) for v in rng.integers(0, 256, size=3))


def _background(rng, w, h) -> np.ndarray:
    base = np.zeros((h, w, 3), np.float32)
    c0, c1 = rng.uniform(40, 220, 3), rng.uniform(40, 220, 3)
    t = np.linspace(0, 1, h, dtype=np.float32)[:, None, None]
    base[:] = c0 * (1 - t) + c1 * t
    small = rng.normal(0, rng.uniform(5, 30), size=(max(2, h // 16), max(2, w // 16), 3)).astype(np.float32)
    base += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    img = np.clip(base, 0, 255).astype(np.uint8)
    for _ in range(int(rng.integers(3, 12))):  # facades, windows, poles: unlabeled clutter
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        bw, bh = int(rng.integers(4, w // 3)), int(rng.integers(4, h // 3))
        cv2.rectangle(img, (x, y), (x + bw, y + bh), _colour(rng), -1 if rng.random() < 0.7 else 2)
    for _ in range(int(rng.integers(0, 4))):
        p1 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        p2 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.line(img, p1, p2, _colour(rng), int(rng.integers(1, 4)))
    return img


def _text(rng, n) -> str:
    return "".join(rng.choice(list(string.ascii_uppercase + "  "), size=n))


def _draw(img, kind: str, x1, y1, x2, y2, rng) -> None:
    w, h = x2 - x1, y2 - y1
    if kind == "road":
        fg, bg = _colour(rng), ((255, 255, 255) if rng.random() < 0.5 else (30, 30, 200))
        shape = rng.integers(0, 3)
        cx, cy = (x1 + x2) // 2, (y1 + y2) // 2
        if shape == 0:
            cv2.ellipse(img, (cx, cy), (w // 2, h // 2), 0, 0, 360, bg, -1)
            cv2.ellipse(img, (cx, cy), (w // 2, h // 2), 0, 0, 360, (0, 0, 220), max(1, w // 8))
        elif shape == 1:
            pts = np.array([[cx, y1], [x2, y2], [x1, y2]], np.int32)
            cv2.fillPoly(img, [pts], bg)
            cv2.polylines(img, [pts], True, (0, 0, 220), max(1, w // 10))
        else:
            cv2.rectangle(img, (x1, y1), (x2, y2), (200, 90, 20), -1)
            cv2.rectangle(img, (x1 + 2, y1 + 2), (x2 - 2, y2 - 2), (255, 255, 255), max(1, w // 14))
        cv2.putText(img, _text(rng, 1), (cx - w // 5, cy + h // 6), cv2.FONT_HERSHEY_SIMPLEX, max(0.3, w / 60), fg,
                    max(1, w // 20))
    elif kind == "shop":
        bg = _colour(rng)
        fg = tuple(255 - v for v in bg)
        cv2.rectangle(img, (x1, y1), (x2, y2), bg, -1)
        cv2.rectangle(img, (x1, y1), (x2, y2), fg, max(1, h // 10))
        scale = max(0.3, h / 40)
        cv2.putText(img, _text(rng, max(2, int(w / h * 1.5))), (x1 + max(2, w // 20), y1 + int(h * 0.7)),
                    cv2.FONT_HERSHEY_SIMPLEX, scale, fg, max(1, h // 12))
    elif kind == "vehicle":
        body = _colour(rng)
        cv2.rectangle(img, (x1, y1 + h // 4), (x2, y2 - h // 6), body, -1)
        cv2.rectangle(img, (x1 + w // 5, y1), (x2 - w // 5, y1 + h // 3), body, -1)
        cv2.rectangle(img, (x1 + w // 4, y1 + h // 12), (x2 - w // 4, y1 + h // 3), (60, 40, 30), -1)
        r = max(1, h // 6)
        for wx in (x1 + w // 5, x2 - w // 5):
            cv2.circle(img, (wx, y2 - r), r, (20, 20, 20), -1)
    else:
        patch = rng.integers(0, 256, size=(max(2, h // 4), max(2, w // 4), 3)).astype(np.uint8)
        img[y1:y2, x1:x2] = cv2.resize(patch, (w, h), interpolation=cv2.INTER_NEAREST)


def _kind(name: str) -> str:
    n = name.lower()
    if "vehicle" in n or "car" in n:
        return "vehicle"
    if "road" in n:
        return "road"
    if "sign" in n or "shop" in n:
        return "shop"
    return "patch"


def render_image(rng: np.random.Generator, size_wh=(160, 120), classes=DEFAULT_CLASSES, max_objects: int = 4,
                 min_px: int = 12, background_p: float = 0.1):
    """One image and its labels [(cls, cx, cy, w, h) normalised]."""
    w, h = size_wh
    img = _background(rng, w, h)
    labels, placed = [], []
    n = 0 if rng.random() < background_p else int(rng.integers(1, max_objects + 1))
    for _ in range(n * 5):
        if len(labels) >= n:
            break
        c = int(rng.integers(0, len(classes)))
        kind = _kind(classes[c])
        size = rng.uniform(min_px, min(w, h) * 0.45)
        aspect = {"road": rng.uniform(0.85, 1.15), "shop": rng.uniform(2.0, 4.5),
                  "vehicle": rng.uniform(1.6, 2.2)}.get(kind, rng.uniform(0.5, 2))
        bh = int(size if aspect < 1.5 else size / aspect * 1.6)
        bh = max(min_px // 2 if kind == "shop" else min_px, bh)
        bw = int(min(w - 2, bh * aspect))
        if bw < 4 or bh >= h - 2:
            continue
        x1, y1 = int(rng.integers(0, w - bw)), int(rng.integers(0, h - bh))
        box = np.array([x1, y1, x1 + bw, y1 + bh])
        if any(_iou(box, p) > 0.05 for p in placed):
            continue
        _draw(img, kind, x1, y1, x1 + bw, y1 + bh, rng)
        placed.append(box)
        labels.append((c, (x1 + bw / 2) / w, (y1 + bh / 2) / h, bw / w, bh / h))
    if rng.random() < 0.3:
        img = cv2.GaussianBlur(img, (3, 3), 0)
    return img, labels


def _iou(a, b) -> float:
    iw = max(0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def write_dataset(root, n_train: int = 40, n_val: int = 16, size_wh=(160, 120), seed: int = 0,
                  classes=DEFAULT_CLASSES, **render_kw) -> Path:
    """Write ``root/data.yaml``, ``root/images/{train,val}/*.png`` and ``root/labels/...``."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    for split, n in (("train", n_train), ("val", n_val)):
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        (root / "labels" / split).mkdir(parents=True, exist_ok=True)
        for i in range(n):
            img, labels = render_image(rng, size_wh, classes, **render_kw)
            cv2.imwrite(str(root / "images" / split / f"{i:05d}.png"), img)
            (root / "labels" / split / f"{i:05d}.txt").write_text(
                "".join(f"{c} {cx:.6f} {cy:.6f} {bw:.6f} {bh:.6f}\n" for c, cx, cy, bw, bh in labels))
    names = "\n".join(f"  {i}: {n}" for i, n in enumerate(classes))
    (root / "data.yaml").write_text(f"path: .\ntrain: images/train\nval: images/val\nnames:\n{names}\n")
    return root / "data.yaml"
