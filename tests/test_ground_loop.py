"""The real ground process (``ground.app.GroundApp``) in closed loop over real UDP, on a simulated
clock (``sitl.ground_loop``): a generated street scenario (D435i-like colour, depth, IMU; the
scene database built from its survey with the real SQLite/OpenCV recogniser), a fake rover
autopilot recording what it receives, and the UAV emulated with CAMERA_TRACKING_GEO_STATUS from
truth + 1 m correlated + 0.7 m white noise. Errors are measured against the simulator's truth.

Thresholds are what was measured with margin: on this short scenario (20 s, 2 fps, to stay fast)
the recogniser's recall gives no scene fix with a valid depth, so the position comes from the
UAV's cross fixes (the paper's heterogeneous fallback) carried by the IMU and the depth odometer.
The scene-fix path itself (recognition, ranging, Eq. 8, heading from the reference photo) is
checked on frames the simulator renders at known poses. Long runs with scene fixes (the issue's
street / occluded numbers) are ``python -m sitl.ground_loop --scenario DIR [--uav-fixes]``.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ground.camera import Frame
from ground.config import SceneConfig
from ground.scene_fix import SceneFixer, load_reference_poses
from ground.sources import ScenarioFaults
from shared.geometry.camera import CameraIntrinsics
from shared.geometry.geodesy import GeodeticOrigin, enu_from_geodetic
from shared.mavlink.feed_conformance import check_stream
from shared.mavlink.mavlink_decode import decode_follow_target
from sitl.ground_loop import ensure_database, start_ground_loop
from sitl.scenario import ScenarioConfig, generate_scenario

DURATION_S = 20.0


class _Msg:
    """A recorded message's fields as attributes (what the companion's decoder reads)."""

    def __init__(self, d):
        self.__dict__.update(d)


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    out = tmp_path_factory.mktemp("ground_scenario")
    generate_scenario(ScenarioConfig(out=out, seed=3, duration_s=DURATION_S, ground_fps=2.0, uav_fps=1.0,
                                     uav_width_px=160, uav_height_px=96, label_every=1000))
    return out, ensure_database(out)


@pytest.fixture(scope="module")
def uav_run(scenario):
    root, db = scenario
    run = start_ground_loop(root, db, uav_fixes=True)
    run.run_until(DURATION_S)
    yield run
    run.close()


def accuracy_ratios(run) -> np.ndarray:
    """Horizontal error / claimed horiz_accuracy of every 3-D GPS_INPUT the rover received."""
    ts, errs = run.errors_m(min_fix_type=3)
    acc = np.array([m["horiz_accuracy"] for m in run.gps_input() if m["fix_type"] >= 3])
    assert len(acc) == len(errs) > 20
    return errs / acc


def test_street_with_uav_fixes_error_and_conformance(uav_run):
    run = uav_run
    ts, errs = run.errors_m()
    assert len(errs) > 50
    # nothing before the EKF had a position and a heading (the vehicle stands for the first seconds)
    assert ts[0] > 2.0
    # measured: median 1.15 m, p95 1.64 m, max 2.27 m (UAV fixes with 1 m correlated error)
    assert np.median(errs) < 1.6 and np.percentile(errs, 95) < 2.5 and errs.max() < 3.0
    assert check_stream(run.rover.stream()) == []
    g = run.gps_input()
    assert all(m["fix_type"] == 3 for m in g[5:])
    assert all(m["gps_id"] == 0 and m["satellites_visible"] >= 6 for m in g if m["fix_type"] == 3)
    assert np.diff([m["t_s"] for m in g]).max() <= 0.2
    hacc = np.array([m["horiz_accuracy"] for m in g])
    assert np.all((hacc > 0.2) & (hacc < 2.5))
    # honest (issue #20): the fake UAV's errors are a Gauss-Markov process (1 m, 5 s) plus white
    # 0.7 m, fused at 5 Hz. Fused as white: median 1.19, 15.5 % beyond 2x. With a 30 s process (as
    # long-lived as the demo's cross-fix errors) the one-fix floor (ground.uav_fusion.UavFusion.floor_cov)
    # took it from 1.27 to 0.83, but this test's error bounds were measured with 5 s
    ratio = accuracy_ratios(run)
    print(f"error / horiz_accuracy: median {np.median(ratio):.2f}, beyond 2x {np.mean(ratio > 2.0):.1%}")
    assert np.median(ratio) <= 1.0 and np.mean(ratio > 2.0) <= 0.05
    # our HEARTBEAT as an onboard controller with the configured ids
    hb = run.rover.received["HEARTBEAT"]
    assert hb and hb[0]["type"] == 18 and hb[0]["src"] == (2, 191)


def test_health_reaches_the_rover_as_named_values_and_texts(uav_run):
    """The fake rover receives the SF_* NAMED_VALUE_FLOATs at 1 Hz (never NaN) and a STATUSTEXT
    when the fix source changes: none before the EKF starts, then the UAV's cross fixes."""
    nvf = uav_run.rover.received["NAMED_VALUE_FLOAT"]
    src = [m for m in nvf if m["name"] == "SF_SRC"]
    assert DURATION_S - 2 <= len(src) <= DURATION_S + 1  # 1 Hz in simulated time
    assert src[0]["value"] == 0.0 and src[-1]["value"] == 2.0  # none, then positioned by the UAV
    assert all(math.isfinite(m["value"]) for m in nvf)
    sigma = [m["value"] for m in nvf if m["name"] == "SF_SIGH"]
    assert sigma[0] == -1.0 and 0.0 < sigma[-1] < 2.5  # nothing sent yet, then the accuracy of what is sent
    texts = [m["text"] for m in uav_run.rover.received["STATUSTEXT"]]
    assert any("none->other_vehicle" in t for t in texts), texts
    assert all(m["src"] == (2, 191) for m in nvf)


