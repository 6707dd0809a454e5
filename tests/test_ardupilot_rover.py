"""scenefix-ground on the real ArduRover 4.7 firmware, *firmware-flown* (:mod:`sitl.ardupilot_rover`;
SITL binaries in ``../shared/tools/ardupilot-sitl``, or ``$SCENEFIX_ARDUPILOT_BIN``; skipped with the
reason when they are absent): issue #21, "firmware-flown (SITL's own physics; the rover drives a route in
GUIDED/AUTO ... frames rendered at the pose SITL reports)".

SITL's own rover physics and controllers drive; the rover has no GPS receiver, GPS1 is our GPS_INPUT.
It stands at the route's first stop (the camera head sweeping) until EKF3 takes our position, then
drives its AUTO mission along the lane to the next stop (72 m). Measured, this machine, the suite's
drive below (``legs=1``; 2026-12-21, with the camera's IMU at 200 Hz; 9 starts, 3 drives): EKF3 took
our position 13.1-13.5 s after the ground process started in 8 of 9 (27.4 s in one) and kept it in
every report; the autopilot's own position 0.71-1.22 m median off the truth (p95 2.4-3.9 m); at rest
2.4-3.9 m from the stop; our fix 0.55-0.64 m median, error / claim 0.40-0.50, 0-0.5 % beyond twice the
claim; our velocity 11.6-16.7 % beyond twice its claim (braking, reversing). In the suite under load
(one run) the start took 56.4 s and our position claim was over-confident after the long stand that
followed (27 % beyond twice the claim: an xfail below). The next session (4 drives, with the velocity
carried to the present, repeated views of one photo not fused as new, the odometer's sideways speed):
EKF3 took our position 19.5-19.8 s after the start, the old code too (with the scene stage on every frame,
the command's default, three drives gave 13.1 s: the 13.1-13.5 s above match that setting, not this test's
every 2nd frame), the autopilot 0.25-0.90 m median off, at rest 0.5-1.2 m from the stop, our fix 0.31-0.37 m
median, 0 % beyond twice the claim, our velocity 0.3-2.3 % (then 0.5-7.8 % in four drives and CI's 5.9 %, 0-1.0 %
in three after the depth odometer's mends: the velocity claim's test below; our fix then 0.36-0.68 m median, 0.30-0.55 m
with each odometer reading gated on its own noise).
"""

from __future__ import annotations

import json
import math
import re
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sitl.ardupilot import find_ardupilot_bin
from sitl.ardupilot_copter import FirmwareState
from sitl.ardupilot_rover import CameraHead, FirmwareGroundCamera, RoverDrive, head_imu, route_targets

BIN = find_ardupilot_bin()
REASON = ("ArduPilot SITL binaries not found (../shared/tools/ardupilot-sitl/bin or $SCENEFIX_ARDUPILOT_BIN): "
          "the real-firmware tests need them")


def test_head_imu_is_the_body_turned_by_the_pan():
    """The head's specific force and rates against scipy: f_head = Rz(pan)^T f_body, and the head's
    angular rate is read off its attitude R_ned_from_head(t) = R_ned_from_body(t) Rz(pan(t)) by a
    central difference (omega^ = R^T dR/dt), for a body rolling, pitching and yawing at once."""
    rng = np.random.default_rng(4)
    for _ in range(20):
        eul0 = rng.uniform(-0.3, 0.3, 3)
        eul_rate = rng.uniform(-0.5, 0.5, 3)
        pan0, pan_rate = rng.uniform(-1.0, 1.0), rng.uniform(-0.8, 0.8)
        f_body = rng.normal(0.0, 3.0, 3) + np.array([0.0, 0.0, -9.8])

        def R_body(t, eul0=eul0, eul_rate=eul_rate):
            r, p, y = eul0 + eul_rate * t
            return Rotation.from_euler("ZYX", [y, p, r]).as_matrix()

        def R_head(t, pan0=pan0, pan_rate=pan_rate):
            return R_body(t) @ Rotation.from_euler("z", pan0 + pan_rate * t).as_matrix()

        h = 1e-5
        W_body = R_body(0).T @ (R_body(h) - R_body(-h)) / (2 * h)
        omega_body = np.array([W_body[2, 1], W_body[0, 2], W_body[1, 0]])
        W = R_head(0).T @ (R_head(h) - R_head(-h)) / (2 * h)
        want_w = np.array([W[2, 1], W[0, 2], W[1, 0]])
        want_f = Rotation.from_euler("z", pan0).inv().apply(f_body)
        f, w = head_imu(f_body, omega_body, pan0, pan_rate)
        np.testing.assert_allclose(f, want_f, atol=1e-12)
        np.testing.assert_allclose(w, want_w, atol=1e-7)


