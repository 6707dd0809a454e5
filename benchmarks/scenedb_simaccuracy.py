"""Scene recognition accuracy on simulator imagery (issue 4): the survey as the database,
held-out views as queries, with and without detector boxes.

    python -m benchmarks.scenedb_simaccuracy [--quick] [--scenario DIR ...] [--seeds 3 4]

Protocol (also used by ``tests/test_scenedb_simaccuracy.py``):

* Database: the full scene-database survey of a world (``sitl.survey.write_survey``: every scene,
  4 approach stop points, pans -55..55 deg), built with the production ``build_database``.
* Queries, never in the database:
  - ``jitter``: one view per survey viewpoint, moved 0-4 m back along the approach street and
    +-1 m across it, panned by a further +-15 deg, with fresh sensor noise;
  - ``ground``: the recorded ground-camera frames of a scenario folder (``frames/ground``).
* Truth per query from the renderer's plane ids at the query pose: every sign's visible pixels
  and box. A query is *eligible* when a distinctive (not a chain-store) sign is visible with a
  box of at least ``MIN_SIDE_PX`` x ``MIN_SIDE_PX`` px and ``MIN_VISIBLE_PX`` visible pixels and
  the database has that sign in one of its photos. A fix is *correct* when its scene has a sign
  visible in the query (>= 60 px, any size), *wrong* otherwise.
* Reported: correct / eligible (recall), correct / fixes over every query (precision), the wrong
  fixes, and fixes on non-eligible queries (correct or not).
* Query paths: ``none`` (whole frame, no boxes), ``truth`` (the renderer's boxes of every visible
  sign, any scene's, as a perfect detector would give), ``detector`` (the shipped detector's
  boxes, ``shared.detector.load_detector()``, taken as the ground process takes them:
  ``ground.scene_fix.sign_boxes`` with its default confidence floor; a frame where it finds nothing
  is matched whole, as the ground process does) and ``detector_fb`` (the same, and a frame whose boxes give no fix is
  matched whole too: ``RecogniserConfig.box_fallback_whole_frame``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_enu
from shared.scenedb.build import FeatureSpec, PhotoSpec, build_database
from shared.scenedb.recognise import Recogniser, RecogniserConfig

MIN_SIDE_PX = 12
MIN_VISIBLE_PX = 200
VISIBLE_PX = 60
COVER_ANGLE_DEG = 30.0
COVER_RANGE_RATIO = 2.0


@dataclass
class SignView:
    sign_id: str
    scene_id: str
    chain: bool
    box_px: tuple[int, int, int, int]
    visible_px: int

    @property
    def usable(self) -> bool:
        x0, y0, x1, y1 = self.box_px
        return (
            not self.chain
            and x1 - x0 >= MIN_SIDE_PX
            and y1 - y0 >= MIN_SIDE_PX
            and self.visible_px >= MIN_VISIBLE_PX
        )


@dataclass
class SimQuery:
    name: str
    image_bgr: np.ndarray
    signs: list[SignView]
    lat_deg: float
    lon_deg: float
    eligible: bool = False
    """A usable distinctive sign (size rule) that the database also has."""
    covered: bool = False
    """Eligible, and the survey saw that sign from within COVER_ANGLE_DEG of this bearing and at a
    range within a factor COVER_RANGE_RATIO (a view SIFT can be asked to match)."""

    @property
    def visible_scenes(self) -> set[str]:
        return {s.scene_id for s in self.signs if s.scene_id}


@dataclass
class SimSurvey:
    world: object
    assets: object
    specs: list[PhotoSpec]
    db_sign_ids: set[str]
    sign_views_en: dict = field(default_factory=dict)
    """sign_id -> list of survey camera positions (E, N) that saw it."""


def _sitl():
    # sitl sits above shared; imported lazily so the module loads without it for --help.
    from sitl import assets, render, world
    from sitl import survey as survey_m

    return assets, render, survey_m, world


def world_from_scenario(folder: str | Path):
    """Regenerate the World of a scenario folder (deterministic from seed, preset and origin)
    and check it against its world.json."""
    _, _, _, world_mod = _sitl()
    wj = json.loads((Path(folder) / "world.json").read_text())
    o = wj["origin"]
    w = world_mod.generate_world(int(wj["seed"]), wj["preset"], GeodeticOrigin(o["lat_deg"], o["lon_deg"], o["alt_m"]))
    if [s["sign_id"] for s in w.signs] != [s["sign_id"] for s in wj["signs"]]:
        raise RuntimeError(f"{folder}: regenerated world differs from world.json")
    return w


def sign_views(res, assets, world) -> list[SignView]:
    """Every sign visible (>= VISIBLE_PX pixels) in a render, from its plane ids."""
    assets_m, _, survey_m, _ = _sitl()
    out = []
    for pid, (box, cnt) in survey_m.visible_boxes(res.ids, assets_m.SIGN_ID0, assets_m.TREE_ID0, VISIBLE_PX).items():
        _kind, sid = assets.id_info[pid]
        s = world.sign_by_id(sid)
        out.append(SignView(sid, s.get("scene_id") or "", bool(s["chain"]), tuple(box), cnt))
    return out


def survey(world, progress: bool = False) -> SimSurvey:
    """Render the survey of ``world`` in memory (same viewpoints and truth as ``write_survey``)."""
    assets_m, render, survey_m, _ = _sitl()
    assets = assets_m.WorldAssets(world)
    specs = []
    seen: set[str] = set()
    views: dict[str, list] = {}
    for i, (sc, name, cam, heading, pan) in enumerate(survey_m.survey_viewpoints(world)):
        pose = render.CameraPose(np.array([cam[0], cam[1], survey_m.CAMERA_HEIGHT_M]), heading, 0.0, 0.0)
        res = assets.ground_renderer.render(pose, render.GROUND_INTRINSICS)
        feats = survey_m.sign_features(res, assets, world, sc, pose)
        if not feats:
            continue
        colour = render.apply_lighting(res.colour_bgr, "light", survey_m.frame_rng(world.seed, 3, i))
        ok, buf = cv2.imencode(".jpg", colour, [cv2.IMWRITE_JPEG_QUALITY, 95])
        colour = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        lat, lon, _ = geodetic_from_enu(pose.position_enu_m, world.origin)
        seen.update(f["sign_id"] for f in feats)
        for f in feats:
            views.setdefault(f["sign_id"], []).append(np.asarray(cam, float)[:2])
        specs.append(
            PhotoSpec(
                colour,
                sc["scene_id"],
                float(lat),
                float(lon),
                math.degrees(heading) % 360.0,
                tuple(FeatureSpec(tuple(float(v) for v in f["box"]), f["lat_deg"], f["lon_deg"]) for f in feats),
                name=f"{sc['scene_id']}_{name}_{int(pan) + 90:03d}",
            )
        )
    return SimSurvey(world, assets, specs, seen, views)


def _covered(sv: SimSurvey, sign_id: str, cam_en) -> bool:
    centre = np.asarray(sv.world.sign_by_id(sign_id)["centre_enu_m"], float)[:2]
    q = np.asarray(cam_en, float)[:2] - centre
    rq = float(np.linalg.norm(q))
    for v in sv.sign_views_en.get(sign_id, ()):
        d = v - centre
        r = float(np.linalg.norm(d))
        cos = float(q @ d) / max(rq * r, 1e-9)
        ratio = rq / max(r, 1e-9)
        if cos >= math.cos(math.radians(COVER_ANGLE_DEG)) and 1 / COVER_RANGE_RATIO <= ratio <= COVER_RANGE_RATIO:
            return True
    return False


def _query(sv: SimSurvey, name: str, colour: np.ndarray, res, position_enu_m) -> SimQuery:
    signs = sign_views(res, sv.assets, sv.world)
    lat, lon, _ = geodetic_from_enu(np.asarray(position_enu_m, float), sv.world.origin)
    q = SimQuery(name, colour, signs, float(lat), float(lon))
    q.eligible = any(s.usable and s.sign_id in sv.db_sign_ids for s in signs)
    q.covered = any(s.usable and _covered(sv, s.sign_id, position_enu_m) for s in signs)
    return q


def jitter_queries(sv: SimSurvey, seed: int = 1, lighting: str = "light") -> list[SimQuery]:
    """One held-out view per survey viewpoint (see the module docstring)."""
    _, render, survey_m, _ = _sitl()
    rng = np.random.default_rng([sv.world.seed, seed])
    out = []
    for sc, name, cam, heading, pan in survey_m.survey_viewpoints(sv.world):
        d = np.array({"N": (0.0, 1.0), "E": (1.0, 0.0), "S": (0.0, -1.0), "W": (-1.0, 0.0)}[name])
        right = np.array([d[1], -d[0]])
        pos = np.asarray(cam, float) - rng.uniform(0.0, 4.0) * d + rng.uniform(-1.0, 1.0) * right
        yaw = heading + math.radians(rng.uniform(-15.0, 15.0))
        pose = render.CameraPose(np.array([pos[0], pos[1], survey_m.CAMERA_HEIGHT_M]), yaw, 0.0, 0.0)
        res = sv.assets.ground_renderer.render(pose, render.GROUND_INTRINSICS)
        colour = render.apply_lighting(res.colour_bgr, lighting, rng)
        ok, buf = cv2.imencode(".jpg", colour, [cv2.IMWRITE_JPEG_QUALITY, 95])
        name_q = f"{sc['scene_id']}_{name}_{int(pan) + 90:03d}j"
        out.append(_query(sv, name_q, cv2.imdecode(buf, cv2.IMREAD_COLOR), res, pose.position_enu_m))
    return out


def ground_queries(sv: SimSurvey, folder: str | Path, every: int = 1) -> list[SimQuery]:
    """The recorded ground frames of a scenario folder, with truth re-rendered at their poses."""
    _, render, _, _ = _sitl()
    folder = Path(folder) / "frames" / "ground"
    rows = list(csv.DictReader(open(folder / "index.csv")))[::every]
    out = []
    for r in rows:
        pos = np.array([float(r["cam_e_m"]), float(r["cam_n_m"]), float(r["cam_u_m"])])
        pose = render.CameraPose(pos, float(r["cam_yaw_rad"]), float(r["cam_pitch_rad"]), float(r["cam_roll_rad"]))
        res = sv.assets.ground_renderer.render(pose, render.GROUND_INTRINSICS)
        colour = cv2.imread(str(folder / f"color_{r['frame']}.jpg"), cv2.IMREAD_COLOR)
        out.append(_query(sv, f"ground_{r['frame']}", colour, res, pos))
    return out


@dataclass
class Tally:
    queries: int = 0
    eligible: int = 0
    correct_eligible: int = 0
    covered: int = 0
    correct_covered: int = 0
    fixes: int = 0
    correct: int = 0
    wrong: int = 0
    latency_ms: list = field(default_factory=list)
    wrong_names: list = field(default_factory=list)
    missed: list = field(default_factory=list)
    """(query, reason, detail) of the covered queries without a correct fix."""

    @property
    def recall(self) -> float:
        return self.correct_eligible / self.eligible if self.eligible else float("nan")

    @property
    def recall_covered(self) -> float:
        return self.correct_covered / self.covered if self.covered else float("nan")

    @property
    def precision(self) -> float:
        return self.correct / self.fixes if self.fixes else float("nan")

    def line(self) -> str:
        p50 = float(np.median(self.latency_ms)) if self.latency_ms else float("nan")
        return (
            f"covered {self.correct_covered}/{self.covered} = {100 * self.recall_covered:5.1f} %  "
            f"eligible {self.correct_eligible}/{self.eligible} = {100 * self.recall:5.1f} %  "
            f"fixes {self.fixes} (correct {self.correct}, wrong {self.wrong}) precision {100 * self.precision:5.1f} %  "
            f"queries {self.queries}  p50 {p50:.1f} ms"
        )


def query_boxes(q: SimQuery, mode: str, detector=None, conf: float | None = None):
    """The boxes a query path gives the recogniser. The detector paths are the ground process's
    (``ground.scene_fix.sign_boxes``): ``conf`` is its ``scene.detector_min_confidence`` (None: the
    ground's default; 0: the model's per-class thresholds)."""
    if mode == "none":
        return None
    if mode == "truth":
        return [s.box_px for s in q.signs]
    if mode in ("detector", "detector_fb"):
        from ground.config import SceneConfig
        from ground.scene_fix import sign_boxes

        cfg = SceneConfig()
        boxes = sign_boxes(detector, q.image_bgr, cfg.detector_min_confidence if conf is None else conf,
                           cfg.detector_max_regions)
        return boxes or None  # as ground.scene_fix: no detection -> the whole frame
    raise ValueError(mode)


def evaluate(rec: Recogniser, queries: list[SimQuery], mode: str, detector=None, geofence_m: float | None = None,
             conf: float | None = None) -> Tally:
    t = Tally()
    for q in queries:
        boxes = query_boxes(q, mode, detector, conf)
        kw = {}
        if geofence_m is not None:
            kw = {"prior_lat_deg": q.lat_deg, "prior_lon_deg": q.lon_deg, "radius_m": geofence_m}
        t0 = time.perf_counter()
        res = rec.recognise(q.image_bgr, boxes_px=boxes, **kw)
        t.latency_ms.append((time.perf_counter() - t0) * 1000.0)
        t.queries += 1
        t.eligible += q.eligible
        t.covered += q.covered
        if res.fix:
            t.fixes += 1
            ok = res.scene_id in q.visible_scenes
            t.correct += ok
            t.wrong += not ok
            t.correct_eligible += ok and q.eligible
            t.correct_covered += ok and q.covered
            if not ok:
                t.wrong_names.append((q.name, res.scene_id, sorted(q.visible_scenes)))
        if q.covered and not (res.fix and res.scene_id in q.visible_scenes):
            t.missed.append((q.name, res.reason if not res.fix else "wrong",
                             res.detail if not res.fix else res.scene_id))
    return t


def build(sv: SimSurvey, out: Path, config=None) -> Path:
    build_database(sv.specs, out, config, progress=False)
    return out


def main(argv: list[str] | None = None) -> int:
    from shared.scenedb.threads import limit_blas_threads
    from sitl.world import generate_world

    p = argparse.ArgumentParser(prog="python -m benchmarks.scenedb_simaccuracy", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="one world, no ground frames, no detector")
    p.add_argument("--seeds", type=int, nargs="*", default=[3, 4, 5], help="worlds for the jittered survey views")
    p.add_argument("--scenario", nargs="*", default=[], help="scenario folders whose ground frames are queried")
    p.add_argument("--every", type=int, default=1, help="every n-th ground frame")
    p.add_argument("--no-detector", action="store_true")
    p.add_argument("--geofence-m", type=float, default=None, help="also query with a geofence of this radius")
    p.add_argument("--out", default=None, help="folder for the databases (default: a temporary one)")
    p.add_argument("--modes", nargs="*", default=None, choices=["none", "truth", "detector", "detector_fb"],
                   help="query paths to run (default: all)")
    p.add_argument("--misses", action="store_true", help="list the covered queries without a correct fix")
    p.add_argument("--detector-model", default=None, help="detector model (default: the shipped one)")
    p.add_argument("--detector-conf", type=float, nargs="+", default=[None],
                   help="detector confidence floors to run (the ground's scene.detector_min_confidence; default: "
                        "its default; 0: the model's per-class thresholds)")
    args = p.parse_args(argv)
    limit_blas_threads(1)
    import tempfile

    out = Path(args.out or tempfile.mkdtemp(prefix="scenedb_simacc_"))
    out.mkdir(parents=True, exist_ok=True)
    seeds = args.seeds[:1] if args.quick else args.seeds
    detector = None
    if not (args.quick or args.no_detector):
        from shared.detector.backends import load_detector

        detector = load_detector(args.detector_model)
    modes = ["none", "truth"] + (["detector", "detector_fb"] if detector is not None else [])
    if args.modes:
        modes = [m for m in modes if m in args.modes]
    jobs = [(f"world {s} held-out views", generate_world(s), None) for s in seeds]
    scenarios = [] if args.quick else args.scenario
    jobs += [(f"{Path(d).name} ground frames", world_from_scenario(d), d) for d in scenarios]
    print(f"eligible: a non-chain sign visible with a box >= {MIN_SIDE_PX}x{MIN_SIDE_PX} px and >= {MIN_VISIBLE_PX} "
          f"visible px, in the database; covered: eligible and surveyed within {COVER_ANGLE_DEG:.0f} deg of the "
          f"query's bearing at a range within x{COVER_RANGE_RATIO:g}. correct = the fix's scene has a sign in view.")
    totals: dict[str, Tally] = {}
    for label, world, folder in jobs:
        sv = survey(world)
        db = build(sv, out / f"w{world.seed}.sqlite")
        qs = ground_queries(sv, folder, args.every) if folder else jitter_queries(sv)
        with Recogniser(db, RecogniserConfig()) as rec, \
                Recogniser(db, RecogniserConfig(box_fallback_whole_frame=True)) as rec_fb:
            runs = [(m, c) for m in modes for c in (args.detector_conf if m.startswith("detector") else [None])]
            for mode, conf in runs:
                for gf in [None] + ([args.geofence_m] if args.geofence_m else []):
                    t = evaluate(rec_fb if mode == "detector_fb" else rec, qs, mode, detector, gf, conf)
                    tag = mode + ("" if conf is None else f"@{conf:g}") + ("" if gf is None else f"+{gf:g}m")
                    print(f"{label:32s} boxes={tag:18s} {t.line()}", flush=True)
                    for w in t.wrong_names:
                        print(f"    wrong: {w}")
                    if args.misses:
                        for m in t.missed:
                            print(f"    missed: {m}")
                    tot = totals.setdefault(tag, Tally())
                    for k in ("queries", "eligible", "correct_eligible", "covered", "correct_covered", "fixes",
                              "correct", "wrong"):
                        setattr(tot, k, getattr(tot, k) + getattr(t, k))
                    tot.latency_ms += t.latency_ms
    for tag, t in totals.items():
        print(f"{'all':32s} boxes={tag:18s} {t.line()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
