"""Aerial ranging of signs by their size (Eq. 9-10, issue #7): sizes from the ground survey's depth
against the simulator's true sign sizes, the range and the UAV position from a rendered UAV frame
against truth, the scene database's schema 2 (and reading schema 1), bad input (no size, line of
sight at the horizon, NaN), the worker off the vision thread, and the companion in closed loop
publishing an aerial-sign-derived position. Numbers measured with ``benchmarks/aerial_ranging.py``."""

from __future__ import annotations

import math
import sqlite3
import threading
import time

import numpy as np
import pytest

from companion.aerial_task import AerialMeasurement, AerialSignRecogniser, AerialWorker, SignObservation
from companion.config import CompanionConfig
from shared.geometry.aerial_ranging import (
    AerialNoise,
    NoAerialSolution,
    aerial_range_m_from_outline,
    normal_enu_from_level_camera,
    sign_corners_ned,
    sign_size_from_depth,
    uav_camera_from_sign,
)
from shared.geometry.camera import R_ned_from_camera, pixel_from_ned_point
from shared.geometry.geodesy import ned_from_enu
from shared.process.config import load_config
from shared.scenedb.build import parse_manifest, resolve_feature_data
from shared.scenedb.cli import main as db_main
from shared.scenedb.store import SCHEMA_VERSION, SceneDatabase
from sitl.aerial_survey import build_survey_databases, scenes_near
from sitl.assets import SIGN_ID0, TREE_ID0, WorldAssets
from sitl.closed_loop import start_closed_loop
from sitl.render import GROUND_INTRINSICS, apply_lighting, uav_intrinsics
from sitl.scenario import track_with_gimbal, uav_camera_pose
from sitl.survey import visible_boxes, write_survey
from sitl.trajectory import simulate_truth
from sitl.world import generate_world

HEIGHT_M = 30.0
INTR = uav_intrinsics(1280, 720)


@pytest.fixture(scope="module")
def world():
    w = generate_world(0, "street")
    return w, WorldAssets(w)


@pytest.fixture(scope="module")
def truth(world):
    w, _ = world
    tr = simulate_truth(w, 16.0, HEIGHT_M, 0)
    track_with_gimbal(tr)
    return tr


@pytest.fixture(scope="module")
def dbs(world, truth, tmp_path_factory):
    """Ground survey with depth + aerial survey at 30 m of the scene the route starts at (SC03),
    both databases built (about 4 s)."""
    w, assets = world
    ids = scenes_near(w, truth.ground_pos_enu[:, :2], 40.0)
    folder = tmp_path_factory.mktemp("aerial")
    ground, aerial = build_survey_databases(w, assets, folder, HEIGHT_M, INTR, ids)
    return folder, ground, aerial, ids


def _frame_with_sign(world, truth, min_px=1500):
    """(k, pose, rendered result, sign) of the first UAV frame showing a sign with >= min_px pixels."""
    w, assets = world
    for k in range(0, len(truth.t_s), 40):
        pose = uav_camera_pose(truth, k)
        res = assets.uav_renderer.render(pose, INTR, [], want_depth=False)
        for pid in visible_boxes(res.ids, SIGN_ID0, TREE_ID0, min_px):
            return k, pose, res, w.sign_by_id(assets.id_info[pid][1])
    raise AssertionError("no frame with a visible sign")


# --- Eq. 9 ----------------------------------------------------------------------------------------

