"""The companion on the real ArduCopter 4.7 firmware (SITL binaries in ``../shared/tools/ardupilot-sitl``,
or ``$SCENEFIX_ARDUPILOT_BIN``; skipped with the reason when they are absent): issue #21, "ArduCopter
accepts the companion's feed after its own GPS is switched off and completes a GUIDED move and RTL on
it" (ArduPilot's own GPS_INPUT autotest asks a fix within 60 s and 25 m; we ask 3 m).

Firmware-flown (:mod:`sitl.ardupilot_copter`): SITL's own quad physics, the firmware's own
controllers; the real CompanionApp on serial 1 sees the world rendered at the SIM_STATE pose through
the real servo mount's joints. The copter takes off on its own GPS (GPS2), the GPS is cut at 40 m,
then a GUIDED waypoint 20 m east and RTL. The control run (the same flight with the companion's
output off, ``output.mode = "none"``): EKF3 lost its position 7.3 s after the cut (flags 831 -> 37)
and "EKF Failsafe: changed to LAND Mode" came at 8.1 s, so a report accepting a horizontal
position from 7.1 s after the cut on is our feed's doing. The measured ranges below are of the 40 m flight
of ``scenefix-sitl ardupilot --vehicle copter`` (five runs).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from shared.geometry.rotations import R_ned_from_body_euler, euler_from_quat
from shared.mavlink.gimbal_models import servo_joint_quaternion
from sitl.ardupilot import find_ardupilot_bin
from sitl.ardupilot_copter import CopterFlight, FirmwareCamera, FirmwareState, servo_angle_deg

BIN = find_ardupilot_bin()
REASON = ("ArduPilot SITL binaries not found (../shared/tools/ardupilot-sitl/bin or $SCENEFIX_ARDUPILOT_BIN): "
          "the real-firmware tests need them")
MOUNT = {"MNT1_YAW_MIN": -180.0, "MNT1_YAW_MAX": 180.0, "MNT1_PITCH_MIN": -90.0, "MNT1_PITCH_MAX": 20.0,
         "MNT1_ROLL_MIN": -30.0, "MNT1_ROLL_MAX": 30.0}


def test_servo_pwm_is_the_mount_angle_as_srv_channels_maps_it():
    """``SRV_Channels::move_servo``: linear from the angle minimum at SERVOn_MIN (1100 µs) to the
    maximum at SERVOn_MAX (1900 µs), clamped."""
    assert servo_angle_deg(1100, -90, 20) == -90.0 and servo_angle_deg(1900, -90, 20) == 20.0
    assert servo_angle_deg(1500, -180, 180) == 0.0 and servo_angle_deg(1600, -180, 180) == pytest.approx(45.0)
    assert servo_angle_deg(2100, -30, 30) == 30.0 and servo_angle_deg(900, -30, 30) == -30.0


class _Monitor:
    def __init__(self, state):
        self.state = state


def test_the_rendered_camera_is_the_vehicle_turned_by_the_servo_joints():
    """The camera the companion sees: vehicle attitude (SIM_STATE) then yaw -> roll -> pitch joints
    (shared.mavlink.gimbal_models, the servo_joints model the companion reads GIMBAL_DEVICE_ATTITUDE_STATUS
    with). A camera 30 deg right of the nose, 50 deg down, on a copter pitched 15 deg nose-down and
    rolled 20 deg (a hard turn), comes back from its PWMs within their 1 µs steps; the joints in
    yaw -> pitch -> roll order instead would put it 4.6 deg off, without the vehicle's attitude 42+."""
    from shared.geometry.camera import R_GIMBAL_FROM_CAMERA, R_ned_from_camera
    from shared.geometry.geodesy import GeodeticOrigin

    roll_v, pitch_v, yaw_v = math.radians(20.0), math.radians(-15.0), math.radians(60.0)
    want = R_ned_from_body_euler(0.0, math.radians(-50.0), math.radians(90.0))  # earth frame, level horizon
    q = servo_joint_quaternion(want, R_ned_from_body_euler(roll_v, pitch_v, yaw_v))
    roll_j, pitch_j, yaw_j = euler_from_quat(q)

    def pwm(angle_rad, lo, hi):
        return int(round(1100 + (math.degrees(angle_rad) - lo) / (hi - lo) * 800))

    state = FirmwareState(sim={"lat_deg": 32.06, "lon_deg": 118.79, "alt_m": 50.0, "roll_rad": roll_v,
                               "pitch_rad": pitch_v, "yaw_rad": yaw_v, "vel_ned_mps": (0, 0, 0)},
                          pwm={9: pwm(yaw_j, -180, 180), 10: pwm(pitch_j, -90, 20), 11: pwm(roll_j, -30, 30)})
    cam = FirmwareCamera.__new__(FirmwareCamera)
    cam.monitor, cam.mount, cam.origin = _Monitor(state), MOUNT, GeodeticOrigin(32.06, 118.79, 10.0)
    pose = cam.pose()
    got = R_ned_from_camera(pose.yaw_rad, pose.pitch_rad, pose.roll_rad) @ R_GIMBAL_FROM_CAMERA.T
    boresight_err = math.degrees(math.acos(min(1.0, float(got[:, 0] @ want[:, 0]))))
    assert boresight_err < 0.5, boresight_err  # 0.45 deg of yaw per µs is the coarsest joint
    assert pose.position_enu_m[2] == pytest.approx(40.0, abs=1e-6)