def test_the_head_sweeps_left_then_right_and_rests_between():
    """The sweep (the scenario's, :func:`sitl.trajectory.pan_sweep`): 0 at both ends and at half time,
    left (negative) first, extremes +-60 deg; its rate is the derivative of its pan; straight ahead
    outside a sweep, and a later sweep is the one that counts."""
    head = CameraHead(7.0)
    head.sweep(10.0)
    t = np.linspace(10.0, 17.0 - 1e-9, 7001)
    pan = np.array([head.pan(x)[0] for x in t])
    rate = np.array([head.pan(x)[1] for x in t])
    assert abs(pan[0]) < 1e-12 and abs(head.pan(13.5)[0]) < 1e-12 and abs(pan[-1]) < 1e-6
    assert pan[:3000].max() <= 1e-12 and pan[3600:].min() >= -1e-12  # left, then right
    assert math.degrees(pan.min()) == pytest.approx(-60.0, abs=0.01)
    assert math.degrees(pan.max()) == pytest.approx(60.0, abs=0.01)
    np.testing.assert_allclose(np.gradient(pan, t)[5:-5], rate[5:-5], atol=2e-4)
    assert head.pan(9.99) == (0.0, 0.0) and head.pan(17.0) == (0.0, 0.0) and not head.busy(17.0)
    head.sweep(20.0)
    assert head.busy(21.0) and head.pan(21.0) == head.pan(11.0)


def test_route_targets_follow_the_lane_to_the_stop():
    """The mission's waypoints lie on the scenario's lane (:class:`sitl.trajectory.RoutePath`), the
    last one the stop itself, also across the loop's start (arc length wraps); the polyline through
    them from the start stays within the sagitta of a 5 m chord on the corners' 6 m arcs
    (6 (1 - cos(5 / 12)) = 0.51 m) of the lane, and a straight is one leg (no waypoint inside it)."""
    from sitl.trajectory import RoutePath
    from sitl.world import generate_world

    path = RoutePath(generate_world(0, "street").route_nodes_en_m)
    n = len(path.stop_s)
    dense, _, _ = path.eval(np.linspace(0.0, path.length_m, 40001))
    for a, b in [(0, 1), (n - 1, 0)]:
        pts = route_targets(path, float(path.stop_s[a]), float(path.stop_s[b]), 5.0)
        stop, _, _ = path.eval(float(path.stop_s[b]))
        np.testing.assert_allclose(pts[-1], stop[0], atol=1e-9)
        start, _, _ = path.eval(float(path.stop_s[a]))
        poly = np.vstack([start, pts])
        along = np.vstack([p0 + f * (p1 - p0) for p0, p1 in zip(poly, poly[1:], strict=False)
                           for f in np.linspace(0.0, 1.0, 21)])
        off_lane = [float(np.min(np.linalg.norm(dense - p, axis=1))) for p in along]
        assert max(off_lane) < 6.0 * (1.0 - math.cos(5.0 / 12.0)) + 1e-3, max(off_lane)
        gaps = np.linalg.norm(np.diff(poly, axis=0), axis=1)
        assert len(pts) <= 12 and gaps.max() > 20.0  # a few on a corner (if any), the straights whole