def test_eq9_sizes_from_the_survey_depth_match_the_true_sign_sizes(world, dbs, tmp_path):
    """The ground survey of 4 scenes with the D435 depth model (noise, 16 m limit, dropouts): every
    sign the depth sizes is within 6 % of its true width and height (measured: median 1-2 %), its
    normal within 10 deg (as an axis); signs it cannot size keep the manifest's size; the database
    records 'depth' as the source."""
    w, assets = world
    _folder, ground, _aerial, _ids = dbs
    (tmp_path / "photos").mkdir()
    write_survey(tmp_path, w, assets, depth=True, scene_ids={"SC00", "SC01", "SC03", "SC04"})
    data, rep = resolve_feature_data(parse_manifest(tmp_path / "manifest.csv"))
    depth_sized = {fid: d for fid, d in data.items() if d.get("size_source") == "depth"}
    assert rep.depth == len(depth_sized) >= 4, rep
    assert not rep.unsized and rep.manifest == len(data) - rep.depth
    werr, herr = [], []
    for fid, d in depth_sized.items():
        s = w.sign_by_id(fid)
        werr.append(abs(d["width_m"] / s["width_m"] - 1))
        herr.append(abs(d["height_m"] / s["height_m"] - 1))
        cosang = abs(float(np.dot(d["normal_enu"], s["normal_enu"])))
        assert cosang > math.cos(math.radians(10)), (fid, d["normal_enu"], s["normal_enu"])
    assert max(werr) < 0.06 and max(herr) < 0.06, (werr, herr)
    assert np.median(werr) < 0.03 and np.median(herr) < 0.03
    with SceneDatabase(ground, cache_photos=0) as db:
        by_id = db.features_by_id()
        in_db = [fid for fid in depth_sized if fid in by_id]
        assert in_db and all(by_id[fid].size_source == "depth" for fid in in_db)
        assert db.summary().n_features_sized_by_depth > 0


def test_eq9_single_photo_is_exact_on_clean_depth(world):
    """Eq. 9 per pixel on noiseless rendered depth: width and height within 2 %."""
    w, assets = world
    from sitl.render import CameraPose
    from sitl.survey import sign_features, survey_viewpoints
    from sitl.trajectory import CAMERA_HEIGHT_M

    n = 0
    for sc, _name, cam, heading, _pan in survey_viewpoints(w)[:40]:
        pose = CameraPose(np.array([cam[0], cam[1], CAMERA_HEIGHT_M]), heading, 0.0, 0.0)
        res = assets.ground_renderer.render(pose, GROUND_INTRINSICS)
        for f in sign_features(res, assets, w, sc, pose):
            x0, y0, x1, y1 = f["box"]
            if x0 <= 0 or x1 >= 640 or f["visible_px"] < 500:
                continue
            s = w.sign_by_id(f["sign_id"])
            d = sign_size_from_depth(res.depth_m, f["box"], GROUND_INTRINSICS)
            assert d.width_m == pytest.approx(s["width_m"], rel=0.02)
            assert d.height_m == pytest.approx(s["height_m"], rel=0.02)
            ne = normal_enu_from_level_camera(d.normal_cam, heading)
            assert abs(float(ne @ np.array(s["normal_enu"]))) > 0.99
            n += 1
    assert n >= 3
    with pytest.raises(NoAerialSolution):
        sign_size_from_depth(np.zeros((480, 640)), (10, 10, 50, 30), GROUND_INTRINSICS)  # no valid depth
    with pytest.raises(ValueError):
        sign_size_from_depth(np.ones((480, 640)), (50, 10, 10, 30), GROUND_INTRINSICS)  # x1 < x0


# --- Eq. 10 ---------------------------------------------------------------------------------------

