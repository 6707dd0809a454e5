"""The real-photo training and validation sets of the sign detector (issue #22), built from
``shared/data/real_signs`` (read-only; nothing is copied into the repository) into a work folder:

    python -m shared.detector.realdata --src ../shared/data/real_signs --out /tmp/det22/real

The split is fixed, by image (:data:`SPLIT`): GTSDB 00000-00479 train, 00480-00599 val;
signboards IMG_0001-IMG_0144 train, IMG_0145-IMG_0180 val. Folders written (YOLO layout):

- ``gtsdb_val/``: the 120 val road scenes as shot (1360x800; links), every GTSDB sign ``road_sign``;
- ``gtsdb_val_tiles/``: the same cut into 640x480 tiles at native resolution (training's model choice);
- ``gtsdb_train_tiles/``: the 480 train scenes in 640x480 native tiles (tiles with a sign, and one in
  four of the others); a sign cut to under half its area by a tile edge is left out of that tile;
- ``gtsdb_train_full/``: the 480 train scenes as shot (the trainer letterboxes them: the small scale);
- ``signboards_val_street/`` and ``signboards_train_street/``: street-scale composites: a
  signboard photo, or a crop around one of its boards, shrunk so that the board is
  :data:`BOARD_WIDTH_PX` wide and pasted into a 640x480 native tile of a GTSDB scene of the same
  split (its road-sign labels kept unless the paste covers them); 2 per val photo, 4 per train photo;
- ``signboards_val/`` and ``signboards_train/``: the photos as shot (close-ups; links).

Unlabelled real signs (GTSDB's direction signs, street-name plates, shop signs; the signboard
photos' secondary boards) are not labelled here: an evaluation counts a detection of one as a
false positive, so the real precision and mAP are lower bounds (models/README.md says how many).
Deterministic for ``--seed``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import cv2
import numpy as np

from shared.detector.data import read_image
from shared.detector.labels import read_yolo_labels

NAMES = ["road_sign", "shop_sign", "ground_vehicle"]
SPLIT = {"gtsdb": {"train": (0, 479), "val": (480, 599)}, "signboards": {"train": (1, 144), "val": (145, 180)}}
TILE = (640, 480)
BOARD_WIDTH_PX = (24.0, 200.0)  # the pasted board's width in a 640x480 frame (log-uniform)
MIN_VISIBLE = 0.5


def _number(stem: str) -> int:
    return int("".join(ch for ch in stem if ch.isdigit()))


def split_files(folder: Path, which: str, split: str) -> list[Path]:
    lo, hi = SPLIT[which][split]
    return sorted(p for p in (folder / "images").iterdir() if lo <= _number(p.stem) <= hi)


def _labels(img: Path):
    c, b, _ = read_yolo_labels(img.parent.parent / "labels" / f"{img.stem}.txt", len(NAMES))
    return c, b


def _write(out: Path, name: str, img: np.ndarray, classes, boxes_px) -> None:
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out / "images" / f"{name}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 92])
    h, w = img.shape[:2]
    lines = []
    for c, (x0, y0, x1, y1) in zip(classes, boxes_px, strict=True):
        lines.append(f"{int(c)} {(x0 + x1) / 2 / w:.6f} {(y0 + y1) / 2 / h:.6f} {(x1 - x0) / w:.6f} "
                     f"{(y1 - y0) / h:.6f}\n")
    (out / "labels" / f"{name}.txt").write_text("".join(lines))


def _link(out: Path, files: list[Path]) -> None:
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    for f in files:
        for src, dst in ((f, out / "images" / f.name),
                         (f.parent.parent / "labels" / f"{f.stem}.txt", out / "labels" / f"{f.stem}.txt")):
            if dst.exists() or dst.is_symlink():
                dst.unlink()
            os.symlink(src.resolve(), dst)


def _clip(boxes, x0, y0, w, h, min_visible=MIN_VISIBLE):
    """Boxes (px) moved into a (x0, y0, w, h) window, clipped; -> (kept boxes, keep mask)."""
    b = np.asarray(boxes, float).reshape(-1, 4) - np.array([x0, y0, x0, y0], float)
    a0 = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    b[:, [0, 2]] = b[:, [0, 2]].clip(0, w)
    b[:, [1, 3]] = b[:, [1, 3]].clip(0, h)
    a1 = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    keep = a1 >= min_visible * np.maximum(a0, 1e-9)
    return b[keep], keep


def tiles_of(img: np.ndarray, classes, boxes_norm, min_overlap: int = 128):
    """Native-resolution 640x480 tiles (as :class:`TiledDetector` cuts them) with their labels."""
    from shared.detector.tiling import tile_origins

    h, w = img.shape[:2]
    px = np.asarray(boxes_norm, float).reshape(-1, 4) * np.array([w, h, w, h], float)
    for y0 in tile_origins(h, TILE[1], min_overlap):
        for x0 in tile_origins(w, TILE[0], min_overlap):
            b, keep = _clip(px, x0, y0, *TILE)
            yield x0, y0, img[y0:y0 + TILE[1], x0:x0 + TILE[0]], np.asarray(classes)[keep], b


def build_gtsdb(src: Path, out: Path, rng: np.random.Generator) -> dict:
    counts = {}
    val = split_files(src, "gtsdb", "val")
    train = split_files(src, "gtsdb", "train")
    _link(out / "gtsdb_val", val)
    _link(out / "gtsdb_train_full", train)
    for split, files in (("val", val), ("train", train)):
        n = 0
        for f in files:
            img = read_image(f)
            c, b = _labels(f)
            for x0, y0, tile, tc, tb in tiles_of(img, c, b):
                if not len(tc) and (split == "val" or rng.random() >= 0.25):
                    continue
                _write(out / f"gtsdb_{split}_tiles", f"{f.stem}_{x0}_{y0}", tile, tc, tb)
                n += 1
        counts[f"gtsdb_{split}_tiles"] = n
    counts["gtsdb_val"], counts["gtsdb_train_full"] = len(val), len(train)
    return counts


def composite(photo: np.ndarray, classes, boxes_norm, background: np.ndarray, bg_classes, bg_boxes_px,
              rng: np.random.Generator):
    """A signboard photo (or a crop around one of its boards) shrunk to street scale and pasted into
    ``background`` (a 640x480 frame) -> (image, classes, boxes px)."""
    ph, pw = photo.shape[:2]
    px = np.asarray(boxes_norm, float).reshape(-1, 4) * np.array([pw, ph, pw, ph], float)
    k = int(rng.integers(0, len(px)))
    if rng.random() < 0.5:  # a crop around one board, with some of its surroundings
        x0, y0, x1, y1 = px[k]
        bw, bh = x1 - x0, y1 - y0
        m = rng.uniform(0.05, 0.6, size=4) * np.array([bw, bh, bw, bh])
        cx0, cy0 = int(max(0, x0 - m[0])), int(max(0, y0 - m[1]))
        cx1, cy1 = int(min(pw, x1 + m[2])), int(min(ph, y1 + m[3]))
    else:
        cx0, cy0, cx1, cy1 = 0, 0, pw, ph
    crop = photo[cy0:cy1, cx0:cx1]
    cb, keep = _clip(px, cx0, cy0, cx1 - cx0, cy1 - cy0)
    cc = np.asarray(classes)[keep]
    board_w = px[k, 2] - px[k, 0]
    s = float(np.exp(rng.uniform(*np.log(BOARD_WIDTH_PX)))) / max(board_w, 1.0)
    H, W = background.shape[:2]
    s = min(s, 0.9 * W / crop.shape[1], 0.9 * H / crop.shape[0])
    nw, nh = max(2, round(crop.shape[1] * s)), max(2, round(crop.shape[0] * s))
    small = cv2.resize(crop, (nw, nh), interpolation=cv2.INTER_AREA)
    ox, oy = int(rng.integers(0, W - nw + 1)), int(rng.integers(0, H - nh + 1))
    out = background.copy()
    out[oy:oy + nh, ox:ox + nw] = small
    boxes = cb * (nw / crop.shape[1]) + np.array([ox, oy, ox, oy], float)
    # background road signs stay unless the paste covers more than 30 % of one
    bgb = np.asarray(bg_boxes_px, float).reshape(-1, 4)
    if len(bgb):
        ix = np.clip(np.minimum(bgb[:, 2], ox + nw) - np.maximum(bgb[:, 0], ox), 0, None)
        iy = np.clip(np.minimum(bgb[:, 3], oy + nh) - np.maximum(bgb[:, 1], oy), 0, None)
        area = (bgb[:, 2] - bgb[:, 0]) * (bgb[:, 3] - bgb[:, 1])
        stay = ix * iy <= 0.3 * area
        boxes = np.concatenate([boxes, bgb[stay]])
        cc = np.concatenate([cc, np.asarray(bg_classes)[stay]])
    return out, cc.astype(int), boxes


def build_signboards(src_sb: Path, src_gt: Path, out: Path, rng: np.random.Generator) -> dict:
    counts = {}
    for split, per_photo in (("val", 2), ("train", 4)):
        photos = split_files(src_sb, "signboards", split)
        _link(out / f"signboards_{split}", photos)
        scenes = split_files(src_gt, "gtsdb", split)
        n = 0
        for f in photos:
            photo = read_image(f)
            c, b = _labels(f)
            if not len(c):
                continue
            for j in range(per_photo):
                g = scenes[int(rng.integers(0, len(scenes)))]
                gimg = read_image(g)
                gc, gb = _labels(g)
                tiles = list(tiles_of(gimg, gc, gb))
                _x0, _y0, tile, tc, tb = tiles[int(rng.integers(0, len(tiles)))]
                img, cc, bb = composite(photo, c, b, np.ascontiguousarray(tile), tc, tb, rng)
                _write(out / f"signboards_{split}_street", f"{f.stem}_{j}", img, cc, bb)
                n += 1
        counts[f"signboards_{split}_street"] = n
        counts[f"signboards_{split}"] = len(photos)
    return counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m shared.detector.realdata", description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", required=True, help="shared/data/real_signs (with gtsdb/ and signboards/)")
    ap.add_argument("--out", required=True, help="work folder to write the sets into")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    src, out = Path(args.src), Path(args.out)
    counts = build_gtsdb(src / "gtsdb", out, np.random.default_rng([args.seed, 1]))
    counts.update(build_signboards(src / "signboards", src / "gtsdb", out, np.random.default_rng([args.seed, 2])))
    names = "names: [" + ", ".join(NAMES) + "]\n"
    for name in counts:
        (out / f"{name}.yaml").write_text(f"path: {out}\ntrain: {name}/images\nval: {name}/images\n"
                                          f"test: {name}/images\n{names}")
    for k, v in counts.items():
        print(f"{k}: {v} images")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