@pytest.fixture(scope="module")
def copter_run(tmp_path_factory):
    if BIN is None or not (BIN / "arducopter").is_file():
        pytest.skip(REASON)
    from sitl.ardupilot_copter import run_copter

    out = tmp_path_factory.mktemp("ardupilot_copter")
    # the command's 40 m flight, with 10 s (not 15) of tracking before the cut, 10 s (not 12) on our position
    # before the waypoint and 4 s (not 8) there. Not lower: the final descent is where our fixes are worst
    # (below 6 m the look at the roof marker 8 m away flattens and the height error grows into a bias
    # towards the ground vehicle; from 30 m it reached 2.2 m at 3 m of height once, and the copter landed
    # 7.7 m from home, the EKF timing out on the ground)
    result = run_copter(out, BIN, flight=CopterFlight(track_s=10.0, settle_s=10.0, hold_s=4.0, vision_speedup=3.0,
                                                      wall_timeout_s=400.0))
    return out, result


@pytest.mark.skipif(BIN is None, reason=REASON)
def test_arducopter_takes_the_companions_feed_when_its_own_gps_goes(copter_run):
    out, result = copter_run
    m, summary = result["ardupilot"], result["summary"]
    why = json.dumps({"flight": {k: v for k, v in m.items() if k not in ("params", "extra_params")},
                      "summary": {k: v for k, v in summary.items() if k != "statustext"}}, default=str)[:3000]
    assert m["gps2_lost_s"] is not None and m["gps2_lost_s"] < 1.0 and not m["gps2_3d_after_cut"], why
    # GPS_RAW_INT is GPS1, our GPS_INPUT echoed: a 3-D fix within 5 s of the cut (the role switch takes 1 s)
    assert m["gps1_first_3d_fix_s"] is not None and m["gps1_first_3d_fix_s"] < 5.0, why
    assert m["gps1_reports_3d"] > 100 and m["gps1_echo_share"] == 1.0, why  # each one a position we sent
    # from 7.1 s after the cut only our feed can give EKF3 a position: every report until the final descent
    # is 2 m up (below it the companion's fix turns 2-D, then coasting; after the disarm EKF3 lost the
    # position once, 0.9 s after "Disarming motors" in CI: counted apart, ekf_touchdown_kept_share 0.985)
    assert m["ekf_reports_on_ours"] > 300 and m["ekf_kept_share"] == 1.0 and m["ekf_first_loss_s"] is None, why
    assert not m["failsafe_texts"] and not m["land_mode"], why  # until 2 m up: below, test_arducopter_touchdown_*
    assert summary["frames_per_s"] > 4.0, why  # the companion saw what it should (5 frames/s asked)