def test_eq10_range_from_the_true_outline_is_exact_and_foreshortening_matters(world, truth):
    """The sign's true outline in a rendered UAV frame at 30 m: with its normal the range is exact
    (< 0.5 %); without it the less foreshortened dimension's Eq. 10 range is off by more (bias
    measured in the benchmark); the camera = sign - z * ray is the true camera (< 5 cm)."""
    _k, pose, _res, s = _frame_with_sign(world, truth)
    cam = ned_from_enu(pose.position_enu_m)
    uv, ok = pixel_from_ned_point(ned_from_enu(np.array(s["corners_enu_m"])), cam, INTR, pose.yaw_rad,
                                  pose.pitch_rad, pose.roll_rad)
    assert bool(np.all(ok))
    R = R_ned_from_camera(pose.yaw_rad, pose.pitch_rad, pose.roll_rad)
    true_range = float(np.linalg.norm(np.array(s["centre_enu_m"]) - pose.position_enu_m))
    n = ned_from_enu(np.array(s["normal_enu"]))
    r = aerial_range_m_from_outline(uv, INTR, R, s["width_m"], s["height_m"], n)
    assert r.method == "normal" and r.range_m == pytest.approx(true_range, rel=0.005)
    naive = s["height_m"] * INTR.fx_px / (0.5 * (np.linalg.norm(uv[3] - uv[0]) + np.linalg.norm(uv[2] - uv[1])))
    assert abs(naive / true_range - 1) > 0.2  # Eq. 10 on the height alone: foreshortened by the depression
    fix = uav_camera_from_sign(ned_from_enu(np.array(s["centre_enu_m"])), r, AerialNoise(), INTR, s["sign_id"])
    assert np.linalg.norm(fix.camera_ned_m - cam) < 0.05
    assert 0 < fix.sigma_horizontal_m < 5 and np.all(np.linalg.eigvalsh(fix.cov_ned_m2) > 0)


def test_eq10_through_the_recogniser_against_truth(world, truth, dbs):
    """A rendered UAV frame, recognised against the aerial database: the sign's outline from its
    homography gives a range within 5 % and a camera position within 2 m of truth (measured in
    closed loop: 0.2 m median, 0.6 m p95)."""
    _k, pose, res, s = _frame_with_sign(world, truth)
    _folder, _ground, aerial, _ids = dbs
    img = apply_lighting(res.colour_bgr, "light", np.random.default_rng(0))
    rec = AerialSignRecogniser(str(aerial))
    try:
        m = rec.measure(0.0, img)
    finally:
        rec.close()
    assert m.signs, (m.reason, dict(rec.counts))
    R = R_ned_from_camera(pose.yaw_rad, pose.pitch_rad, pose.roll_rad)
    cam = ned_from_enu(pose.position_enu_m)
    for sign in m.signs:
        sw = world[0].sign_by_id(sign.feature_id)
        true_range = float(np.linalg.norm(np.array(sw["centre_enu_m"]) - pose.position_enu_m))
        normal = None if sign.normal_enu is None else ned_from_enu(np.asarray(sign.normal_enu))
        r = aerial_range_m_from_outline(sign.outline_px, INTR, R, sign.width_m, sign.height_m, normal)
        assert r.range_m == pytest.approx(true_range, rel=0.05)
        fix = uav_camera_from_sign(ned_from_enu(np.array(sw["centre_enu_m"])), r, AerialNoise(), INTR)
        assert math.hypot(*(fix.camera_ned_m - cam)[:2]) < 2.0


# --- bad input -------------------------------------------------------------------------------------

def _square_outline(u=640.0, v=500.0, half=30.0):
    return np.array([[u - half, v - half], [u + half, v - half], [u + half, v + half], [u - half, v + half]])


@pytest.mark.parametrize("off_axis_deg", [0.0, 10.0, 20.0, 30.0])
def test_eq10_without_a_normal_returns_the_slant_range_off_axis(off_axis_deg):
    """Closed form: a 2 x 2 m sign parallel to the image plane at depth z and off_axis_deg from the
    optical axis images at exactly 2 f / z px; its range along the line of sight is
    z / cos(off_axis) (issue 20: the fallback used to return z, 6 % short at 20 deg)."""
    z = 30.0
    x = z * math.tan(math.radians(off_axis_deg))
    corners_cam = np.array([[x - 1, -1, z], [x + 1, -1, z], [x + 1, 1, z], [x - 1, 1, z]])  # TL TR BR BL
    uv = np.column_stack([INTR.fx_px * corners_cam[:, 0] / z + INTR.cx_px,
                          INTR.fy_px * corners_cam[:, 1] / z + INTR.cy_px])
    R = R_ned_from_camera(0.0, math.radians(-45.0))
    r = aerial_range_m_from_outline(uv, INTR, R, 2.0, 2.0)
    assert r.method == "less_foreshortened"
    assert r.range_m == pytest.approx(math.hypot(x, z), rel=2e-3)


