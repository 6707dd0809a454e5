"""The aerial (UAV) survey of the simulator's scenes: photos of each scene's signs from the UAV
camera at a given height, for an aerial scene database (``scenefix-db build --aerial --sizes-from
GROUND.sqlite``) that the companion's aerial ranging (Eq. 9-10) recognises UAV frames against.

Viewpoints: for every sign of every scene, the UAV camera at ``altitude_m`` above the street,
looking at the sign's centre from its front, at each depression angle of ``depressions_deg`` and
each azimuth of ``offsets_deg`` off the sign's normal (the geometry a UAV following the ground
vehicle sees signs from; a vertical sign is only usable from its front, and from less than about
70 deg of depression: from higher it is an edge-on sliver, see ``benchmarks/aerial_ranging.py``).

``survey_aerial/manifest.csv`` has the ground survey's columns (``image, lat_deg, lon_deg,
heading_deg, scene_id, features``; lat/lon = the scene's node, heading = the camera's) and each
feature object: ``box`` (visible pixels, pixel-edge), ``sign_id``, ``class``, ``priority``,
``lat_deg, lon_deg, alt_m`` (sign centre), ``corners_px`` (the sign's outline in the photo, TL, TR,
BR, BL from the front: the survey camera's pose and the sign's surveyed corners) and
``visible_px``. Sizes and normals are not in it: the aerial database takes them from the ground
database by ``sign_id`` (``--sizes-from``), as a real aerial survey would.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from shared.geometry.camera import CameraIntrinsics, pixel_from_ned_point, yaw_pitch_from_ned
from shared.geometry.geodesy import geodetic_from_enu, ned_from_enu
from shared.scenedb.build import build_from_manifest
from sitl.assets import SIGN_ID0, TREE_ID0, WorldAssets
from sitl.progress import track
from sitl.render import CameraPose, apply_lighting
from sitl.survey import MANIFEST_COLUMNS, frame_rng, visible_boxes, write_image, write_survey
from sitl.world import World

AERIAL_DEPRESSIONS_DEG = (45.0, 60.0)
AERIAL_OFFSETS_DEG = (-35.0, 0.0, 35.0)
MIN_AERIAL_FEATURE_PX = 300


def aerial_viewpoints(world: World, altitude_m: float, depressions_deg=AERIAL_DEPRESSIONS_DEG,
                      offsets_deg=AERIAL_OFFSETS_DEG, scene_ids=None) -> list[tuple[dict, dict, CameraPose, str]]:
    """(scene, sign, camera pose, name) of every aerial survey photo."""
    if not (math.isfinite(altitude_m) and altitude_m > 0):
        raise ValueError(f"altitude_m must be > 0, got {altitude_m!r}")
    out = []
    for sc in world.scenes:
        if scene_ids is not None and sc["scene_id"] not in scene_ids:
            continue
        for sid in sc["sign_ids"]:
            s = world.sign_by_id(sid)
            c = np.array(s["centre_enu_m"], float)
            n = np.array(s["normal_enu"], float)
            dz = altitude_m - c[2]
            if dz <= 0:
                continue
            for dep in depressions_deg:
                dh = dz / math.tan(math.radians(dep))
                for off in offsets_deg:
                    a = math.radians(off)
                    d = np.array([n[0] * math.cos(a) - n[1] * math.sin(a), n[0] * math.sin(a) + n[1] * math.cos(a)])
                    cam = np.array([c[0] + d[0] * dh, c[1] + d[1] * dh, altitude_m])
                    yaw, pitch = yaw_pitch_from_ned(ned_from_enu(c - cam))
                    out.append((sc, s, CameraPose(cam, float(yaw), float(pitch), 0.0),
                                f"{sc['scene_id']}_{sid}_d{int(dep):02d}_o{int(off) + 90:03d}"))
    return out


def write_aerial_survey(folder: Path, world: World, assets: WorldAssets, altitude_m: float,
                        intrinsics: CameraIntrinsics, depressions_deg=AERIAL_DEPRESSIONS_DEG,
                        offsets_deg=AERIAL_OFFSETS_DEG, scene_ids=None, min_px: int = MIN_AERIAL_FEATURE_PX,
                        progress: bool = False) -> int:
    """Render the aerial survey into ``folder/photos`` and write ``folder/manifest.csv``; returns
    the number of photos (views where none of the scene's signs shows ``min_px`` pixels are not
    written). Daylight, deterministic."""
    folder = Path(folder)
    (folder / "photos").mkdir(parents=True, exist_ok=True)
    rows = []
    views = aerial_viewpoints(world, altitude_m, depressions_deg, offsets_deg, scene_ids)
    for i, (sc, _sign, pose, name) in enumerate(track(views, "scenario render: aerial survey", "views", progress)):
        res = assets.uav_renderer.render(pose, intrinsics, want_depth=False)
        boxes = visible_boxes(res.ids, SIGN_ID0, TREE_ID0, min_px)
        by_sign = {assets.id_info[pid][1]: (b, cnt) for pid, (b, cnt) in boxes.items()}
        feats = []
        for sid in sc["sign_ids"]:
            if sid not in by_sign:
                continue
            s = world.sign_by_id(sid)
            b, cnt = by_sign[sid]
            uv, ok = pixel_from_ned_point(ned_from_enu(np.array(s["corners_enu_m"], float)),
                                          ned_from_enu(pose.position_enu_m), intrinsics, pose.yaw_rad,
                                          pose.pitch_rad, pose.roll_rad)
            if not bool(np.all(ok)):
                continue
            lat, lon, alt = geodetic_from_enu(np.array(s["centre_enu_m"], float), world.origin)
            feats.append({"box": b, "sign_id": sid, "class": s["kind"], "priority": s["priority"],
                          "lat_deg": round(float(lat), 9), "lon_deg": round(float(lon), 9),
                          "alt_m": round(float(alt), 3), "corners_px": np.round(uv, 2).tolist(),
                          "visible_px": cnt})
        if not feats:
            continue
        colour = apply_lighting(res.colour_bgr, "light", frame_rng(world.seed, 5, i))
        fname = f"photos/{name}.jpg"
        write_image(folder / fname, colour)
        lat, lon, _ = geodetic_from_enu(np.array([*sc["node_en_m"], 0.0]), world.origin)
        rows.append([fname, f"{float(lat):.9f}", f"{float(lon):.9f}", f"{math.degrees(pose.yaw_rad) % 360.0:.3f}",
                     sc["scene_id"], json.dumps(feats, separators=(",", ":"))])
    with open(folder / "manifest.csv", "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(MANIFEST_COLUMNS)
        w.writerows(rows)
    return len(rows)


def scenes_near(world: World, points_en_m, radius_m: float) -> list[str]:
    """Ids of the scenes whose node lies within ``radius_m`` of any of ``points_en_m`` (N x 2)."""
    pts = np.asarray(points_en_m, float).reshape(-1, 2)
    out = []
    for sc in world.scenes:
        d = np.hypot(pts[:, 0] - sc["node_en_m"][0], pts[:, 1] - sc["node_en_m"][1])
        if d.size and float(d.min()) <= radius_m:
            out.append(sc["scene_id"])
    return out


def build_survey_databases(world: World, assets: WorldAssets, folder: Path, altitude_m: float,
                           intrinsics: CameraIntrinsics, scene_ids=None, progress: bool = False) -> tuple[Path, Path]:
    """The ground survey with depth (``folder/survey``: sizes by Eq. 9) -> ``folder/ground.sqlite``,
    then the aerial survey at ``altitude_m`` (``folder/survey_aerial``) ->
    ``folder/aerial.sqlite`` with the ground database's ids, coordinates, sizes and normals: what
    ``scenefix-sitl scenario --survey-depth --aerial-survey-altitude-m H`` + two ``scenefix-db build``
    do, in one call (benchmarks, tests)."""
    folder = Path(folder)
    (folder / "survey" / "photos").mkdir(parents=True, exist_ok=True)
    write_survey(folder / "survey", world, assets, depth=True, scene_ids=scene_ids, progress=progress)
    write_aerial_survey(folder / "survey_aerial", world, assets, altitude_m, intrinsics, scene_ids=scene_ids,
                        progress=progress)
    ground, aerial = folder / "ground.sqlite", folder / "aerial.sqlite"
    build_from_manifest(folder / "survey" / "manifest.csv", ground, progress=progress)
    build_from_manifest(folder / "survey_aerial" / "manifest.csv", aerial, progress=progress, sizes_from=ground,
                        view="aerial")
    return ground, aerial
