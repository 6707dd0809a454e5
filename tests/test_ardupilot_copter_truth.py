"""The companion on the real ArduCopter 4.7 firmware, truth-driven (:mod:`sitl.ardupilot_copter_truth`;
SITL binaries in ``../shared/tools/ardupilot-sitl``, or ``$SCENEFIX_ARDUPILOT_BIN``, skipped with the
reason when absent): issue #21's "truth-driven (SITL's JSON physics backend replays the scenario's
trajectories in lock-step ...: the EKF3 fuses our stream while the vehicle moves exactly like the
rendered one)", for the UAV. The replay's physics is checked against Newton (the firmware's IMU must
agree with the trajectory it is told), then one short run on the real binary."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from shared.geometry.rotations import R_ned_from_body_euler
from shared.geometry.units import GRAVITY_MPS2
from sitl.ardupilot import find_ardupilot_bin
from sitl.ardupilot_copter_truth import CopterReplay, CopterTruthPhysics, climb_profile

BIN = find_ardupilot_bin()
REASON = ("ArduPilot SITL binaries not found (../shared/tools/ardupilot-sitl/bin or $SCENEFIX_ARDUPILOT_BIN): "
          "the real-firmware tests need them")


@pytest.mark.parametrize("end_rate_mps", [0.0, 0.134, -0.5])
def test_climb_profile_starts_at_rest_and_joins_the_scenario_without_a_step(end_rate_mps):
    h_m, climb_s = 40.0, 10.0
    tau = np.linspace(0.0, 1.0, 20001)
    h, v, a = (np.array(x) for x in zip(*(climb_profile(float(u), h_m, climb_s, end_rate_mps) for u in tau),
                                          strict=True))
    assert h[0] == 0.0 and v[0] == 0.0 and a[0] == 0.0  # from the ground, at rest
    assert abs(h[-1] - h_m) < 1e-9 and abs(v[-1] - end_rate_mps) < 1e-9 and abs(a[-1]) < 1e-9  # the join
    dt = climb_s / (len(tau) - 1)
    trapezoid = lambda y: float(np.sum(y[1:] + y[:-1]) * dt / 2)  # noqa: E731
    assert abs(trapezoid(v) - h_m) < 1e-6  # the climb rate integrates to the height
    assert abs(trapezoid(a) - end_rate_mps) < 1e-6  # and the acceleration to the rate
    if end_rate_mps == 0.0:
        assert abs(v.max() - 1.875 * h_m / climb_s) < 1e-6  # the minimum-jerk peak rate, closed form


@pytest.fixture(scope="module")
def physics():
    from sitl.trajectory import simulate_truth
    from sitl.world import generate_world

    world = generate_world(0, "street")
    truth = simulate_truth(world, 30.0, 40.0, 0)
    p = CopterTruthPhysics(truth, world.origin, 0, climb_s=10.0)  # port 0: any free one, nothing is sent
    p.close()
    p.origin = world.origin
    return p


def _R(state):
    return R_ned_from_body_euler(*state["attitude"])


@pytest.mark.parametrize("t_s", [-25.0, -8.0, -5.0, -1.5, -0.01, 0.01, 2.0, 7.3, 13.0, 21.7, 28.0])
def test_replayed_imu_agrees_with_the_replayed_motion(physics, t_s):
    """What the JSON backend is told at ``t_s`` (scenario time; before 0 standing and climbing, either side
    of the join: at the join itself the body rates step, from the climb's none to the scenario's first):
    the specific force it gives the firmware's IMU equals the central difference of the velocity minus
    gravity, turned into the body; the gyro is the attitude's rate (R^T dR/dt); the velocity is
    the position's rate (to SITL's sphere: its north and east are WGS84's scaled by < 0.4 %). A frame
    mix-up (ENU for NED, a sign, an axis) fails here, as the firmware's EKF would."""
    dt = 0.005
    a, b, c = physics.state(t_s - dt), physics.state(t_s), physics.state(t_s + dt)
    v_fd = (np.array(c["position"]) - np.array(a["position"])) / (2 * dt)
    np.testing.assert_allclose(v_fd, b["velocity"], rtol=0.005, atol=0.02)
    acc_ned = (np.array(c["velocity"]) - np.array(a["velocity"])) / (2 * dt)
    f_body = _R(b).T @ (acc_ned - np.array([0.0, 0.0, GRAVITY_MPS2]))
    np.testing.assert_allclose(f_body, b["imu"]["accel_body"], atol=0.08)
    omega = _R(b).T @ (_R(c) - _R(a)) / (2 * dt)
    np.testing.assert_allclose([omega[2, 1], omega[0, 2], omega[1, 0]], b["imu"]["gyro"], atol=0.02)