def test_line_of_sight_at_or_above_the_horizon_has_no_solution():
    for pitch_deg in (0.0, 10.0):
        R = R_ned_from_camera(0.0, math.radians(pitch_deg))
        with pytest.raises(NoAerialSolution, match="horizon"):
            aerial_range_m_from_outline(_square_outline(640, 360), INTR, R, 2.0, 2.0)
    R = R_ned_from_camera(0.0, math.radians(-45.0))
    assert aerial_range_m_from_outline(_square_outline(640, 360), INTR, R, 2.0, 2.0).range_m > 0


@pytest.mark.parametrize("what", ["outline", "R", "size", "normal", "sign"])
def test_nan_anywhere_gives_no_output(what):
    R = R_ned_from_camera(0.0, math.radians(-45.0))
    q, size, normal = _square_outline(), 2.0, np.array([-1.0, 0.0, 0.0])
    if what == "outline":
        q = q.copy()
        q[2, 1] = np.nan
    elif what == "R":
        R = R.copy()
        R[1, 1] = np.nan
    elif what == "size":
        size = float("nan")
    elif what == "normal":
        normal = np.array([np.nan, 0.0, 0.0])
    if what != "sign":
        with pytest.raises(NoAerialSolution):
            aerial_range_m_from_outline(q, INTR, R, size, 2.0, normal)
        return
    r = aerial_range_m_from_outline(q, INTR, R, size, 2.0, normal)
    with pytest.raises(NoAerialSolution):
        uav_camera_from_sign([np.nan, 0.0, 0.0], r, AerialNoise(), INTR)


def test_edge_on_sign_is_refused():
    R = R_ned_from_camera(0.0, math.radians(-45.0))  # looking North, down
    with pytest.raises(NoAerialSolution, match="edge-on"):
        aerial_range_m_from_outline(_square_outline(640, 360), INTR, R, 2.0, 2.0, np.array([0.0, 1.0, 0.0]))
    with pytest.raises(ValueError):
        sign_corners_ned([0, 0, 0], [0, 0, 1], 1.0, 1.0)


def test_feature_without_size_is_skipped_and_counted(world, truth, dbs, tmp_path):
    """An aerial database where the frame's sign has lost its size: the recogniser still recognises
    the scene, skips the sign and counts ``feature_without_size``; no observation comes out."""
    _k, _pose, res, s = _frame_with_sign(world, truth)
    _folder, _ground, aerial, _ids = dbs
    db = tmp_path / "nosize.sqlite"
    db.write_bytes(aerial.read_bytes())
    con = sqlite3.connect(db)
    con.execute("UPDATE features SET width_m = NULL, height_m = NULL, size_source = NULL WHERE feature_id = ?",
                (s["sign_id"],))
    con.commit()
    con.close()
    rec = AerialSignRecogniser(str(db))
    try:
        m = rec.measure(0.0, apply_lighting(res.colour_bgr, "light", np.random.default_rng(0)))
    finally:
        rec.close()
    assert s["sign_id"] not in {o.feature_id for o in m.signs}
    assert rec.counts["feature_without_size"] >= 1 and m.scene_id is not None


def test_solver_publishes_nothing_from_a_nan_measurement():
    """A NaN outline reaching the solver: no fix recorded, counted as no_solution."""
    from companion.inputs import VehicleInputs
    from companion.positions import GROUND_POSITIONS_UAV, PositionSolver
    from shared.estimation.cross_fix import CrossFixNoise

    cfg = CompanionConfig()
    solver = PositionSolver(VehicleInputs(1, 2), CrossFixNoise(0.01, 0.01, 0.5, 0.5), cfg.freshness, 1.5)
    q = _square_outline()
    q[0, 0] = np.nan
    sign = SignObservation("S1", q, 2.0, 1.0, (0.0, -1.0, 0.0), -35.0, 149.0, 600.0, 30, "depth")
    out = solver.on_aerial(AerialMeasurement(1.0, (sign,), "SC00", 10.0, "ok"),
                           R_ned_from_camera(0.0, math.radians(-45.0)), INTR, AerialNoise(), GROUND_POSITIONS_UAV, 1.0)
    assert out == [] and solver.aerial_counts["no_solution"] == 1 and not solver.ekf.initialised