def test_the_live_camera_is_the_scenarios_camera_at_the_pose_sitl_reports():
    """:class:`FirmwareGroundCamera` at SIM_STATE's pose is the scenario's ground camera
    (:func:`sitl.scenario.ground_camera_pose`: the head ``CAMERA_HEIGHT_M`` up, yawed by the pan) at the
    same truth sample, mid-sweep; a frame is due every 1/fps s of firmware time and carries the IMU
    samples up to it, a repeated SIM_STATE time is dropped, and the rest go with the next frame."""
    from shared.geometry.geodesy import geodetic_from_enu
    from sitl.scenario import ground_camera_pose
    from sitl.trajectory import simulate_truth
    from sitl.world import generate_world

    world = generate_world(0, "street")
    truth = simulate_truth(world, 10.0, 40.0, 0)
    k = 500  # 2.5 s into the first stop's dwell (the scenario starts with one): the head 58 deg left
    assert truth.ground_stopped[k] and abs(truth.ground_pan_rad[k]) > 0.3
    e, n, _ = truth.ground_pos_enu[k]
    lat, lon, alt = geodetic_from_enu([e, n, 0.0], world.origin)
    state = FirmwareState(t_s=float(truth.t_s[k]))
    state.sim = {"lat_deg": float(lat), "lon_deg": float(lon), "alt_m": float(alt), "roll_rad": 0.0, "pitch_rad": 0.0,
                 "yaw_rad": float(truth.ground_yaw_rad[k]), "vel_ned_mps": (0.0, 0.0, 0.0),
                 "f_body_mps2": (0.0, 0.0, -9.80665), "omega_body_rad_s": (0.0, 0.0, 0.0)}
    head = CameraHead(7.0)
    head.sweep(0.0)  # the scenario's first dwell starts at 0
    assets = SimpleNamespace(ground_renderer=_Renderer())
    cam = FirmwareGroundCamera(SimpleNamespace(state=state), assets, world.origin, head, fps=5.0, seed=0)
    want = ground_camera_pose(truth, k)
    got = cam.pose()
    np.testing.assert_allclose(got.position_enu_m, want.position_enu_m, atol=1e-6)
    assert math.remainder(got.yaw_rad - want.yaw_rad, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    assert got.pitch_rad == pytest.approx(0.0, abs=1e-12) and got.roll_rad == pytest.approx(0.0, abs=1e-12)
    # the IMU at 200 Hz between SIM_STATEs (50 Hz), the head's pan rate at each sample's own time, the
    # frame closed with a sample at its own time; what comes after it goes with the next frame
    t0 = state.t_s
    for j in range(10):
        cam.push_imu(t0 - 0.2 + 0.02 * j, state.sim)  # the first one sample, then 4 per 20 ms
    cam.push_imu(t0 - 0.02, state.sim)  # the same time again: nothing
    assert cam.imu_samples == 1 + 9 * 4
    cam.push_imu(t0 + 0.1, state.sim)
    assert cam.imu_samples == 37 + 24
    cam.enabled, cam.next_s = True, t0
    frame = cam.read(0.1)
    assert frame is not None and frame.t_s == t0 and cam.next_s == pytest.approx(t0 + 0.2)
    assert len(frame.imu) == 2 * 41 and frame.imu[-1].t_s == pytest.approx(t0)
    gyro = [s for s in frame.imu if s.kind == "gyro"]
    for s in frame.imu:  # the scenario's pan rate at each sample's time, + the IMU's bias and white noise
        j = int(round(s.t_s / 0.005))
        assert s.t_s == pytest.approx(j * 0.005, abs=1e-9)
        if s.kind == "gyro":
            got_z = s.value_frd[2] - cam.gyro_bias[2]
            assert got_z == pytest.approx(truth.ground_pan_rate_rad_s[j], abs=5 * cam.noise.gyro_sigma_rad_s)
        else:
            np.testing.assert_allclose(np.asarray(s.value_frd) - cam.accel_bias, truth.ground_f_body[j],
                                       atol=5 * cam.noise.accel_sigma_mps2)
    # what a depth odometer integrates between two frames (each rate over the interval ending at its
    # sample, as ground.odometry does) is the head's turn: the scenario's pan 0.2 s apart
    ts = np.array([s.t_s for s in gyro])
    turned = float(np.sum((np.array([s.value_frd[2] for s in gyro[1:]]) - cam.gyro_bias[2]) * np.diff(ts)))
    want = truth.ground_pan_rad[k] - truth.ground_pan_rad[k - 40]
    assert turned == pytest.approx(want, abs=2e-3) and abs(want) > 0.02
    assert cam.read(0.01) is None  # the next frame is 0.2 s of firmware time away
    state.t_s = t0 + 0.2
    frame = cam.read(0.1)
    assert len(frame.imu) == 2 * 40 and frame.imu[0].t_s == pytest.approx(t0 + 0.005)
    assert frame.imu[-1].t_s == pytest.approx(t0 + 0.2)


class _Renderer:
    """The render's shape only (the renderer itself is sitl.render's, tested there)."""

    def render(self, pose, intr, *a, **kw):
        return SimpleNamespace(colour_bgr=np.zeros((intr.height_px, intr.width_px, 3), np.uint8),
                               depth_m=np.full((intr.height_px, intr.width_px), 5.0))


def test_firmware_flown_is_the_rovers_and_drives_its_own_route(capsys):
    from sitl.cli import main

    for argv in (["--vehicle", "copter", "--firmware-flown"], ["--firmware-flown", "--scenario", "x"]):
        with pytest.raises(SystemExit) as exc:
            main(["ardupilot", "--out", "unused", *argv])
        assert exc.value.code == 2 and "--firmware-flown is the rover's" in capsys.readouterr().err


def test_the_mission_goes_up_as_the_firmware_asks_and_its_verdict_counts():
    """:class:`MissionUpload` against the protocol's order: MISSION_COUNT (items + home), then each
    MISSION_ITEM_INT for the seq asked (0 = home, where the vehicle is; the route's items after, their
    hold times in param1), until the MISSION_ACK; a refusal is a refusal, REACHED items are kept; the
    count is sent again only while nothing was asked."""
    from sitl.ardupilot_rover import MissionUpload

    sent = []
    mav = SimpleNamespace(mission_count_send=lambda *a: sent.append(("count", a)),
                          mission_item_int_send=lambda *a: sent.append(("item", a)))
    state = FirmwareState(sim={"lat_deg": 32.06, "lon_deg": 118.79})
    monitor = SimpleNamespace(conn=SimpleNamespace(mav=mav), sysid=2, state=state)

    def msg(kind, **f):
        return SimpleNamespace(get_type=lambda: kind, **f)

    up = MissionUpload(monitor, [(32.0601, 118.7901, 0.0), (32.0602, 118.7902, 7.0)])
    up.tick(0.0)
    up.tick(1.0)  # within 2 s: not again
    assert sent == [("count", (2, 1, 3, 0))]
    for seq in (0, 2, 1):
        up.take(msg("MISSION_REQUEST_INT", seq=seq), 0.0)
    up.take(msg("MISSION_REQUEST_INT", seq=3), 0.0)  # beyond the list: nothing
    items = {a[2]: a for kind, a in sent if kind == "item"}
    assert sorted(items) == [0, 1, 2]
    assert items[0][11:13] == (320600000, 1187900000) and items[2][7] == 7.0 and items[1][7] == 0.0
    assert items[2][11:13] == (320602000, 1187902000) and all(a[4] == 16 for a in items.values())  # NAV_WAYPOINT
    up.tick(5.0)
    assert sum(kind == "count" for kind, _ in sent) == 1  # asked for: no second count
    assert up.accepted is None
    up.take(msg("MISSION_ACK", type=0), 1.0)
    up.take(msg("MISSION_ITEM_REACHED", seq=2), 9.0)
    assert up.accepted is True and up.reached == [(9.0, 2)]
    refused = MissionUpload(monitor, [(32.0, 118.0, 0.0)])
    refused.tick(0.0)
    refused.take(msg("MISSION_REQUEST_INT", seq=0), 0.0)
    refused.take(msg("MISSION_ACK", type=4), 0.0)  # MAV_MISSION_NO_SPACE
    assert refused.accepted is False and refused.result == 4
    # out of sequence (a pair run on a busy machine, the firmware at SIM_SPEEDUP 10): uploaded again, from
    # the count, up to MISSION_RETRIES times; then it is the verdict
    sent.clear()
    again = MissionUpload(monitor, [(32.0, 118.0, 0.0)])
    for k in range(4):
        again.tick(10.0 * k)
        again.take(msg("MISSION_REQUEST_INT", seq=0), 10.0 * k)
        again.take(msg("MISSION_ACK", type=13), 10.0 * k)  # MAV_MISSION_INVALID_SEQUENCE
        assert again.accepted is (None if k < 3 else False)
    assert sum(kind == "count" for kind, _ in sent) == 4 and again.retries == 3 and again.result == 13


def test_a_drive_that_cannot_be_flown_is_refused_before_anything_starts():
    for bad in ({"legs": 0}, {"dwell_s": 6.5}, {"point_spacing_m": 0.0}, {"stop_after": "landed"},
                {"min_stand_s": -1.0}, {"min_stand_s": math.nan},
                {"vision_speedup": -1.0}, {"wall_timeout_s": math.inf}, {"min_boot_s": math.nan}):
        with pytest.raises(ValueError):
            RoverDrive(**bad)


@pytest.fixture(scope="module")
def rover_run(tmp_path_factory):
    if BIN is None:
        pytest.skip(REASON)
    from sitl.ardupilot_rover import run_rover_flown

    out = tmp_path_factory.mktemp("ardupilot_rover")
    # one leg (72 m, a corner), at most real time; the scene stages on every 2nd frame (the UAV's cross
    # fixes carry the rest), as the truth-driven rover's test: the suite's time budget
    result = run_rover_flown(out, BIN, drive=RoverDrive(legs=1, vision_speedup=1.0),
                             overrides=["scene.every_n_frames=2"])
    return out, result


@pytest.mark.skipif(BIN is None, reason=REASON)
def test_ardurover_drives_its_auto_mission_on_scenefix_grounds_position_alone(rover_run):
    from sitl.ardupilot import ekf_accepts
    from sitl.evaluate import FIRMWARE_TYPES, read_tlog, read_truth

    out, result = rover_run
    m, g, summary = result["ardupilot"], result["ground"], result["summary"]
    why = json.dumps({"drive": {k: v for k, v in m.items() if k not in ("params", "extra_params")},
                      "summary": {k: v for k, v in summary.items() if k != "statustext"}}, default=str)[:3000]
    # accepted standing (no other position source exists: the rover has no GPS receiver), within the
    # harness's 90 s, kept to the end: EKF3 needs 10 s of our 3-D fix, which comes once the standing
    # confirmation has confirmed the start; how soon is the xfail below (13.1-13.5 s in 8 of 9 runs alone,
    # 27.4 s in one; 56.4 s in the suite under load)
    assert g["autopilot_accepted"], why
    assert m["ekf_kept_share"] == 1.0 and g["autopilot_kept_share"] == 1.0, why
    assert m["armed"] and not m["failsafe_texts"], why
    # it drove the leg on it, in AUTO, and came to rest at the stop (the truth's distance: its own position's
    # error plus Rover's arrival radius, WP_RADIUS 3 m, measured 1.8-4.1 m in eight drives)
    assert m["stops_reached"] == 1 and m["driven_on_ours_m"] > 50.0, why
    assert m["stop_miss_m"][0] < 3.0 + g["autopilot_p95_error_m"], why
    origin, epoch_us, truth = read_truth(out / "scenario")
    fw = read_tlog(out / "ground_ardupilot.tlog", epoch_us, FIRMWARE_TYPES)
    t_accept = summary["events_s"]["accepted_s"]
    moving = [t for t, k, f in fw if k == "EKF_STATUS_REPORT" and t >= t_accept and ekf_accepts(int(f["flags"]))
              and float(np.hypot(*(truth.at("ground", t + 0.5) - truth.at("ground", t - 0.5)))) > 2.0]
    assert len(moving) >= 50, why  # >= 5 s of reports while driving at > 2 m/s
    # the autopilot's own position while it uses ours (ArduPilot's autotest asks 25 m; the issue 3 m)
    assert g["autopilot_median_error_m"] < 3.0, why
    # what the ground process sent: a 3-D fix most of the time, honest about its accuracy
    # SITL runs on its own clock: a stall of this harness or of the ground process's threads (a busy
    # machine) is firmware time without an output tick, so a GPS_INPUT gap over 215 ms can come from here
    # (one of 220 ms in one run); it must stay well short of the 4 s the GPS driver waits, and nothing else
    # may be wrong with the stream
    # (the share of fix_type 3 over the whole run depends on how long the start stayed provisional:
    # 0.55-0.93 measured; from the acceptance on, every message was a 3-D fix in every run)
    sent = read_tlog(out / "ground_autopilot.tlog", epoch_us, ("GPS_INPUT",))
    after = [f["fix_type"] for t, _, f in sent if t >= t_accept]
    assert len(after) > 100 and np.mean(np.array(after) >= 3) > 0.95 and g["median_error_m"] < 2.0, why
    gaps = [v for v in result["violations"]["ground"] if "gaps longer than" in v]
    others = [v for v in result["violations"]["ground"] if v not in gaps]
    assert not others and all(int(re.search(r"max (\d+) ms", v).group(1)) < 1000 for v in gaps), \
        result["violations"]["ground"]
    # how honest the claim is: the test below (the position's after a long stand still an xfail)
    # the camera kept up on the firmware's clock (frames at most 1/fps apart, dropped when late)
    assert summary["frames_per_s"] > 0.6 * 5.0, why


@pytest.mark.skipif(BIN is None, reason=REASON)
@pytest.mark.xfail(reason="issue #21, start-up: not met in every run. EKF3 takes our position 10 s after our first "
                          "3-D fix; the ground process's start is provisional (two fixes of one photo, fix_type 2) "
                          "until the standing confirmation (3 agreeing views of the start photo, following the gyro, "
                          "while the odometer says standing). Measured (2026-12-21, firmware-flown, the 200 Hz IMU): "
                          "13.1-13.5 s after the ground process's start in 8 of 9 runs, 27.4 s in one (the odometer's "
                          "standing broken twice in the first sweeps), which matches the scene stage on every frame "
                          "(13.1 s in three drives the next day); with this test's every 2nd frame 19.5-19.8 s in five "
                          "drives (42.0 s once), 56.4 s in the suite under load. Remove this mark when every run "
                          "meets it",
                   strict=False)
def test_ardurover_accepts_within_20_s_of_the_ground_process_start(rover_run):
    _, result = rover_run
    assert result["ground"]["autopilot_accept_s"] < 20.0


@pytest.mark.skipif(BIN is None, reason=REASON)
@pytest.mark.parametrize("what", [pytest.param("", id="position"), pytest.param("speed_", id="velocity")])
def test_the_ground_units_claims_hold_on_the_firmware_flown_rover(rover_run, what):
    """Our GPS_INPUT's error against its claimed accuracy (``evaluate``'s keys): the median under 1 and
    at most 5 % beyond twice the claim, for the position (horiz_accuracy) and the velocity (speed_accuracy).
    The velocity was 11-17 % beyond twice its claim in eight drives (braking, reversing: the state's
    velocity 0.2-0.3 s old, uncarried); carried to the present with the IMU's acceleration and its claim
    widened by the possible change of acceleration (``ekf.max_jerk_mps3``): 0.5-2.3 % in 4 drives
    (2026-12-21, one with a CPU burner beside it; 12.6 % with the old code in the same session). Then CI's
    run gave 5.9 % (stop 32) and four drives here 0.5-7.8 %: after the stop Rover backs 1.2 m onto its
    waypoint at 0.2-0.45 m/s, and the odometer read that as standing (the gyro's pitch bias read as
    motion, the grid's best node leading the fit sideways, the window's mean letting the braking cancel
    the backing), so the zero-velocity updates held us 0.25-0.4 m/s off while claiming 0.11-0.16. With
    the rotation corrected by the image, more than one start for the fit and the last three readings'
    mean (``ground.evidence.STILL_RECENT``), and the odometer's depth noise weighted and its ambiguous
    readings refused: 0-1.0 % in three drives, error / claim 0.27-0.31; each reading then gated on its own
    noise (``ground.speed_fusion``): 0-0.25 % in three, error / claim 0.23-0.31.

    The position's was an xfail until 2026-12-22: in a suite run under load (2026-12-21) the start took 56 s
    and the rover stood 17 s in front of the start's scene, 1.2-1.4 m off claiming 0.4-0.5 m, 27 % beyond
    twice the claim: fixes of one photo from one place fused as new, mended since by
    ``ground.evidence.PhotoPositionMemory``. A long stand measured again (``RoverDrive.min_stand_s`` 60: the
    rover armed 63 s after the ground process's start, 37-43 s after EKF3 took us; two drives beside a
    loaded core): 0 % beyond twice the claim, error / claim 0.73 and 0.91 median; the test's own drive the same
    day 0.16 and 0.48 (0 %)."""
    _, result = rover_run
    g = result["ground"]
    assert g[f"{what}error_over_accuracy_median"] < 1.0 and g[f"{what}beyond_2x_accuracy_share"] <= 0.05


@pytest.mark.skipif(BIN is None, reason=REASON)
def test_evaluate_and_the_report_of_the_firmware_flown_rover(rover_run, capsys):
    from sitl.cli import main

    out, _ = rover_run
    assert main(["evaluate", str(out), "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    for key in ("autopilot_accepted", "autopilot_accept_s", "autopilot_median_error_m"):
        assert key in rec["ground"]
    assert rec["ground"]["autopilot_accepted"] is True
    run = json.loads((out / "run.json").read_text())
    assert run["ardupilot"]["ground"]["mode"].startswith("firmware-flown")
    assert (out / "ardupilot.png").is_file() or pytest.importorskip("matplotlib") is None