def test_replay_starts_standing_at_home_and_ends_the_climb_at_the_scenarios_start(physics):
    tr = physics.truth
    stand, top, start = physics.state(-math.inf), physics.state(-1e-9), physics.state(0.0)
    assert stand["position"] == [0.0, 0.0, 0.0] and stand["velocity"] == [0.0, 0.0, 0.0]
    np.testing.assert_allclose(top["position"], [0.0, 0.0, -tr.uav_pos_enu[0, 2]], atol=1e-6)
    # over home to 1 mm (40 m up along the origin's vertical is 0.3 mm off home's own, 50 m away)
    np.testing.assert_allclose(start["position"], [0.0, 0.0, -tr.uav_pos_enu[0, 2]], atol=1e-3)
    np.testing.assert_allclose(top["velocity"], start["velocity"], atol=1e-6)  # no step at the join


@pytest.mark.parametrize("t_s", [4.0, 17.5, 29.0])
def test_sitl_reads_the_replayed_position_back_as_the_wgs84_truth(physics, t_s):
    """SITL's GPS and SIM_STATE come from the JSON position by ``Location::offset`` (ArduPilot's sphere, R
    = 6378100 m: lat += north / R, lon += east / (R cos lat)); pymap3d's WGS84 for the truth. Read back that
    way, the position is the truth's lat/lon to 1 mm (a flat ENU offset would be 0.1-0.4 m off here). The formula
    is ArduPilot's as read (newer versions take the longitude scale at the mid latitude: a millimetre here);
    the binary's own read-back is :func:`test_sitl_puts_the_replayed_uav_where_the_truth_is`."""
    from shared.geometry.geodesy import geodetic_from_enu

    tr = physics.truth
    k = int(round(t_s / physics.dt_s))
    north, east, _ = physics.state(float(tr.t_s[k]))["position"]
    R = 6378100.0
    lat = physics.home_lat_deg + math.degrees(north / R)
    lon = physics.home_lon_deg + math.degrees(east / (R * math.cos(math.radians(physics.home_lat_deg))))
    lat_t, lon_t, _ = geodetic_from_enu(tr.uav_pos_enu[k], physics.origin)
    m_per_deg = math.pi / 180 * R
    assert abs(lat - lat_t) * m_per_deg < 1e-3
    assert abs(lon - lon_t) * m_per_deg * math.cos(math.radians(lat_t)) < 1e-3


@pytest.mark.parametrize("bad", [dict(duration_s=0.0), dict(track_s=70.0), dict(min_stand_s=-1.0),
                                 dict(min_stand_s=130.0),
                                 dict(climb_s=math.nan), dict(stop_after="landed"), dict(wall_timeout_s=math.inf)])
def test_replay_settings_are_checked(bad):
    with pytest.raises(ValueError):
        CopterReplay(**bad)


def test_the_command_refuses_truth_driven_with_firmware_flown(tmp_path, capsys):
    from sitl.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["ardupilot", "--vehicle", "rover", "--truth-driven", "--firmware-flown", "--out", str(tmp_path)])
    assert exc.value.code == 2 and "--truth-driven excludes --firmware-flown" in capsys.readouterr().err


@pytest.fixture(scope="module")
def replay_run(tmp_path_factory):
    if BIN is None or not (BIN / "arducopter").is_file():
        pytest.skip(REASON)
    from sitl.ardupilot_copter_truth import run_copter_truth

    out = tmp_path_factory.mktemp("ardupilot_copter_truth")
    # the command's replay cut short: 10 s (not 15) of tracking with the UAV's own GPS, then 12 s on ours
    result = run_copter_truth(out, BIN, replay=CopterReplay(track_s=10.0, settle_s=12.0, stop_after="accepted",
                                                            wall_timeout_s=300.0))
    return out, result


@pytest.mark.skipif(BIN is None, reason=REASON)
def test_arducopter_fuses_the_companions_feed_while_it_moves_like_the_rendered_uav(replay_run):
    out, result = replay_run
    m, summary = result["ardupilot"], result["summary"]
    why = json.dumps({"flight": {k: v for k, v in m.items() if k not in ("params", "extra_params")},
                      "summary": {k: v for k, v in summary.items() if k != "statustext"}}, default=str)[:3000]
    # the UAV's own receiver gone at the cut (GPS2 without a fix within 1 s, never back), our GPS_INPUT a
    # 3-D fix in GPS_RAW_INT within 5 s (measured 1.69-1.79 s: the role switch waits 1 s of no fix)
    assert m["gps2_lost_s"] is not None and m["gps2_lost_s"] < 1.0 and not m["gps2_3d_after_cut"], why
    assert m["gps1_first_3d_fix_s"] is not None and m["gps1_first_3d_fix_s"] < 5.0, why
    assert m["gps1_reports_3d"] > 40 and m["gps1_echo_share"] == 1.0, why
    # from 7.1 s after the cut only our feed can give EKF3 a position (the control: it loses it then, see
    # tests/test_ardupilot_copter.py): every report accepts one, no failsafe
    assert m["ekf_reports_on_ours"] > 40 and m["ekf_kept_share"] == 1.0 and not m["failsafe_texts"], why
    # the copter moved as the rendered one: the scenario's UAV flies 0.5-7 m/s over the driving ground
    # vehicle; the autopilot's own position against the replayed truth (measured 0.18-0.26 m median, at most
    # 0.33 m, in this run; 0.33 m median at GPS1_DELAY_MS 0) and ours (0.20-0.23 m) within the 3 m
    assert m["autopilot_median_error_m"] < 1.5 and m["autopilot_max_error_m"] < 3.0, why
    uav = result["uav"]
    assert uav["autopilot_kept_share"] == 1.0, uav  # every EKF report from the cut on
    assert uav["median_error_m"] < 1.0 and uav["fix_share"] > 0.8 and result["conformance"]["uav"], \
        json.dumps({"uav": uav, "violations": result["violations"]["uav"][:5]}, default=str)
    # the claim is honest here too (a consistent one: median 0.83, ~2 % beyond twice)
    assert uav["error_over_accuracy_median"] <= 1.0 and uav["beyond_2x_accuracy_share"] <= 0.05, uav
    # lock-step: the companion saw every frame asked for (5 /s of the firmware's time, whatever the load)
    assert summary["frames_per_s"] > 4.9, why
    assert (out / "ardupilot.png").is_file() and (out / "scenario" / "truth.csv").is_file()


