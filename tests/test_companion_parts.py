"""The companion's parts on their own: input boundary (FOLLOW_TARGET from strangers or with NaN is
ignored and counted), link task (heartbeat, stream requests, reboot and link return redo the
handshakes), fallback hysteresis, Eq. 17-18 propagation against the closed form, the tracker's
sign conventions, Eq. 16 refusals (horizon, stale), and the output stage never sending NaN."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.config import FreshnessConfig
from companion.control_loop import Periodic
from companion.inputs import VehicleInputs
from companion.link_task import AutopilotLinkTask
from companion.output import AutopilotFeed, all_finite, camera_tracking_geo_status_fields
from companion.positions import GROUND_POSITIONS_UAV, UAV_POSITIONS_GROUND, PositionSolver, RoleSelector
from companion.tracking_task import Look, TargetTracker
from shared.estimation.cross_fix import CrossFixNoise
from shared.estimation.relative_filter import RelativeFilter
from shared.estimation.tracking import PiGains
from shared.geometry.camera import CameraIntrinsics
from shared.geometry.rotations import R_ned_from_body_euler
from shared.mavlink.autopilot_feed import PositionEstimate
from shared.mavlink.link import SimClock

NAN = float("nan")


def wire(msg, sysid=1, compid=1):
    """Encode and decode a message as it arrives over the wire from (sysid, compid)."""
    enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return mavlink2.MAVLink(None).parse_char(msg.pack(enc))


def follow_target(lat=32.06, lon=118.79, vel=(1.0, 0.0, 0.0), caps=7):
    return mavlink2.MAVLink_follow_target_message(1000, caps, int(lat * 1e7), int(lon * 1e7), 60.0, list(vel),
                                                  [0.0, 0.0, 0.0], [1, 0, 0, 0], [0, 0, 0], [0.25] * 3, 0)


def test_follow_target_from_unknown_sysid_or_with_nan_is_ignored_and_counted():
    inputs = VehicleInputs(autopilot_sysid=1, partner_sysid=2)
    inputs.handle(wire(follow_target(), sysid=9), 1.0)
    assert inputs.get("FOLLOW_TARGET") is None and inputs.ignored["FOLLOW_TARGET.unknown_sysid"] == 1
    inputs.handle(wire(follow_target(vel=(NAN, 0.0, 0.0)), sysid=2), 1.1)
    assert inputs.get("FOLLOW_TARGET") is None and inputs.rejected["FOLLOW_TARGET.nonfinite"] == 1
    inputs.handle(wire(follow_target(), sysid=2), 1.2)
    assert inputs.get("FOLLOW_TARGET").vel_ned_mps == (1.0, 0.0, 0.0) and inputs.t_rx("FOLLOW_TARGET") == 1.2
    # the autopilot's gimbal status with a broken quaternion never reaches the math
    bad = mavlink2.MAVLink_gimbal_device_attitude_status_message(0, 0, 1000, 44, [0.0, 0.0, 0.0, 0.0], NAN, NAN,
                                                                 NAN, 0, NAN, NAN, 1)
    inputs.handle(wire(bad), 1.3)
    assert inputs.get("GIMBAL_DEVICE_ATTITUDE_STATUS") is None
    assert sum(inputs.rejected.values()) == 2


def hb():
    return wire(mavlink2.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3))


def att(t_boot_ms):
    return wire(mavlink2.MAVLink_attitude_message(t_boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))


def test_link_task_heartbeat_streams_reboot_and_link_return():
    clock = SimClock()
    sent, beats, handshakes = [], [], []
    task = AutopilotLinkTask(lambda n, f: sent.append((n, f)), lambda: beats.append(clock.monotonic_s()),
                             clock.monotonic_s, 1, 1, {"ATTITUDE": 50.0, "SYSTEM_TIME": 1.0, "SCALED_IMU": 0.0},
                             heartbeat_timeout_s=3.0, stream_check_s=2.0, on_handshake=handshakes.append)
    for k in range(300):  # 3 s at 100 Hz, autopilot silent
        clock.set(k * 0.01)
        task.tick()
    assert len(beats) == 3 and not sent and not task.link_up  # 1 Hz heartbeat, nothing asked yet
    task.dispatch(hb())
    assert task.link_up and handshakes == ["first heartbeat"]
    asked = {(f["param1"], f["param2"]) for _, f in sent}
    assert asked == {(30.0, 20000.0), (2.0, 1e6)}  # SET_MESSAGE_INTERVAL in µs; 0 Hz streams not asked
    task.dispatch(att(100_000))
    task.dispatch(att(50_000))  # boot time back by 50 s: rebooted
    assert handshakes[-1] == "reboot" and task.reboots == 1
    # SYSTEM_TIME never arrives: asked again after stream_check_s
    n = len(sent)
    for k in range(1, 400):
        clock.set(3.0 + k * 0.01)
        if k % 2 == 0:
            task.dispatch(att(50_000 + k * 10))
        if k % 100 == 0:
            task.dispatch(hb())
        task.tick()
    assert any(f["param1"] == 2.0 for _, f in sent[n:]) and not any(f["param1"] == 30.0 for _, f in sent[n:])
    # heartbeat gap -> link lost; back -> handshake again
    for k in range(1, 400):
        clock.set(7.0 + k * 0.01)
        task.tick()
    assert not task.link_up and any("link lost" in e for e in task.events)
    task.dispatch(hb())
    assert task.link_up and handshakes[-1] == "link back"


def test_role_hysteresis_logs_every_switch():
    sel = RoleSelector("auto", lost_s=1.0, back_s=5.0)
    t = 0.0
    roles = []
    for ok in [True] * 10 + [False] * 5 + [True] * 3 + [False] * 15 + [True] * 60:
        t += 0.1
        roles.append(sel.update(t, ok, "test"))
    assert roles[14] == UAV_POSITIONS_GROUND  # a 0.5 s GPS glitch does not switch
    assert GROUND_POSITIONS_UAV in roles and roles[-1] == UAV_POSITIONS_GROUND
    assert sel.switches == 2 and len(sel.events) == 2 and "test" in sel.events[0]
    first_bad = 18
    assert roles.index(GROUND_POSITIONS_UAV) == first_bad + 10  # after 1.0 s of bad fix
    assert RoleSelector("ground_positions_uav").update(1.0, True, "x") == GROUND_POSITIONS_UAV


def test_relative_filter_propagates_eq17_18_like_the_closed_form():
    f = RelativeFilter()
    f.look(0.0, [10.0, 0.0, 50.0], np.eye(2) * 0.01)
    f.look(1.0, [11.0, 0.0, 50.0], np.eye(2) * 0.01)  # closing at 1 m/s
    for i in range(1, 101):
        f.predict(1.0 + i * 0.01, [0.0, 0.5, 0.0])  # the ground accelerates East at 0.5 m/s^2
    r = f.relative_ned_m()
    v = f.relative_velocity_ned_mps()
    assert r[1] == pytest.approx(0.5 * 0.5 * 1.0 ** 2, abs=0.02)
    assert v[1] == pytest.approx(0.5, abs=0.01)
    assert 11.5 < r[0] < 12.2  # ~1 m/s North from the two looks


def test_relative_filter_covariance_does_not_depend_on_the_imu_rate():
    """White acceleration noise of a PSD: 1 s in 100 IMU steps grows P as 1 s in one step
    (the old per-step form shrank it with the IMU rate: a 100 Hz IMU made the filter 100x stiffer)."""
    def grown(steps):
        f = RelativeFilter(accel_noise_mps2_rthz=0.5)
        f.look(0.0, [10.0, 0.0, 50.0], np.eye(2) * 0.01)
        for i in range(1, steps + 1):
            f.predict(i / steps, [0.0, 0.0, 0.0])
        return f.P
    P1, P100 = grown(1), grown(100)
    assert P100 == pytest.approx(P1, rel=1e-9, abs=1e-12)
    assert P1[3, 3] - 4.0 == pytest.approx(0.25, rel=1e-9)  # q * dt on the velocity (look prior 2 m/s)


def test_relative_filter_follows_a_target_that_accelerates_unannounced():
    """FOLLOW_TARGET without acceleration (the ground unit's IMU silent): the ground vehicle pulls
    away at 0.8 m/s^2 while the UAV hovers. Looks at 5 Hz (0.3 m noise) must keep the estimate on it
    and the covariance must cover the error (before: 4 m behind with a 0.45 m claimed accuracy)."""
    rng = np.random.default_rng(1)
    f = RelativeFilter()
    worst_ratio, err = 0.0, 0.0
    for k in range(0, 600):  # 6 s of 100 Hz IMU steps
        t = k * 0.01
        truth_e = 20.0 + 0.5 * 0.8 * t * t
        f.predict(t, np.zeros(3), target_accel_known=False)
        if k % 20 == 0:
            f.look(t, [0.0, truth_e + rng.normal(0, 0.3), 50.0], np.eye(2) * 0.3 ** 2)
        if t > 1.0:
            err = abs(f.relative_ned_m()[1] - truth_e)
            worst_ratio = max(worst_ratio, err / math.sqrt(f.P[1, 1]))
    assert err < 0.6
    assert worst_ratio < 3.5


def tracker():
    intr = CameraIntrinsics.from_hfov(640, 360, math.radians(70))
    return TargetTracker(intr, PiGains(2.0, 0.0), math.radians(60), 0.1), intr


def test_tracker_signs_target_right_and_below_centre():
    tr, intr = tracker()
    R = R_ned_from_body_euler(0.0, math.radians(-45), math.radians(90))
    look = tr.on_frame(1.0, (intr.cx_px + 100, intr.cy_px + 50), R)
    assert look is not None and tr.state == "tracking"
    cmd = tr.command(1.02, R)
    assert cmd.yaw_rate_rad_s > 0 and cmd.pitch_rate_rad_s < 0  # turn right, tilt down
    assert cmd.frame_t_s == 1.0
    # no gimbal status at the frame: no look (no line of sight)
    assert tr.on_frame(1.1, (300, 200), None) is None
    # lost -> search pattern, logged
    cmd = tr.command(3.0, R)
    assert tr.state == "searching" and cmd.state == "searching" and any("searching" in e for e in tr.events)
    # the loop delay bounds the gain
    tr.set_loop_delay(1.0)
    assert tr.controller.kp == pytest.approx(0.8)


def solver_with(inputs):
    fresh = FreshnessConfig()
    return PositionSolver(inputs, CrossFixNoise(), fresh, target_height_m=1.5)


def feed_uav(inputs, t, pitch=0.0):
    inputs.handle(wire(mavlink2.MAVLink_attitude_message(int(t * 1000), 0.0, pitch, 0.0, 0.0, 0.0, 0.0)), t)
    inputs.handle(wire(mavlink2.MAVLink_distance_sensor_message(int(t * 1000), 20, 13000, 5000, 0, 0, 25, 255)), t)
    inputs.handle(wire(mavlink2.MAVLink_global_position_int_message(int(t * 1000), 320600000, 1187900000, 110000,
                                                                     50000, 0, 0, 0, 0)), t)


def test_eq16_refusals_horizon_and_stale_inputs_and_a_good_fix():
    inputs = VehicleInputs(1, 2)
    solver = solver_with(inputs)
    feed_uav(inputs, 1.0)
    inputs.handle(wire(follow_target(32.06, 118.79), sysid=2), 1.0)
    R = np.eye(3)
    up = Look(1.0, (320, 180), np.array([1.0, 0.0, -0.1]) / math.hypot(1, 0.1), R)
    assert solver.on_look(up, GROUND_POSITIONS_UAV, 1.0) is None and solver.counts["horizon"] == 1
    level = Look(1.0, (320, 180), np.array([1.0, 0.0, 0.0]), R)
    assert solver.on_look(level, UAV_POSITIONS_GROUND, 1.0) is None and solver.counts["horizon"] == 2
    down = np.array([math.cos(math.radians(60)), 0.0, math.sin(math.radians(60))])  # 60 deg below, North
    fix = solver.on_look(Look(1.0, (320, 180), down, R), GROUND_POSITIONS_UAV, 1.0)
    h = 50.0 - 1.5
    assert fix is not None and fix.range_m == pytest.approx(h / math.tan(math.radians(60)), rel=1e-6)
    p_ground = solver.ned(32.06, 118.79, 60.0)
    assert fix.pos_ned_m[0] == pytest.approx(p_ground[0] - fix.range_m, abs=0.01)  # UAV South of the target
    # stale FOLLOW_TARGET (1 s old) -> no fix
    feed_uav(inputs, 2.0)
    assert solver.on_look(Look(2.0, (320, 180), down, R), GROUND_POSITIONS_UAV, 2.0) is None
    assert solver.counts["stale"] == 1
    # ground from the UAV: the target ahead along the line of sight
    fix = solver.on_look(Look(2.0, (320, 180), down, R), UAV_POSITIONS_GROUND, 2.0)
    p_uav = solver.ned(32.06, 118.79, 110.0)
    assert fix.who == "ground" and fix.pos_ned_m[0] == pytest.approx(p_uav[0] + h / math.tan(math.radians(60)),
                                                                      abs=0.01)


def test_output_never_sends_nan():
    sent = []
    feed = AutopilotFeed(lambda n, f: sent.append((n, f)), "vision", 1)
    est = PositionEstimate(1.8e9, 1_000_000, 32.06, 118.79, 60.0, (1.0, 2.0, -50.0), np.eye(3))
    feed.publish(est, type("O", (), {"lat_deg": 32.06, "lon_deg": 118.79, "alt_m": 60.0})())
    assert [n for n, _ in sent] == ["SET_GPS_GLOBAL_ORIGIN", "VISION_POSITION_ESTIMATE"]
    feed._checked_send("GPS_INPUT", {"lat": 1, "alt": NAN})
    assert feed.refused == 1 and len(sent) == 2
    with pytest.raises(ValueError):
        PositionEstimate(1.8e9, 1, 32.06, NAN, 60.0, (1.0, 2.0, -50.0), np.eye(3))
    f = camera_tracking_geo_status_fields(32.06, 118.79, 60.0, np.eye(2), (1.0, 0.0, 0.0), 10.0, False)
    assert all_finite(f) and f["lat"] == 320600000 and f["tracking_status"] == 1
    assert f["vel_acc"] == 1.0  # no velocity covariance given: the old constant
    # with the relative filter's velocity covariance: its DRMS with the UAV's own 0.2 m/s per axis
    f = camera_tracking_geo_status_fields(32.06, 118.79, 60.0, np.eye(2), (1.0, 0.0, 0.0), 10.0, False,
                                          np.diag([0.09, 0.16]))
    assert f["vel_acc"] == pytest.approx(math.sqrt(0.09 + 0.16 + 2 * 0.2 ** 2))


def test_periodic_has_no_drift():
    p = Periodic(25.0)
    ticks = [k * 0.001 for k in range(10_001) if p.due(k * 0.001)]
    assert len(ticks) == 251
    assert np.allclose(np.diff(ticks), 0.04, atol=1.1e-3)


def test_gimbal_axis_errors_are_regular_at_nadir_and_on_either_euler_branch():
    from shared.estimation.tracking import direction_ned, gimbal_axis_errors, gimbal_yaw_rad

    # a target 5 deg right of the boresight at pitch -45: ~5 / cos(45) deg of yaw, ~no pitch
    R = R_ned_from_body_euler(0.0, math.radians(-45), 0.3)
    target = R @ np.array([math.cos(math.radians(5)), math.sin(math.radians(5)), 0.0])
    ey, ep = gimbal_axis_errors(R, target)
    assert ey == pytest.approx(math.radians(5) / math.cos(math.radians(45)), rel=0.01)
    assert abs(ep) < math.radians(0.3)  # the elevation of a point 5 deg right drops by ~0.2 deg
    # straight down the yaw joint still has a direction: yaw 0.3 rad stays 0.3 rad
    Rn = R_ned_from_body_euler(0.0, -math.pi / 2, 0.3)
    assert gimbal_yaw_rad(Rn) == pytest.approx(0.3)
    # the same rotation past nadir (pitch -91, yaw 0) and on the other Euler branch (pitch -89,
    # yaw 180, roll 180): identical errors
    Ra = R_ned_from_body_euler(0.0, math.radians(-91), 0.0)
    Rb = R_ned_from_body_euler(math.pi, math.radians(-89), math.pi)
    assert np.allclose(Ra, Rb, atol=1e-9)
    tgt = direction_ned(0.2, math.radians(-85))
    assert np.allclose(gimbal_axis_errors(Ra, tgt), gimbal_axis_errors(Rb, tgt), atol=1e-9)
    # the keyhole: at the -90 deg stop with the target 3 deg behind nadir -> yaw round, pitch to nadir
    ey, ep = gimbal_axis_errors(Rn, direction_ned(0.3 + math.pi, math.radians(-87)))
    assert abs(ey) == pytest.approx(math.pi, abs=1e-6) and ep == pytest.approx(0.0, abs=1e-9)
    # a target straight below needs no yaw
    assert gimbal_axis_errors(R, np.array([0.001, 0.0, 1.0]))[0] == 0.0
    # straight ahead: no error
    assert np.allclose(gimbal_axis_errors(R, R[:, 0]), (0.0, 0.0), atol=1e-12)


def test_odometry_mode_sends_frame_20_12_and_falls_back_without_velocity():
    sent = []
    feed = AutopilotFeed(lambda n, f: sent.append((n, f)), "odometry", 1)
    origin = type("O", (), {"lat_deg": 32.06, "lon_deg": 118.79, "alt_m": 60.0})()
    est = PositionEstimate(1.8e9, 1_000_000, 32.06, 118.79, 60.0, (1.0, 2.0, -50.0), np.eye(3),
                           vel_ned_mps=(1.0, 0.0, 0.0), cov_vel_ned_m2ps2=np.eye(3) * 0.04, yaw_rad=0.0)
    feed.publish(est, origin)
    no_vel = PositionEstimate(1.8e9, 1_100_000, 32.06, 118.79, 60.0, (1.1, 2.0, -50.0), np.eye(3))
    feed.publish(no_vel, origin)
    assert [n for n, _ in sent] == ["SET_GPS_GLOBAL_ORIGIN", "ODOMETRY", "VISION_POSITION_ESTIMATE"]
    odo = sent[1][1]
    assert (odo["frame_id"], odo["child_frame_id"]) == (20, 12) and odo["vx"] == pytest.approx(1.0)


def test_relative_filter_gates_a_wild_look_and_restarts_on_a_consistent_run():
    """Issue #20: the relative filter fused every Eq. 16 look, a wrong detection 20 m away too.
    Confirmed, a look beyond the 99.9 % gate is refused; three in a row that agree with each other
    mean the filter is the one that is wrong: it restarts on them."""
    f = RelativeFilter()
    for k in range(10):
        assert f.look(k * 0.2, [10.0, 0.0, 50.0], np.eye(2) * 0.25) is True
    assert f.confirmed
    assert f.look(2.0, [30.0, 0.0, 50.0], np.eye(2) * 0.25) is False  # a false detection
    assert f.refused == 1 and f.relative_ned_m()[0] == pytest.approx(10.0, abs=0.1)
    assert f.look(2.2, [10.0, 0.0, 50.0], np.eye(2) * 0.25) is True  # back on the target
    # the target really is elsewhere (the filter was wrong): three agreeing refusals, then a restart
    restarts = f.restarts
    for k in range(3):
        f.look(2.4 + 0.2 * k, [25.0, 5.0, 50.0], np.eye(2) * 0.25)
    assert f.restarts == restarts + 1 and f.relative_ned_m()[:2] == pytest.approx([25.0, 5.0], abs=1e-9)
    assert f.look(3.2, [25.0, 5.0, 50.0], np.eye(2) * 0.25) is True


def test_the_autopilots_yaw_never_makes_the_uav_heading_better_than_its_own():
    """Issue #20 review: the autopilot's yaw fused every 0.2 s (even worth one look per 60 s) kept
    shrinking the UAV EKF's heading sigma (2 deg after 10 min for a 3 deg compass): floored at 3 deg."""
    solver = PositionSolver(VehicleInputs(1, 2), CrossFixNoise(), FreshnessConfig(), target_height_m=1.5)
    solver.ekf.initialise((0.0, 0.0), 0.5, 1.0, math.radians(5.0))
    for k in range(3000):  # 10 min at 5 Hz
        solver.imu.autopilot_heading(0.5, k * 0.2)
    assert math.degrees(solver.ekf.sigma_yaw_rad) == pytest.approx(3.0, abs=1e-6)