def test_follow_target_reaches_the_uav_at_10_hz_and_decodes(uav_run):
    fts = uav_run.uav.follow_targets
    t = np.array([t for t, _ in fts])
    assert len(fts) > 50 and np.median(np.diff(t)) == pytest.approx(0.1, abs=0.011)
    truth = uav_run.truth
    errs, no_attitude = [], 0
    for t_rx, f in fts:
        ft = decode_follow_target(_Msg(f))  # the companion's decoder
        assert ft.vel_ned_mps is not None and ft.acc_ned_mps2 is not None and ft.position_cov_m2 is not None
        # attitude + rates only once the heading is known (sigma <= 10 deg): never a made-up yaw
        no_attitude += ft.attitude_q_wxyz is None
        assert (ft.attitude_q_wxyz is None) == (ft.rates_rad_s is None)
        e = enu_from_geodetic(ft.lat_deg, ft.lon_deg, uav_run.origin.alt_m, uav_run.origin)
        errs.append(math.dist(e[:2], truth.pos_en[truth.index(t_rx)]))
    assert np.median(errs) < 1.6
    assert no_attitude <= 0.1 * len(fts)  # measured: the first 4 of 120, right after the start


def test_bad_input_camera_unplugged_depth_nan_imu_link_down(scenario):
    """Vision mode. Camera unplugged 11-14 s (reconnect with back-off, the EKF coasts, fix type and
    accuracy degrade, no NaN), all-invalid depth 4-8 s, NaN gyro samples 3-6 s (dropped, counted),
    the rover's link down 16-17 s (nothing crashes, estimates resume)."""
    root, db = scenario
    faults = ScenarioFaults(unplugged_s=((11.0, 14.0),), invalid_depth_s=((4.0, 8.0),), nan_imu_s=((3.0, 6.0),))
    run = start_ground_loop(root, db, uav_fixes=True, faults=faults, rover_down_s=((16.0, 17.0),), mode="vision",
                            uav_outages_s=((10.0, 14.5),))
    try:
        run.run_until(DURATION_S)
        app = run.app
        assert app.camera.disconnects == 1 and app.camera.reconnects == 1 and app.camera.failed_opens >= 2
        assert app.estimator.counts["imu_nonfinite"] > 100
        vpe = run.rover.received["VISION_POSITION_ESTIMATE"]
        assert run.rover.received["SET_GPS_GLOBAL_ORIGIN"][0]["seq"] < vpe[0]["seq"]
        # while the estimate is LOST (the camera away) nothing is sent: ArduPilot ignores the covariance
        # of a vision estimate and would fuse it at full weight (measured on 4.7 SITL, issue #21)
        stream = [r for r in run.rover.stream() if r[0] < 16.0]
        t_vpe = [m["t_s"] for m in vpe if m["t_s"] < 16.0]
        gaps = [(a, b) for a, b in zip(t_vpe, t_vpe[1:], strict=False) if b - a > 0.3]
        assert app.output.withheld > 0 and len(gaps) == 1 and 11.0 <= gaps[0][0] and gaps[0][1] <= 16.0
        a, b = gaps[0]
        origin = [r for r in stream if r[1] == "SET_GPS_GLOBAL_ORIGIN"]
        assert check_stream([r for r in stream if r[0] <= a]) == []
        assert check_stream(origin + [r for r in stream if r[0] >= b and r[1] != "SET_GPS_GLOBAL_ORIGIN"]) == []
        assert [m["reset_counter"] for m in vpe if m["t_s"] >= b][0] > vpe[0]["reset_counter"]  # the jump flagged
        assert any(m["t_s"] > 17.0 for m in vpe)  # sending again after the link came back
        all_vals = [v for m in vpe for v in [m["x"], m["y"], *m["covariance"]]]
        assert np.all(np.isfinite(all_vals))
        # accuracy (covariance) grows while the camera is away, and comes back down afterwards
        var = {round(m["t_s"], 1): m["covariance"][0] + m["covariance"][6] for m in vpe}
        before = var[min(var, key=lambda t: abs(t - 10.9))]
        during = var[min(var, key=lambda t: abs(t - 13.9))]
        after = var[min(var, key=lambda t: abs(t - 19.9))]
        assert during > 4.0 * before and after < during / 4.0
        ts, errs = run.errors_m("VISION_POSITION_ESTIMATE")
        assert np.median(errs) < 2.0 and errs.max() < 3.0 * math.sqrt(during) + 2.0
    finally:
        run.close()