@pytest.mark.skipif(BIN is None, reason=REASON)
def test_arducopter_flies_guided_and_rtl_on_the_companions_position(copter_run):
    out, result = copter_run
    m = result["ardupilot"]
    why = json.dumps({k: v for k, v in m.items() if k not in ("params", "extra_params")}, default=str)[:3000]
    # the GUIDED move completed (the firmware's own position within 2 m of the waypoint; how far the truth
    # was from it, the "within 3 m", is test_arducopter_flies_within_3_m_*: 3.05 m once); back
    # home on our position and landed (measured 1.3-2.6 m from home in five kept runs, 3.1 m once, 2.35 m
    # in a run whose EKF failsafed on the ground, below 2 m: then it disarms in LAND, not RTL)
    assert m["guided_leg_s"] < 30.0, why
    assert m["disarmed"] and m["landing_miss_m"] < 5.0, why
    # guards above the worst measured (not the bounds, which are the xfail tests below): the
    # truth at the RTL command 3.05 m from the waypoint at worst in about 30 runs, the autopilot's worst
    # error below 2 m of the descent 9.31 m: a flight far off these fails here
    assert m["waypoint_miss_m"] < 5.0 and m["autopilot_touchdown_max_error_m"] < 12.0, why
    # its own position (GLOBAL_POSITION_INT) against the simulator's truth while only ours fed it: the
    # median in flight within 2 m (six runs: 0.6-1.5 m); the "within 3 m" for the p95 is its
    # own test below, not met in every run yet; so is the last 2 m of the descent, where the looks end
    # and the autopilot coasts on its own (test_arducopter_touchdown_within_5_m)
    assert m["autopilot_median_error_m"] < 2.0, why
    # what the companion sent: the GPS_INPUT stream conforms, its 3-D fixes close to the truth. SITL runs on
    # its own clock: a stall of this harness (a busy machine) is firmware time without a companion tick,
    # so gaps over 215 ms can come from here (Pacer lowers SIM_SPEEDUP then); they must stay short of the
    # 4 s the GPS driver waits, and nothing else may be wrong with the stream
    uav = result["uav"]
    pacing = {k: result["summary"][k] for k in ("speedup_lowest", "speedup_changes", "worst_loop_step_s",
                                                 "frames_per_s")}
    others = [v for v in result["violations"]["uav"] if "gaps longer than" not in v]
    assert not others and uav["median_error_m"] < 1.5 and uav["fix_share"] > 0.8, \
        json.dumps({"uav": uav, "violations": result["violations"]["uav"][:5], "pacing": pacing}, default=str)
    assert result["summary"]["worst_loop_step_s"] < 2.0, pacing
    assert np.isfinite(uav["p95_error_m"]) and (out / "ardupilot.png").is_file()