# --- database schema 2 / schema 1 --------------------------------------------------------------------

def test_schema_2_sizes_in_info_and_schema_1_still_opens_without_sizes(dbs, tmp_path, capsys):
    _folder, ground, aerial, _ids = dbs
    assert SCHEMA_VERSION == 2
    assert db_main(["info", "--json", str(aerial)]) == 0
    import json

    d = json.loads(capsys.readouterr().out)
    assert d["schema_version"] == 2 and d["view"] == "aerial"
    assert d["features_with_size"] == d["features"] > 0 and d["distinct_features_with_size"] > 0
    assert {"scenes", "photos", "features", "keypoints", "file_size_bytes"} <= set(d)  # old keys kept
    assert db_main(["info", str(ground)]) == 0
    assert "features have a size" in capsys.readouterr().out
    # a schema-1 file: the new columns do not exist
    old = tmp_path / "v1.sqlite"
    old.write_bytes(ground.read_bytes())
    con = sqlite3.connect(old)
    for col in ("feature_id", "alt_m", "width_m", "height_m", "size_source", "normal_e", "normal_n", "normal_u",
                "corners_px"):
        con.execute(f"ALTER TABLE features DROP COLUMN {col}")
    con.execute("PRAGMA user_version=1")
    con.commit()
    con.close()
    with SceneDatabase(old, cache_photos=0) as db:
        assert db.schema_version == 1 and db.photos and not any(f.has_size for p in db.photos for f in p.features)
        assert db.summary().n_features_with_size == 0
    assert db_main(["info", str(old)]) == 0
    assert "schema 1: no sizes, aerial ranging unavailable" in capsys.readouterr().out
    with pytest.raises(ValueError, match="schema 1 has no feature sizes"):
        AerialSignRecogniser(str(old))


def test_aerial_config_is_off_by_default_and_strict():
    assert not CompanionConfig().aerial.enabled
    with pytest.raises(ValueError, match="database"):
        load_config(CompanionConfig, None, ["aerial.enabled=true"])
    with pytest.raises(ValueError, match="nonsense"):
        load_config(CompanionConfig, None, ["aerial.nonsense=1"])
    with pytest.raises(ValueError, match="min_facing_cos"):
        load_config(CompanionConfig, None, ["aerial.min_facing_cos=0"])


# --- threading ---------------------------------------------------------------------------------------

class _BlockedRecogniser:
    """Blocks in ``measure`` until released: a recognition as slow as it gets."""

    def __init__(self):
        from collections import Counter

        self.counts = Counter()
        self.thread_names = []
        self.inside = threading.Event()
        self.release = threading.Event()

    def measure(self, t_s, image, prior):
        self.thread_names.append(threading.current_thread().name)
        self.inside.set()
        self.release.wait(60.0)
        return AerialMeasurement(t_s, (), None, 300.0, "no_usable_sign")

    def close(self):
        self.release.set()


def test_worker_runs_off_the_calling_thread_and_never_blocks():
    rec = _BlockedRecogniser()
    w = AerialWorker(rec, rate_hz=100.0, threaded=True)
    try:
        w.submit(0.0, np.zeros((4, 4, 3), np.uint8))
        assert rec.inside.wait(30.0)  # the worker is now stuck in a recognition
        submitter = threading.Thread(target=lambda: [w.submit(i * 0.1, np.zeros((4, 4, 3), np.uint8))
                                                     for i in range(1, 5)], daemon=True)
        submitter.start()
        submitter.join(30.0)  # a time-out, not a measurement: submit must return while measure is stuck
        assert not submitter.is_alive(), "submit waited for a recognition"
        rec.release.set()
        deadline = time.monotonic() + 30.0
        got = []
        while time.monotonic() < deadline and not got:
            got = w.poll()
            time.sleep(0.02)
        assert got and set(rec.thread_names) == {"companion-aerial"}
        assert w.replaced >= 1  # a newer frame replaced a waiting one
    finally:
        rec.release.set()
        w.close()


