"""The scene-database survey of a synthetic world, and the image helpers the scenario shares with it.

The survey stands the ground camera where the ground vehicle stops before each scene, from all four
approach streets and five pans (:func:`survey_viewpoints`), keeps the photos in which the scene's
signs are visible (:func:`sign_features`, from the renderer's plane ids via :func:`visible_boxes`)
and writes them with a ``scenefix-db build`` manifest (:func:`write_survey`). :mod:`sitl.scenario`
calls it for ``survey/``, :mod:`sitl.aerial_survey` for the ground half of ``survey_aerial/``;
both write their frames through :func:`write_image` (fixed encoder settings: byte-identical files)
with noise from :func:`frame_rng` (one generator per seed, stream and frame).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np

from shared.geometry.geodesy import geodetic_from_enu
from sitl.assets import SIGN_ID0, TREE_ID0, WorldAssets
from sitl.progress import track
from sitl.render import GROUND_INTRINSICS, CameraPose, RenderResult, apply_lighting, depth_to_z16
from sitl.trajectory import CAMERA_HEIGHT_M
from sitl.world import LANE_OFFSET_M, STOP_BEFORE_NODE_M, World

PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]
JPEG_PARAMS = [cv2.IMWRITE_JPEG_QUALITY, 95]
"""Colour frames are JPEG (quality 95, deterministic), depth frames 16-bit PNG (fixed settings)."""
MIN_FEATURE_PX = 150


def visible_boxes(ids: np.ndarray, lo: int, hi: int, min_px: int) -> dict[int, tuple[list[int], int]]:
    """Plane id -> ([x1, y1, x2, y2] pixel-edge box of its visible pixels, pixel count) for ids in
    [lo, hi) with at least ``min_px`` visible pixels."""
    sel = (ids >= lo) & (ids < hi)
    if not sel.any():
        return {}
    rows, cols = np.nonzero(sel)
    vals = ids[rows, cols]
    out = {}
    for v in np.unique(vals):
        m = vals == v
        cnt = int(m.sum())
        if cnt < min_px:
            continue
        r, c = rows[m], cols[m]
        out[int(v)] = ([int(c.min()), int(r.min()), int(c.max()) + 1, int(r.max()) + 1], cnt)
    return out


def write_image(path: Path, img: np.ndarray) -> bytes:
    """Encode by extension (.jpg colour, .png depth) with fixed parameters; returns the bytes."""
    if path.suffix == ".jpg":
        ok, buf = cv2.imencode(".jpg", img, JPEG_PARAMS)
    else:
        ok, buf = cv2.imencode(".png", img, PNG_PARAMS)
    if not ok:
        raise OSError(f"PNG encoding failed for {path}")
    data = buf.tobytes()
    path.write_bytes(data)
    return data


def frame_rng(seed: int, stream: int, k: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), stream, int(k)])


SURVEY_PANS_DEG = (-55.0, -30.0, 0.0, 30.0, 55.0)


def survey_viewpoints(world: World, pans_deg=SURVEY_PANS_DEG):
    """(scene, approach name, camera E/N, heading rad, pan deg) for every scene, every approach street
    and every pan in ``pans_deg``: the stop points of the ground vehicle's route, from all four
    directions."""
    out = []
    for sc in world.scenes:
        node = np.array(sc["node_en_m"], float)
        for name, d in (("N", (0.0, 1.0)), ("E", (1.0, 0.0)), ("S", (0.0, -1.0)), ("W", (-1.0, 0.0))):
            d = np.array(d)
            right = np.array([d[1], -d[0]])
            cam = node - STOP_BEFORE_NODE_M * d + LANE_OFFSET_M * right
            base = math.atan2(d[0], d[1])
            for pan in pans_deg:
                out.append((sc, name, cam, (base + math.radians(pan)) % (2 * math.pi), pan))
    return out


def sign_features(res: RenderResult, assets: WorldAssets, world: World, scene: dict, pose: CameraPose,
                  min_px: int = MIN_FEATURE_PX) -> list[dict]:
    """The scene's signs visible in ``res``, in the scene's priority order (``features`` column)."""
    boxes = visible_boxes(res.ids, SIGN_ID0, TREE_ID0, min_px)
    by_sign = {assets.id_info[pid][1]: (pid, b, cnt) for pid, (b, cnt) in boxes.items()}
    feats = []
    for sid in scene["sign_ids"]:
        if sid not in by_sign:
            continue
        s = world.sign_by_id(sid)
        _pid, b, cnt = by_sign[sid]
        lat, lon, alt = geodetic_from_enu(np.array(s["centre_enu_m"]), world.origin)
        rng = float(np.linalg.norm(np.array(s["centre_enu_m"]) - pose.position_enu_m))
        feats.append({"box": b, "sign_id": sid, "class": s["kind"], "priority": s["priority"],
                      "lat_deg": round(float(lat), 9), "lon_deg": round(float(lon), 9), "alt_m": round(float(alt), 3),
                      "width_m": s["width_m"], "height_m": s["height_m"], "range_m": round(rng, 3),
                      "visible_px": cnt})
    return feats


MANIFEST_COLUMNS = ("image", "lat_deg", "lon_deg", "heading_deg", "scene_id", "features")


DEPTH_MANIFEST_COLUMNS = ("depth", "fx_px", "fy_px", "cx_px", "cy_px", "depth_scale_m")


def write_survey(folder: Path, world: World, assets: WorldAssets, pans_deg=SURVEY_PANS_DEG,
                 progress: bool = False, depth: bool = False, scene_ids=None) -> int:
    """Render the scene-database survey into ``folder/photos`` and write ``folder/manifest.csv``.

    ``features`` (JSON, one list per photo, the scene's visible signs in priority order): objects
    ``{"box": [x1, y1, x2, y2], "sign_id", "class", "priority", "lat_deg", "lon_deg", "alt_m",
    "width_m", "height_m", "range_m", "visible_px"}``; ``box`` is in pixels, pixel-edge coordinates
    (the sign covers columns x1 <= u < x2 and rows y1 <= v < y2), lat/lon/alt are the sign centre's
    WGS84 position (alt AMSL). Photos where none of the scene's signs is visible are not written.
    The survey is always rendered in daylight (the database is built once, in good light), whatever
    the scenario's preset; trees of the ``occluded`` preset are in it.

    ``depth``: also the survey camera's noisy 16-bit depth (mm, the D435 model of the frames),
    ``photos/<stem>_depth.png``, in the manifest's ``depth`` column with the camera's intrinsics
    (``fx_px, fy_px, cx_px, cy_px, depth_scale_m``): the database sizes the signs by Eq. 9.
    ``scene_ids``: only these scenes (None = all).
    """
    rows = []
    views = survey_viewpoints(world, pans_deg)
    for i, (sc, name, cam, heading, pan) in enumerate(track(views, "scenario render: survey", "views", progress)):
        if scene_ids is not None and sc["scene_id"] not in scene_ids:
            continue
        pose = CameraPose(np.array([cam[0], cam[1], CAMERA_HEIGHT_M]), heading, 0.0, 0.0)
        res = assets.ground_renderer.render(pose, GROUND_INTRINSICS)
        feats = sign_features(res, assets, world, sc, pose)
        if not feats:
            continue
        colour = apply_lighting(res.colour_bgr, "light", frame_rng(world.seed, 3, i))
        fname = f"photos/{sc['scene_id']}_{name}_{int(pan) + 90:03d}.jpg"
        write_image(folder / fname, colour)
        lat, lon, _ = geodetic_from_enu(pose.position_enu_m, world.origin)
        rows.append([fname, f"{float(lat):.9f}", f"{float(lon):.9f}", f"{math.degrees(heading) % 360.0:.3f}",
                     sc["scene_id"], json.dumps(feats, separators=(",", ":"))])
        if depth:
            dname = fname[:-4] + "_depth.png"
            write_image(folder / dname, depth_to_z16(res.depth_m, frame_rng(world.seed, 4, i)))
            g = GROUND_INTRINSICS
            rows[-1] += [dname, f"{g.fx_px:g}", f"{g.fy_px:g}", f"{g.cx_px:g}", f"{g.cy_px:g}", "0.001"]
    with open(folder / "manifest.csv", "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(MANIFEST_COLUMNS + (DEPTH_MANIFEST_COLUMNS if depth else ()))
        w.writerows(rows)
    return len(rows)