@pytest.mark.skipif(BIN is None, reason=REASON)
def test_the_camera_looks_through_the_firmwares_gimbal_at_the_ground_vehicle(replay_run):
    """The frames are rendered through the real mount's servo outputs, which only the companion's
    commands turn: where the ground vehicle's roof marker truly was in them (640 x 360 px)."""
    out, result = replay_run
    s = result["summary"]
    why = json.dumps({k: s[k] for k in ("marker_acquired_s", "marker_in_view_share_after", "marker_in_view_share",
                                        "marker_off_centre_px_median", "marker_off_centre_px_p95")})
    # the mount starts at its default pointing; the companion takes it and finds the vehicle in ~2 s
    # (measured 2.2 s: the first 11 of 111 frames), then keeps it in view, a few px off the centre (median
    # 2.2-3.5 px, p95 36-37 px measured; the frame is 640 x 360)
    assert s["marker_acquired_s"] is not None and s["marker_acquired_s"] < 4.0, why
    assert s["marker_in_view_share_after"] > 0.98 and s["marker_off_centre_px_median"] < 20.0, why
    import csv

    rows = list(csv.DictReader((out / "scenario" / "truth.csv").open()))
    pitch = np.array([float(r["gimbal_pitch_rad"]) for r in rows], float)
    aimed = pitch[np.isfinite(pitch)]  # the truth's gimbal columns are the mount's while the companion ran
    assert aimed.size > 1000 and np.median(aimed) < -math.radians(45), np.median(aimed)


@pytest.mark.skipif(BIN is None, reason=REASON)
def test_evaluate_reads_the_replay_run(replay_run, capsys):
    from sitl.cli import main

    out, result = replay_run
    assert main(["evaluate", str(out), "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    for key in ("median_error_m", "fix_share", "autopilot_accepted", "autopilot_accept_s", "autopilot_median_error_m"):
        assert rec["uav"][key] == result["uav"][key]


@pytest.mark.skipif(BIN is None, reason=REASON)
def test_sitl_puts_the_replayed_uav_where_the_truth_is(replay_run):
    """SIM_STATE, where the real SITL itself puts the UAV it is told (its simulated GPS2 reads it), against
    the replayed WGS84 truth at the same physics time, over the flight (up to ~40 m from home). The monitor
    stamps each SIM_STATE at the physics step it is read (2.5 ms steps, up to 7 m/s): within 0.1 m."""
    from shared.geometry.geodesy import enu_from_geodetic
    from sitl.evaluate import read_tlog, read_truth
    from sitl.telemetry import EPOCH_UNIX_US

    out, _ = replay_run
    origin, _, truth = read_truth(out / "scenario")
    t0 = json.loads((out / "run.json").read_text())["summary"]["t0_s"]
    errs, far = [], []
    for t, _, f in read_tlog(out / "uav_ardupilot.tlog", EPOCH_UNIX_US, ("SIM_STATE",)):
        if not t0 + 1.0 <= t <= truth.t_s[-1] - 1.0:
            continue
        lat = f["lat_int"] * 1e-7 if f.get("lat_int") else f["lat"]
        lon = f["lon_int"] * 1e-7 if f.get("lon_int") else f["lon"]
        e, n, _ = enu_from_geodetic(lat, lon, origin.alt_m, origin)
        errs.append(float(np.hypot(*(np.array([n, e], float) - truth.at("uav", t)))))
        far.append(float(np.hypot(*(truth.at("uav", t) - truth.at("uav", t0)))))
    assert len(errs) > 100 and max(far) > 15.0, (len(errs), max(far, default=0.0))
    assert float(np.median(errs)) < 0.05 and max(errs) < 0.1, (np.median(errs), max(errs))
