"""Labelled still frames of the simulator's world for detector training, from the ground camera at
the approaches of every scene: 3 distances before each of the 4 approach stops of all 9 inner
intersections, 5 pans. A driven scenario passes about one road sign a minute (road signs face one
approach street only), so its frames hold few distinct road signs; these views see every road sign
of a world from the street it faces. Labels by the simulator's own rule (``sitl.scenario.yolo_lines``).

    python -m sitl.simviews --out DIR --seed N [--preset street|occluded|dark] [--pans DEG,DEG,...]
                            [--distances M,M,...]

writes ``DIR/images/train/*.jpg``, ``DIR/labels/train/*.txt`` and ``DIR/data.yaml``: every view that
shows a road sign, and a seeded ``--other-fraction`` of the views that show only shop signs.
Deterministic for its arguments.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import cv2
import numpy as np

DISTANCES_M = (12.0, 20.0, 28.0)  # camera before the intersection centre (the route stops at 18 m)
PANS_DEG = (-40.0, -20.0, 0.0, 20.0, 40.0)
JPEG_QUALITY = 95


def write_views(out, seed: int, preset: str = "street", other_fraction: float = 0.15,
                max_scenes: int | None = None, pans_deg=PANS_DEG, distances_m=DISTANCES_M) -> dict:
    """Render and write the views of world ``seed`` (of its first ``max_scenes`` scenes; default all)
    at the camera pans ``pans_deg`` (whole degrees, default ``PANS_DEG``) and distances before the
    intersection centre ``distances_m`` (whole metres, default ``DISTANCES_M``; the file names carry
    both); returns counts (views, images, labels per class)."""
    from sitl.assets import WorldAssets
    from sitl.render import GROUND_INTRINSICS, CameraPose, apply_lighting
    from sitl.scenario import LABEL_CLASSES, yolo_lines
    from sitl.trajectory import CAMERA_HEIGHT_M
    from sitl.world import LANE_OFFSET_M, generate_world

    out = Path(out)
    if not pans_deg or any(float(p) != int(p) or abs(p) > 90 for p in pans_deg):
        raise ValueError(f"pans_deg {pans_deg}: whole degrees in [-90, 90] expected")
    if not distances_m or any(float(d) != int(d) or not 1 <= d <= 200 for d in distances_m):
        raise ValueError(f"distances_m {distances_m}: whole metres in [1, 200] expected")
    for sub in ("images/train", "labels/train"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    world = generate_world(seed, preset)
    assets = WorldAssets(world)
    lighting = "dark" if preset == "dark" else "light"
    rng = np.random.default_rng([int(seed), 77])
    counts = {"views": 0, "images": 0, **{n: 0 for n in LABEL_CLASSES}}
    for sc in world.scenes[:max_scenes]:
        node = np.array(sc["node_en_m"], float)
        for name, d in (("N", (0.0, 1.0)), ("E", (1.0, 0.0)), ("S", (0.0, -1.0)), ("W", (-1.0, 0.0))):
            d = np.array(d)
            right = np.array([d[1], -d[0]])
            base = math.atan2(d[0], d[1])
            for dist in distances_m:
                cam = node - dist * d + LANE_OFFSET_M * right
                for pan in pans_deg:
                    counts["views"] += 1
                    keep_other = rng.random() < other_fraction  # drawn for every view: deterministic
                    pose = CameraPose(np.array([cam[0], cam[1], CAMERA_HEIGHT_M]),
                                      (base + math.radians(pan)) % (2 * math.pi), 0.0, 0.0)
                    res = assets.ground_renderer.render(pose, GROUND_INTRINSICS)
                    lines = yolo_lines(res, assets, False)
                    classes = {int(line.split()[0]) for line in lines}
                    if not (0 in classes or (lines and keep_other)):
                        continue
                    colour = apply_lighting(res.colour_bgr, lighting,
                                            np.random.default_rng([int(seed), 78, counts["views"]]))
                    stem = f"view_s{seed}_{preset}_{sc['scene_id']}_{name}_{int(dist)}_{int(pan) + 90:03d}"
                    ok, buf = cv2.imencode(".jpg", colour, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                    if not ok:
                        raise OSError(f"JPEG encoding failed for {stem}")
                    (out / "images/train" / f"{stem}.jpg").write_bytes(buf.tobytes())
                    (out / "labels/train" / f"{stem}.txt").write_text("".join(line + "\n" for line in lines))
                    counts["images"] += 1
                    for line in lines:
                        counts[LABEL_CLASSES[int(line.split()[0])]] += 1
    (out / "data.yaml").write_text("# scenefix simulator views (sitl.simviews)\npath: .\n"
                                   "train: images/train\nnames:\n"
                                   + "".join(f"  {i}: {n}\n" for i, n in enumerate(LABEL_CLASSES)))
    return counts


def _whole_numbers(ap, flag: str, text, default, lo: int, hi: int, unit: str) -> tuple:
    """``text`` ("a,b,...") as whole numbers in [lo, hi]; ``default`` when the flag was not given."""
    if text is None:
        return default
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        ap.error(f"{flag} {text!r}: expected comma-separated whole {unit}")
    if any(not lo <= v <= hi for v in values):
        ap.error(f"{flag}: each value must lie in [{lo}, {hi}] {unit}")
    return values


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl.simviews", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, metavar="DIR", help="the output folder (created)")
    ap.add_argument("--seed", type=int, required=True, help="world seed (as scenefix-sitl scenario --seed)")
    ap.add_argument("--preset", choices=("street", "occluded", "dark"), default="street")
    ap.add_argument("--other-fraction", type=float, default=0.15,
                    help="share of the views without a road sign that are kept (default 0.15)")
    ap.add_argument("--pans", default=None, metavar="DEG,DEG,...",
                    help="camera pans from the approach street, whole degrees (default "
                         + ",".join(f"{p:g}" for p in PANS_DEG) + ")")
    ap.add_argument("--distances", default=None, metavar="M,M,...",
                    help="camera distances before the intersection centre, whole metres (default "
                         + ",".join(f"{d:g}" for d in DISTANCES_M) + "; the route stops at 18 m)")
    args = ap.parse_args(argv)
    pans = _whole_numbers(ap, "--pans", args.pans, PANS_DEG, -90, 90, "degrees")
    dists = _whole_numbers(ap, "--distances", args.distances, DISTANCES_M, 1, 200, "metres")
    if not 0.0 <= args.other_fraction <= 1.0:
        ap.error("--other-fraction must lie in [0, 1]")
    c = write_views(args.out, args.seed, args.preset, args.other_fraction, pans_deg=pans, distances_m=dists)
    print(f"{args.out}: {c['images']} of {c['views']} views written; labels "
          + ", ".join(f"{k} {v}" for k, v in c.items() if k not in ("views", "images")))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