def test_gps_input_fix_type_drops_while_the_camera_is_unplugged(scenario):
    root, db = scenario
    run = start_ground_loop(root, db, uav_fixes=True, faults=ScenarioFaults(unplugged_s=((11.0, 15.0),)),
                            uav_outages_s=((10.0, 15.5),))
    try:
        run.run_until(18.0)
        g = run.gps_input()
        ft = {round(m["t_s"], 1): m["fix_type"] for m in g}
        assert ft[10.5] == 3 and ft[14.9] < 3 and ft[17.9] == 3
        assert check_stream(run.rover.stream()) == []  # the stream stays on rate, honestly degraded
        # degraded: while the camera is away, and after it until the UAV's fix and course have
        # confirmed position and heading again (measured: back to 3 at 16.2 s, UAV back at 15.5 s)
        degraded = [m for m in g if m["fix_type"] < 3 and m["t_s"] > 10.0]
        assert all(11.0 <= m["t_s"] <= 16.5 for m in degraded)
        hacc = np.array([m["horiz_accuracy"] for m in degraded if m["t_s"] <= 15.5])
        assert np.all(np.diff(hacc) > -0.05)  # honestly growing while blind (until the UAV is back)
        assert all(m["horiz_accuracy"] > 10.0 and m["satellites_visible"] == 0 for m in g if m["fix_type"] == 1)
        # honest: the error stays within the reported accuracy (DRMS) plus a margin
        ts, errs = run.errors_m()
        acc = np.array([m["horiz_accuracy"] for m in g])
        assert np.all(errs <= 1.5 * acc + 1.0)
        # and as a whole: the 3-D fixes' error / claimed accuracy (issue #20)
        ratio = accuracy_ratios(run)
        print(f"error / horiz_accuracy with the camera unplugged: median {np.median(ratio):.2f}, "
              f"beyond 2x {np.mean(ratio > 2.0):.1%}")
        assert np.median(ratio) <= 1.0 and np.mean(ratio > 2.0) <= 0.05
    finally:
        run.close()