@pytest.mark.skipif(BIN is None, reason=REASON)
def test_evaluate_reads_the_copter_run(copter_run, capsys):
    from sitl.cli import main

    out, result = copter_run
    assert main(["evaluate", str(out), "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    for key in ("median_error_m", "fix_share", "autopilot_accepted", "autopilot_median_error_m"):
        assert rec["uav"][key] == result["uav"][key]


@pytest.mark.skipif(BIN is None, reason=REASON)
def test_the_companions_fixes_are_on_the_runs_clock_and_their_accuracy_honest(copter_run):
    """SITL boots at the run's epoch (``--start-time``), so the companion keeps its own clock and its
    GPS_INPUT time_usec is the firmware time it was sent at (without it: the host's wall clock, 23 months
    later, and ``evaluate`` took the truth of the end of the flight for each fix). Then the error over the
    claimed horiz_accuracy (a DRMS: a consistent claim gives a median of 0.83 and 1.8 % beyond 2x), this
    flight measured eight times, four with the looks' floor (``noise.look_correlation_s`` 5 s) and four
    without (0 s): median 0.48-0.83 / 0.64-1.05, beyond 2x 0-2.3 % / 2.5-8.6 %; in the final descent
    below 6 m, where the look at the roof flattens, the error over the claim at most 0.35-0.85 / 0.55-2.0
    over all 20 flights of sitl/README.md (40 m and 30 m, the floor on / off; the claim 1.32-1.52 m median /
    0.83-0.91 m, the error at most 0.74-1.50 / 0.54-1.85 m). Beyond 2x
    with the floor in 13 runs of this flight in all: 0-5.9 % (5.9 % once, 5.2 % twice, on a quiet
    machine at the full speedup 3: a few seconds of the RTL leg, as the copter brakes, where the looks
    lag 1-1.3 m and the fix is 1.8-2.1 m off against a claim of 0.8-0.9 m: still over-confident there).
    CI's run of stop 34 (a slower host): 14.3 %; its likely cause, reproduced here: the looks were fused as if
    current, though they reach the UAV EKF after their frame (0.08 s median, 0.18 s p95 here on a quiet
    machine); with each frame's detection 0.1 s (wall) slower they were 0.48 s late and the same flight gave
    12.9 %, our median 0.80 m, p95 1.97 m, the autopilot's p95 9.8 m. Fused where the UAV was when the frame was taken
    (``tests/test_companion_look_delay.py``): 0 % at both speeds (median 0.34-0.43 m, p95 0.74 m, the
    autopilot's p95 1.14 m when slowed)."""
    from sitl.ardupilot_copter import descent_accuracy, look_errors
    from sitl.evaluate import read_tlog
    from sitl.telemetry import EPOCH_UNIX_US

    out, result = copter_run
    stamps = [f["time_usec"] * 1e-6 - EPOCH_UNIX_US * 1e-6 - t
              for t, _, f in read_tlog(out / "uav_autopilot.tlog", EPOCH_UNIX_US, ("GPS_INPUT",)) if f["fix_type"] >= 3]
    assert stamps and abs(float(np.median(stamps))) < 0.5, np.median(stamps)
    uav = result["uav"]
    # the issue's bound (median <= 1.0); measured 0.44-0.83 in 20 flights with the looks' floor
    assert uav["n_accuracy"] > 100 and uav["error_over_accuracy_median"] <= 1.0, uav
    # the bound (<= 5 %); the clock's artefact gave 44 %. Before the velocity's floor 0-5.9 % (braking
    # at the waypoint: error / claim up to 2.05-2.29); with it 0-0.85 % in six flights, at most 1.61-1.76
    assert uav["beyond_2x_accuracy_share"] <= 0.05, uav
    # the velocity's claim (speed_accuracy), the bounds: without the velocity floor
    # (companion.estimates.VELOCITY_FLOOR_SIGMA_MPS) 0.86-1.02 median and 12-17 % beyond 2x in three
    # flights; with it 0.40-0.49 and 0 % in six
    assert uav["n_speed_accuracy"] > 100 and uav["speed_error_over_accuracy_median"] <= 1.0, uav
    assert uav["speed_beyond_2x_accuracy_share"] <= 0.05, uav
    descent = descent_accuracy(out)
    assert descent["n"] > 20 and descent["error_over_claim_max"] < 1.2, descent
    looks = look_errors(out)
    assert looks["n_looks"] > 100 and looks["relative_median_error_m"] < looks["median_error_m"], looks


@pytest.mark.skipif(BIN is None, reason=REASON)
def test_arducopter_flies_within_3_m_p95_on_the_companions_position(copter_run):
    """The issue's bound as it asks it: "within 3 m" of the truth, here the p95 in flight and where the
    GUIDED move ended (the truth at the RTL command against the waypoint).

    An xfail until 2026-12-22: before the looks were fused where the UAV was when their frame was taken
    (``tests/test_companion_look_delay.py``) and ``GPS1_DELAY_MS`` 1, the p95 measured 1.1-3.21 m in about 40
    flights (2.90-3.21 m in four on a quiet machine) and the waypoint 3.05 m off once. Since, this flight
    five times beside a loaded second core (one in ``make test``, four beside a loop of three test files):
    the p95 0.94-1.78 m, the waypoint 0.48-1.47 m off; met too in the four ``make test`` runs of the session
    before since the firmware files run on one worker. Not met in its first run, with two SITLs at once:
    EKF3's yaw went 7.7 deg off after a 1.4 s harness stall (sitl/README.md, the copter's table; not mended).
    A run over 3 m now is a regression, or that stall again."""
    m = copter_run[1]["ardupilot"]
    assert m["autopilot_p95_error_m"] < 3.0 and m["waypoint_miss_m"] < 3.0, m


@pytest.mark.skipif(BIN is None, reason=REASON)
@pytest.mark.xfail(strict=False, reason="issue #21, not met in every run: below 2 m of the final descent the "
                   "companion has no look at the roof marker (under 3 deg below the horizon at 8 m), our fix turns "
                   "2-D and the autopilot's EKF coasts on its own IMU; its worst error there measured 1.4-4.6 m in "
                   "four kept runs of the last session (3.87 m in CI's), and over 5 m in some of 27 runs under load "
                   "(5.28 m with the looks' floor; 9.31 and 8.33 m without it); with the velocity's floor 2.4-4.5 m "
                   "in six flights; with the looks fused where the UAV was (2026-12-22) 0.98-3.81 m in five beside "
                   "a loaded core (landed 0.56-2.36 m from home). Remove this mark when every run meets it")
def test_arducopter_touchdown_within_5_m(copter_run):
    """The last 2 m of the descent, where our feed ends by design: the autopilot's own position within 5 m
    of the truth, no EKF failsafe, and RTL itself disarming (measured once in make test: "EKF variance",
    "EKF Failsafe: changed to LAND Mode" 8 s after passing 2 m, on the ground, the touchdown error 7.7 m)."""
    m = copter_run[1]["ardupilot"]
    assert m["autopilot_touchdown_max_error_m"] < 5.0 and not m["failsafe_texts_touchdown"] \
        and m["disarmed_in_rtl"], m


def test_averaging_time_of_white_and_of_gauss_markov_errors():
    """:func:`sitl.ardupilot_copter.averaging_time_s`, what ``noise.look_correlation_s`` was measured with:
    about the sampling interval for a white error, 2 T_c for a first-order Gauss-Markov one of 1/e time
    T_c (blocks long against T_c), and a gap over 1 s cuts the series (no block across it)."""
    from sitl.ardupilot_copter import averaging_time_s

    rng = np.random.default_rng(5)
    t = np.arange(0.0, 2000.0, 0.2)
    assert averaging_time_s(t, rng.normal(0.0, 1.0, t.size), 10.0) == pytest.approx(0.2, rel=0.25)
    tc = 2.0
    a = math.exp(-0.2 / tc)
    e = np.zeros(t.size)
    for k in range(1, t.size):
        e[k] = a * e[k - 1] + math.sqrt(1 - a * a) * rng.normal()
    assert averaging_time_s(t, e, 40.0) == pytest.approx(2 * tc, rel=0.3)
    # 30 s of +1, -1, +1 (three 10 s blocks), a 100 s gap, then 5 s of 0 (no block): worked by hand, the
    # blocks' means are 1 - m, -1 - m, 1 - m around the whole series' mean m; a series not cut at the gap
    # would carry the last +1 across it into ten more blocks
    t1 = np.arange(151) * 0.2
    e1 = np.where((np.arange(151) >= 50) & (np.arange(151) < 100), -1.0, 1.0)
    t2, e2 = 130.0 + np.arange(25) * 0.2, np.zeros(25)
    ev = np.concatenate([e1, e2])
    m, var = ev.mean(), ev.var()
    want = np.mean([(1 - m) ** 2, (1 + m) ** 2, (1 - m) ** 2]) * 10.0 / var
    assert averaging_time_s(np.concatenate([t1, t2]), ev, 10.0) == pytest.approx(want, rel=1e-9)
    assert math.isnan(averaging_time_s(t[:10], e[:10], 10.0))  # shorter than one block


def test_the_pacer_slows_the_firmware_when_a_camera_is_left_unread():
    """A process that cannot keep up with its camera on the firmware's clock (the suite's machine
    slower one day: the rover's ground unit got 2.63 frames/s of the 5 asked, 2026-12-21) slows SITL as a
    stalled harness loop does: the run then measures the firmware's behaviour, not the machine's speed."""
    from sitl.ardupilot_copter import Pacer, missed_slots

    # by hand: a frame due at 1.0 s, 5 frames/s; the read at 1.19 s takes it late but misses none,
    # at 1.2 s the next slot is gone too, at 1.65 s three are; nothing before the first frame
    assert [missed_slots(t, 1.0, 0.2, 7) for t in (1.0, 1.19, 1.2, 1.65)] == [0, 0, 1, 3]
    assert missed_slots(30.0, 0.0, 0.2, 0) == 0
    set_to, missed = [], [0]
    pacer = Pacer(set_to.append, 1.0, floor=0.1, max_step_s=0.25, calm_s=2.0, missed_fn=lambda: missed[0])
    pacer.start(0.0)
    pacer.step(10.0, 0.0)
    for k in range(1, 10):  # firmware steps of 0.02 s: the harness keeps up, the camera does not
        missed[0] = k
        pacer.step(10.0 + 0.02 * k, 0.6 * k)
    assert set_to[0] == 1.0 and len(set_to) > 3 and all(b < a for a, b in zip(set_to, set_to[1:], strict=False))
    assert pacer.summary()["frames_missed"] == 9
    low = set_to[-1]
    for k in range(1, 80):  # then it keeps up: back up, step by step, to the target
        pacer.step(10.2 + 0.02 * k, 6.0 + 0.5 * k)
    assert set_to[-1] == 1.0 and min(set_to) == low
    # without missed_fn, only the harness's own steps count (as before)
    quiet = []
    p2 = Pacer(quiet.append, 1.0, floor=0.1, max_step_s=0.25, calm_s=2.0)
    p2.start(0.0)
    for k in range(10):
        p2.step(0.02 * k, 0.6 * k)
    assert quiet == [1.0]