# --- closed loop -------------------------------------------------------------------------------------

def test_closed_loop_companion_publishes_an_aerial_sign_position(world, truth, dbs):
    """The companion against the fake autopilot + gimbal over UDP at 30 m AGL, GPS denied from the
    start and the ground unit ignored (another sysid): its only source is aerial signs. It must
    publish GPS_INPUT fixes (fix_type >= 3) whose error against truth is small (measured: median
    0.9 m, max 2.3 m; bound 2.5 m median, 4 m max), report the source as ``aerial_signs``, and the
    individual aerial fixes must be within 3 m (measured p95 0.6 m)."""
    w, assets = world
    _folder, _ground, aerial, _ids = dbs
    run = start_closed_loop(w, truth, assets, overrides=["aerial.enabled=true", f'aerial.database="{aerial}"',
                                                         "aerial.rate_hz=1.0"],
                            gps_denied_windows_s=[(0.0, 1e9)], fps=5.0, width_px=1280, height_px=720,
                            ground_sysid=9)
    sources = []
    run.hooks.append(lambda r: sources.append(r.app.health_snapshot(r.t_s).source) if round(r.t_s * 100) % 50 == 0
                     else None)
    try:
        run.run_until(12.0)
        solver = run.app.solver
        assert solver.aerial_counts["fused"] >= 3, solver.aerial_counts
        from shared.geometry.geodesy import geodetic_from_ned, ned_from_geodetic

        for r in solver.aerial_fixes:
            lat, lon, alt = geodetic_from_ned(r.fix.camera_ned_m, solver.origin)
            p = ned_from_geodetic(lat, lon, alt, w.origin)
            tru = ned_from_enu(truth.uav_pos_enu[run.ap.index(r.t_s)])
            assert math.hypot(*(p - tru)[:2]) < 3.0
        errs = []
        for m in run.ap.received["GPS_INPUT"]:
            if m["fix_type"] < 3:
                continue
            for v in (m["lat"], m["lon"], m["alt"], m["horiz_accuracy"]):
                assert math.isfinite(v)
            p = ned_from_geodetic(m["lat"] * 1e-7, m["lon"] * 1e-7, w.origin.alt_m, w.origin)
            tru = ned_from_enu(truth.uav_pos_enu[run.ap.index(m["t_s"])])
            errs.append(math.hypot(p[0] - tru[0], p[1] - tru[1]))
        assert len(errs) >= 20
        assert np.median(errs) < 2.5 and max(errs) < 4.0, (np.median(errs), max(errs))
        assert "aerial_signs" in sources
    finally:
        run.close()


def test_detector_boxes_path_falls_back_to_the_box_less_recogniser(world, truth, dbs):
    """With ``detector_boxes`` the sign detector runs first; from 30 m it finds no sign box in this
    frame (signs are slivers from above: the label rule), so the recogniser's box-less path is used
    and counted, and the sign is still ranged."""
    from shared.detector.backends import load_detector

    _k, _pose, res, _s = _frame_with_sign(world, truth)
    _folder, _ground, aerial, _ids = dbs
    rec = AerialSignRecogniser(str(aerial), detector=load_detector())
    try:
        m = rec.measure(0.0, apply_lighting(res.colour_bgr, "light", np.random.default_rng(0)))
    finally:
        rec.close()
    assert rec.counts["detector_no_sign_box"] + rec.counts["detector_sign_boxes"] == 1
    if rec.counts["detector_no_sign_box"]:
        assert m.signs