@pytest.fixture(scope="module")
def rendered_world(scenario):
    from sitl.assets import WorldAssets
    from sitl.world import generate_world

    root, _ = scenario
    w = json.loads((root / "world.json").read_text())
    o = w["origin"]
    origin = GeodeticOrigin(o["lat_deg"], o["lon_deg"], o["alt_m"])
    return origin, WorldAssets(generate_world(w["seed"], w["preset"], origin))


def _render_frame(assets, pos, yaw_rad, K, t_s=0.0, imu=()):
    from sitl.render import CameraPose

    res = assets.ground_renderer.render(CameraPose(np.asarray(pos, float), yaw_rad, 0.0, 0.0), K)
    ok = np.isfinite(res.depth_m) & (res.depth_m < 16.0)
    depth = np.where(ok, np.round(np.nan_to_num(res.depth_m) * 1000.0), 0).astype(np.uint16)
    return Frame(t_s, res.colour_bgr, depth, 0.001, K, tuple(imu))


def _survey_views_moved(root, origin, assets, K, keep):
    """(camera ENU position, heading, rendered frame) for up to 14 survey photos whose feature ranges
    satisfy ``keep(ranges_m)``: the camera 1 m further along the photo's heading, turned 4 deg."""
    import csv

    rows = [r for r in csv.DictReader((root / "survey/manifest.csv").open())
            if keep([f["range_m"] for f in json.loads(r["features"])])][:14]
    for r in rows:
        p = enu_from_geodetic(float(r["lat_deg"]), float(r["lon_deg"]), origin.alt_m, origin)
        hdg = math.radians(float(r["heading_deg"]) + 4.0)
        pos = np.array([p[0] + math.sin(hdg), p[1] + math.cos(hdg), 1.6])
        yield pos, hdg, _render_frame(assets, pos, hdg, K)


def _odometer_readings(assets, heading_offset_deg: float, move_m: float, move_off_rad: float) -> list:
    """The depth odometer on two frames 0.1 s apart at three places of the rendered street, the head
    turning 3 deg between them (told by the gyro), the camera moved ``move_m`` along its mid-turn
    heading + ``move_off_rad``; ``heading_offset_deg`` turns each place's heading. Its readings (None
    where it refuses); the first frame of each pair must give none."""
    from ground.camera import ImuSample
    from ground.odometry import DepthOdometer

    K = CameraIntrinsics(615.0, 615.0, 320.0, 240.0, 640, 480)
    turn = math.radians(3.0)
    gyro = [ImuSample(0.005 * (i + 1), "gyro", (0.0, 0.0, turn / 0.1)) for i in range(20)]
    out = []
    for start, hdg_deg in (((0.0, -30.0), 0.0), ((2.0, 40.0), 180.0), ((-40.0, 2.0), 90.0)):
        hdg = math.radians(hdg_deg + heading_offset_deg)
        p0 = np.array([start[0], start[1], 1.6])
        odo = DepthOdometer()
        assert odo.process(_render_frame(assets, p0, hdg, K, 0.0)) is None  # the first frame: nothing yet
        d = hdg + turn / 2 + move_off_rad
        p1 = p0 + move_m * np.array([math.sin(d), math.cos(d), 0.0])
        out.append(odo.process(_render_frame(assets, p1, hdg + turn, K, 0.1, gyro)))
    return out


def test_depth_odometer_measures_forward_speed_on_rendered_frames(scenario, rendered_world):
    """Two frames rendered 0.4 m apart along the heading (while the head also turns 3 deg, told by
    the gyro): the odometer's speed against the renderer's truth."""
    _, assets = rendered_world
    errs = []
    for out in _odometer_readings(assets, 0.0, 0.4, 0.0):
        if out is not None:
            errs.append(out.speed_mps - 4.0)
            assert 0.0 < out.sigma_mps < 1.0
    # measured: -0.07 and -0.29 m/s of 4 m/s
    assert len(errs) >= 2 and max(abs(e) for e in errs) < 0.5


def test_depth_odometer_measures_the_cameras_sideways_speed_on_rendered_frames(scenario, rendered_world):
    """A camera head panned across the vehicle's motion: two frames rendered 0.07 m apart to the
    camera's right in 0.1 s (0.7 m/s, ArduRover creeping back to its waypoint while the head had
    panned; the head also turns 3 deg, told by the gyro). The boresight speed must read ~0 and the
    sideways one 0.7 m/s: without it such a camera reads as standing (the estimator's zero-velocity
    updates then hold it still). Measured: forward -0.04..+0.02 m/s, sideways 0.701-0.710 m/s."""
    _, assets = rendered_world
    got = [out for out in _odometer_readings(assets, 90.0, 0.07, math.pi / 2) if out is not None]
    for out in got:
        assert abs(out.speed_mps) < 0.15 and out.lateral_mps == pytest.approx(0.7, abs=0.1), out
        assert 0.0 < out.sigma_lateral_mps < 0.3
    assert len(got) >= 2


def test_scene_boxes_are_the_shipped_detectors_sign_regions(scenario, rendered_world):
    """What the recogniser is given on rendered frames near survey viewpoints: the shipped detector's
    sign boxes from the configured floor (0.15), one region per sign (no two boxes overlap by more
    than the NMS IoU), at most ``detector_max_regions``, and a superset of the boxes at the model's
    own thresholds. The floor is there for recall: every sign that SIFT can use (>= 12 px, >= 200
    visible px) gets a box. Measured on these 14 frames (detector stage I): all 14 such signs boxed,
    both ways; 19 boxes from the floor (14 at the model's thresholds), 14 of them on a sign (IoU > 0.3
    with a visible one) and the rest on facades (the recogniser verifies every box). The floor's gain
    is measured in benchmarks/README_scenedb.md."""
    from shared.detector.backends import load_detector
    from shared.detector.decode import nms
    from shared.geometry.metrics import iou_matrix
    from sitl.assets import SIGN_ID0, TREE_ID0
    from sitl.render import CameraPose
    from sitl.survey import visible_boxes

    root, db = scenario
    origin, assets = rendered_world
    K = CameraIntrinsics(615.0, 615.0, 320.0, 240.0, 640, 480)
    det = load_detector()
    floor, own, one = (SceneFixer(None, SceneConfig(database=str(db), **kw), det)
                       for kw in ({}, {"detector_min_confidence": 0.0}, {"detector_max_regions": 1}))
    found = {"floor": 0, "own": 0}
    n_signs = 0
    for pos, hdg, frame in _survey_views_moved(root, origin, assets, K, lambda ranges_m: True):
        boxes = floor._detect(frame) or []
        own_boxes = own._detect(frame) or []
        assert len(boxes) <= SceneConfig().detector_max_regions
        b = np.array(boxes, float).reshape(-1, 4)
        assert len(nms(b, -np.arange(len(b)), 0.5)) == len(b)
        assert (one._detect(frame) or [])[:1] == boxes[:1]
        if own_boxes:  # a box at the model's thresholds is also there from the floor
            assert np.all(iou_matrix(np.array(own_boxes, float), b).max(axis=1) > 0.9), (own_boxes, boxes)
        res = assets.ground_renderer.render(CameraPose(pos, hdg, 0.0, 0.0), K)
        usable = np.array([t for t, n in visible_boxes(res.ids, SIGN_ID0, TREE_ID0, 200).values()
                           if min(t[2] - t[0], t[3] - t[1]) >= 12], float).reshape(-1, 4)
        n_signs += len(usable)
        for name, bx in (("floor", b), ("own", np.array(own_boxes, float).reshape(-1, 4))):
            if len(usable) and len(bx):
                found[name] += int((iou_matrix(usable, bx).max(axis=1) > 0.3).sum())
    assert n_signs >= 10
    assert found["floor"] >= found["own"] and found["floor"] >= 0.9 * n_signs, (found, n_signs)


def test_scene_fix_on_rendered_frames(scenario, rendered_world):
    """The scene stages on frames the simulator renders at known poses near survey viewpoints
    (1 m further along the heading, turned 4 deg): real recogniser, real depth ranging, Eq. 8.
    Measured: fixes within 0.01-0.95 m with the true heading; heading from the reference photo +
    homography within -3..19 deg."""
    root, db = scenario
    origin, assets = rendered_world
    K = CameraIntrinsics(615.0, 615.0, 320.0, 240.0, 640, 480)
    from ground.app import _build_recogniser

    scene_cfg = SceneConfig(database=str(db))
    rec = _build_recogniser(scene_cfg)  # what the process builds
    fixer = SceneFixer(rec, scene_cfg, None, load_reference_poses(root / "survey/manifest.csv"))
    errs, hdg_errs = [], []
    for pos, hdg, frame in _survey_views_moved(root, origin, assets, K, lambda ranges_m: min(ranges_m) < 12.0):
        out = fixer.process(frame, lambda *_: origin, None, None, (hdg, math.radians(1.0)))
        if out.fix is None:
            continue
        n, e = out.fix.pos_ne_m
        errs.append(math.hypot(n - pos[1], e - pos[0]))
        sigma = math.sqrt(np.trace(out.fix.cov_ne_m2))
        assert 0.4 < sigma < 3.0
        assert out.fix.reference_image  # which survey photo: what makes two fixes independent (or not)
        no_heading = fixer.process(frame, lambda *_: origin, None, None, None)
        if no_heading.fix is not None and no_heading.fix.heading_rad is not None:
            hdg_errs.append(math.degrees(math.remainder(no_heading.fix.heading_rad - hdg, 2 * math.pi)))
    assert len(errs) >= 4
    assert np.median(errs) < 1.0 and max(errs) < 1.5
    assert len(hdg_errs) >= 4 and np.median(np.abs(hdg_errs)) < 6.0 and max(np.abs(hdg_errs)) < 25.0
    rec.close()


def test_scene_fix_from_sign_sizes_when_depth_is_all_invalid(scenario, rendered_world):
    """``scene.size_ranging`` (off by default): with no valid depth the matched signs are ranged by
    their size from the database (Eq. 10 on the ground camera), with a covariance that covers the
    error. Survey views whose signs are all beyond 17 m, rendered 1 m further on and turned 4 deg,
    depth zeroed. Measured: 4 of 14 ranged (tiny survey boxes and near signs refused), 2.7-4.1 m off
    at error/sigma 0.73-1.07: weak but honest fixes. Off, the same frames give no fix."""
    root, db = scenario
    origin, assets = rendered_world
    K = CameraIntrinsics(615.0, 615.0, 320.0, 240.0, 640, 480)
    from ground.app import _build_recogniser

    scene_cfg = SceneConfig(database=str(db), size_ranging=True)
    rec = _build_recogniser(scene_cfg)
    fixer = SceneFixer(rec, scene_cfg, None, load_reference_poses(root / "survey/manifest.csv"))
    off = SceneFixer(rec, SceneConfig(database=str(db)), None,
                     load_reference_poses(root / "survey/manifest.csv"))
    ratios, errs = [], []
    for pos, hdg, frame in _survey_views_moved(root, origin, assets, K, lambda ranges_m: min(ranges_m) > 17.0):
        frame = Frame(frame.t_s, frame.color_bgr, np.zeros_like(frame.depth_raw), frame.depth_scale_m,
                      frame.intrinsics, frame.imu)
        out = fixer.process(frame, lambda *_: origin, None, None, (hdg, math.radians(1.0)))
        assert off.process(frame, lambda *_: origin, None, None, (hdg, math.radians(1.0))).fix is None
        if out.fix is None:
            continue
        assert out.reason == "fix_size" and out.fix.method == "eq8_size"
        n, e = out.fix.pos_ne_m
        err = math.hypot(n - pos[1], e - pos[0])
        sigma = math.sqrt(np.trace(out.fix.cov_ne_m2))
        errs.append(err)
        ratios.append(err / sigma)
    assert len(errs) >= 3
    assert np.median(errs) < 5.0 and max(ratios) < 2.0
    rec.close()


def test_building_the_database_leaves_stdout_to_the_command(scenario, tmp_path, capsys):
    """``ensure_database`` in a harness whose command prints one JSON object (``scenefix-sitl ardupilot
    --json``): the build's summary goes to stderr, nothing to stdout."""
    out, _ = scenario
    capsys.readouterr()
    db = ensure_database(out, out=tmp_path / "again.sqlite", progress=False)
    got = capsys.readouterr()
    assert db.is_file() and got.out == "" and "scenes" in got.err
