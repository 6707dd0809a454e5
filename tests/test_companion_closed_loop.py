"""The companion in closed loop against the fake ArduPilot + gimbal over real UDP, on a simulated
clock (``sitl.closed_loop``): it takes the gimbal, keeps the ground vehicle centred while both
move and turn, re-acquires it, positions the UAV from the ground unit's FOLLOW_TARGET (Eq. 16-18)
when the UAV's GPS goes, with a conforming GPS_INPUT stream; and survives the bad inputs of the
issue (stale gimbal status, control refused, link loss and return, camera stall)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.gimbal_client import GimbalMode
from companion.positions import GROUND_POSITIONS_UAV, UAV_POSITIONS_GROUND
from shared.mavlink.feed_conformance import check_stream
from sitl.assets import WorldAssets
from sitl.closed_loop import start_closed_loop
from sitl.trajectory import simulate_truth
from sitl.world import generate_world

WIDTH_PX = 640
DENIED_FROM_S = 6.0


@pytest.fixture(scope="module")
def sim():
    world = generate_world(3, "street")
    truth = simulate_truth(world, 32.0, 50.0, 3)
    return world, truth, WorldAssets(world)


@pytest.fixture(scope="module")
def main_run(sim):
    """30 s, both vehicles moving; GPS denied from 6 s; the gimbal knocked to the horizon at 22 s.
    The fake autopilot's gimbal angles and rangefinder carry slowly varying errors of the config's
    sigmas (0.5 deg pitch, 1 deg yaw, 0.5 m), FOLLOW_TARGET 0.5 m of noise; frames arrive 50 ms late."""
    world, truth, assets = sim
    run = start_closed_loop(world, truth, assets, gps_denied_windows_s=[(DENIED_FROM_S, 1e9)],
                            overrides=["gimbal.rate_max_deg_s=90.0"], camera_latency_s=0.05,
                            sensor_errors=(math.radians(0.5), math.radians(1.0), 0.5))
    knocked = {}

    def knock(r):
        if r.t_s >= 22.0 and not knocked:
            r.ap.gimbal.yaw_body_rad = math.remainder(r.ap.gimbal.yaw_body_rad + math.radians(100), 2 * math.pi)
            r.ap.gimbal.pitch_rad = math.radians(-20.0)
            knocked["t"] = r.t_s

    run.hooks.append(knock)
    run.run_until(30.0)
    yield run
    run.close()


def test_gimbal_taken_with_our_ids_and_target_tracked(main_run):
    run = main_run
    assert run.app.gimbal.mode is GimbalMode.MANAGER and run.app.gimbal.in_control_confirmed
    assert run.ap.primary_control == (1, 191)
    cmds = [c for _, c, _ in run.ap.command_log]
    assert "MAV_CMD_REQUEST_MESSAGE" in cmds and "MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE" in cmds
    intervals = {int(p[0]) for _, c, p in run.ap.command_log if c == "MAV_CMD_SET_MESSAGE_INTERVAL"}
    assert {30, 33, 124, 105, 285, 132, 2} <= intervals  # the own fix from GPS2_RAW (124): GPS1 is our feed
    err = run.true_pixel_errors_px(3.0)
    err = err[: int(19.0 * 10)]  # 3..22 s, before the knock
    assert np.all(np.isfinite(err)), "target left the image while tracking"
    p95 = float(np.percentile(err, 95))
    assert p95 <= 0.10 * WIDTH_PX, f"p95 pixel error {p95:.1f} px"
    frames = [t for t, _ in run.camera.captured if 3.0 <= t < 22.0]
    detected = [t for t, _ in run.app.loop.pixel_errors_px if 3.0 <= t < 22.0]
    # the 1.52 m marker is ~13 px wide at 640 x 360 from 50 m: ArUco misses ~1 frame in 10 even when
    # centred; the tracker coasts through those on the LOS rate
    assert len(detected) >= 0.8 * len(frames), f"{len(detected)} detections in {len(frames)} frames"


def test_target_reacquired_after_leaving_the_frame(main_run):
    run = main_run
    after = [(t, uv) for t, uv in run.camera.captured if t >= 22.0]
    out = [t for t, uv in after if not (np.all(np.isfinite(uv)) and 0 <= uv[0] < 640 and 0 <= uv[1] < 360)]
    assert out, "the knock did not push the target out of view"
    back = [t for t, uv in after if t > out[0] and np.all(np.isfinite(uv)) and math.hypot(uv[0] - 320,
                                                                                         uv[1] - 180) < 40]
    assert back and back[0] - 22.0 < 5.0, "not re-acquired within 5 s"
    assert run.app.tracker.state == "tracking"


def test_uav_positioned_from_the_ground_unit_when_gps_goes(main_run):
    run = main_run
    assert run.app.roles.role == GROUND_POSITIONS_UAV
    assert any("GPS fix_type 0" in e for e in run.app.roles.events)
    # the fake ArduPilot echoed our GPS_INPUT in GPS_RAW_INT (3-D fix) the whole time: not taken for GPS
    assert run.ap.gps_input_last is not None and run.ap.gps_input_last[1]["fix_type"] == 3
    assert run.app.roles.switches == 1, run.app.roles.events
    err = run.gps_input_errors_m(DENIED_FROM_S + 2.0)
    err = err[: int((22.0 - DENIED_FROM_S - 2.0) * 10)]
    assert len(err) >= 100
    med, p95 = float(np.median(err)), float(np.percentile(err, 95))
    assert med <= 2.0, f"median {med:.2f} m"
    assert p95 <= 4.0, f"p95 {p95:.2f} m"
    assert run.app.solver.counts["uav_fixes"] > 100


def test_uav_claim_is_not_overconfident_under_sensor_errors_latency_and_a_knock(main_run):
    """Issue #20's acceptance under faults, for the UAV: every 3-D GPS_INPUT's horizontal error
    against the truth when it arrived, over the accuracy it claims (the issue's bounds), through
    slowly varying gimbal / range errors, 50 ms late frames, and the gimbal knocked away at 22 s
    (its looks lost, the EKF coasting). Measured 2026-12-20 on this run: median 0.44 (0.43 before
    the knock, 0.53 after), 0 % beyond 2x, claim 0.84 m median. The filter before the honesty
    work gave 0.48 and 0 % here too, and a claim twice too good (median 0.88) would still pass
    the issue's bounds: this run guards the claim against worse; the street demo
    (test_demo_e2e) is the one the old filter fails."""
    run = main_run
    msgs = run.ap.received["GPS_INPUT"]
    err = run.gps_input_errors_m(0.0)
    three_d = np.array([m["fix_type"] >= 3 for m in msgs])
    acc = np.array([m["horiz_accuracy"] for m in msgs])[three_d]
    t_s = np.array([m["t_s"] for m in msgs])[three_d]
    ratio = err[three_d] / acc
    assert len(ratio) >= 150 and t_s.max() > 25.0  # the knock's coast is in it
    median, beyond = float(np.median(ratio)), float(np.mean(ratio > 2.0))
    assert median <= 1.0 and beyond <= 0.05, (median, beyond)
    after = ratio[t_s >= 22.0]
    assert len(after) >= 20 and float(np.mean(after > 2.0)) <= 0.05, after  # the coast's claim grows with it


def test_gps_input_stream_conforms_and_has_no_nan(main_run):
    run = main_run
    stream = run.gps_input_stream()
    assert len(stream) > 150
    assert check_stream(stream) == []
    for _, _, f in stream:
        assert all(math.isfinite(v) for v in f.values() if isinstance(v, float))
        assert f["fix_type"] == 3 or f["t_s"] > 22.0  # healthy until the knock
    first = stream[0][0]
    assert DENIED_FROM_S + 1.0 <= first <= DENIED_FROM_S + 1.5  # after the hysteresis, not before


def test_ground_unit_receives_target_positions_while_uav_has_gps(main_run):
    run = main_run
    got = [(t, f) for t, f in run.ground.received if t < DENIED_FROM_S]
    assert len(got) >= 10
    err = run.geo_status_errors_m()[: len(got)]
    assert float(np.median(err[3:])) <= 1.0
    assert all(math.isfinite(v) for _, f in got for v in f.values() if isinstance(v, float))


def record_origin(ap):
    """The fake autopilot records the estimates, not SET_GPS_GLOBAL_ORIGIN: record that too."""
    original = ap._handle
    origins = []

    def handle(m, addr):
        if m.get_type() == "SET_GPS_GLOBAL_ORIGIN":
            origins.append((ap.t_s, "SET_GPS_GLOBAL_ORIGIN", m.to_dict()))
        original(m, addr)

    ap._handle = handle
    return origins


def test_stale_gimbal_status_gives_no_fix_and_is_logged(sim, caplog):
    """Also the vision output mode: SET_GPS_GLOBAL_ORIGIN once, then VISION_POSITION_ESTIMATE."""
    world, truth, assets = sim
    run = start_closed_loop(world, truth, assets, overrides=["fallback.role='ground_positions_uav'",
                                                             "output.mode='vision'"])
    origins = record_origin(run.ap)
    try:
        def silence_gimbal(r):
            if 5.0 <= r.t_s < 7.0:
                r.ap.intervals_s["GIMBAL_DEVICE_ATTITUDE_STATUS"] = None  # the autopilot stops sending 285

        run.hooks.append(silence_gimbal)
        run.run_until(5.0)
        fixes_before = run.app.solver.counts["uav_fixes"]
        assert fixes_before > 20
        with caplog.at_level("WARNING"):
            run.run_until(7.0)
        during = run.app.solver.counts["uav_fixes"] - fixes_before
        assert during <= 3  # only frames within gimbal_status_max_age_s (0.25 s) of the last status
        assert run.app.loop.stale_gimbal_frames > 5
        assert any("GIMBAL_DEVICE_ATTITUDE_STATUS stale" in r.message for r in caplog.records)
        run.run_until(10.0)  # the stream is asked again and fixes resume
        assert run.app.solver.counts["uav_fixes"] > fixes_before + 10
        vis = [(m["t_s"], "VISION_POSITION_ESTIMATE", m) for m in run.ap.received["VISION_POSITION_ESTIMATE"]]
        assert len(origins) == 1 and len(vis) > 50 and not run.ap.received["GPS_INPUT"]
        assert check_stream(sorted(origins + vis, key=lambda x: x[0])) == []
        k = [run.ap.index(t) for t, _, _ in vis]
        truth_ne = truth.uav_pos_enu[k][:, [1, 0]]
        est_ne = np.array([[m["x"], m["y"]] for _, _, m in vis])
        origin_ne = run.app.solver.ned(world.origin.lat_deg, world.origin.lon_deg, world.origin.alt_m)[:2]
        err = np.linalg.norm(est_ne - origin_ne - truth_ne, axis=1)
        assert float(np.median(err)) <= 2.0
    finally:
        run.close()


def test_gimbal_control_denied_falls_back_to_mount_control(sim, caplog):
    world, truth, assets = sim
    run = start_closed_loop(world, truth, assets, overrides=["gimbal.rate_max_deg_s=90.0"])
    ap = run.ap
    original = ap._handle_command

    def deny_configure(m, p, addr):
        if m.command == 1001:
            ap.command_log.append((ap.t_s, "MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE", tuple(p)))
            ap._ack(m, 2, addr)  # MAV_RESULT_DENIED
            return
        original(m, p, addr)

    ap._handle_command = deny_configure
    try:
        with caplog.at_level("INFO"):
            run.run_until(12.0)
        assert run.app.gimbal.mode is GimbalMode.MOUNT_FALLBACK
        assert any("DENIED" in r.message and "DO_MOUNT_CONTROL" in r.message for r in caplog.records)
        mounts = [p for _, c, p in ap.command_log if c == "MAV_CMD_DO_MOUNT_CONTROL"]
        assert len(mounts) > 100 and all(abs(p[0]) <= 90 and p[6] == 2 for p in mounts)  # degrees, mode 2
        err = run.true_pixel_errors_px(5.0)
        assert np.all(np.isfinite(err)) and float(np.percentile(err, 95)) <= 0.10 * WIDTH_PX
    finally:
        run.close()


def test_link_loss_and_return_redo_the_handshakes(sim):
    world, truth, assets = sim
    run = start_closed_loop(world, truth, assets, overrides=["gimbal.rate_max_deg_s=90.0"])
    ap = run.ap
    original_poll = ap._poll

    def drain():  # packets to the autopilot are lost
        while True:
            try:
                ap.sock.recvfrom(65535)
            except OSError:
                return

    def cut(r):
        if 6.0 <= r.t_s < 11.0:
            ap.peers.clear()  # the radio link is down both ways
            ap._poll = drain
        else:
            ap._poll = original_poll

    run.hooks.append(cut)
    try:
        run.run_until(6.0)
        requests_before = run.app.link_task.requests_sent
        run.run_until(11.0)
        assert not run.app.link_task.link_up
        assert any("link lost" in e for e in run.app.link_task.events)
        run.run_until(18.0)
        assert run.app.link_task.link_up and any("back after" in e for e in run.app.link_task.events)
        assert run.app.link_task.requests_sent >= requests_before + 7  # every stream asked again
        assert sum("discovering -> configuring" in e for e in run.app.gimbal.events) >= 2
        assert run.app.gimbal.mode is GimbalMode.MANAGER
        err = run.true_pixel_errors_px(14.0)
        assert np.all(np.isfinite(err)) and float(np.percentile(err, 95)) <= 0.10 * WIDTH_PX
        assert run.app.roles.role == UAV_POSITIONS_GROUND
    finally:
        run.close()


def test_camera_stall_coasts_then_searches_then_recovers(sim):
    """With GIMBAL_MANAGER_SET_PITCHYAW setpoints (ArduPilot >= 4.4) instead of SET_ATTITUDE. The
    partner's FOLLOW_TARGET is known during the stall, so the tracker aims at it ("cued", issue
    #21 item 4) rather than sweeping a search pattern."""
    world, truth, assets = sim
    run = start_closed_loop(world, truth, assets, camera_stalls=[(6.0, 8.5)],
                            overrides=["gimbal.rate_max_deg_s=90.0", "gimbal.setpoint_message='set_pitchyaw'"])
    try:
        run.run_until(14.0)
        assert run.ap.gimbal.commands > 250 and run.app.autopilot_link.sent["GIMBAL_MANAGER_SET_PITCHYAW"] > 250
        assert run.app.autopilot_link.sent["GIMBAL_MANAGER_SET_ATTITUDE"] == 0
        link = run.app.autopilot_link
        assert link.sent_total == sum(link.sent.values())  # the replay's barrier reads the running total
        ev = run.app.tracker.events
        assert any("tracking -> cued" in e for e in ev)
        assert ev[-1].endswith("target detected") and run.app.tracker.state == "tracking"
        err = run.true_pixel_errors_px(11.0)
        assert np.all(np.isfinite(err)) and float(np.percentile(err, 95)) <= 0.10 * WIDTH_PX
    finally:
        run.close()


def test_eq17_18_propagation_between_looks_beats_holding_the_last_look(sim):
    """Camera stalled for 2.5 s while the vehicles move at different speeds: the relative vector
    propagated with the UAV IMU and the ground unit's FOLLOW_TARGET acceleration (Eq. 17-18) stays
    close to the truth; holding the last look does not. The UAV keeps being positioned."""
    world, truth, assets = sim
    run = start_closed_loop(world, truth, assets, camera_stalls=[(10.0, 12.5)],
                            overrides=["gimbal.rate_max_deg_s=90.0", "fallback.role='ground_positions_uav'",
                                       "tracker.lost_after_s=3.0"])
    samples = []

    def sample(r):
        if 10.2 <= r.t_s < 12.4 and r.app.solver.relative.x is not None:
            k = r.ap.index(r.t_s)
            roof = truth.ground_pos_enu[k] + np.array([0.0, 0.0, 1.5])
            r_true = (roof - truth.uav_pos_enu[k])[[1, 0]]
            samples.append((r.app.solver.relative.relative_ned_m()[:2].copy(), r_true))

    run.hooks.append(sample)
    try:
        run.run_until(10.0)
        last_look = run.app.solver.relative.relative_ned_m()[:2].copy()
        run.run_until(12.4)
        prop = np.array([np.linalg.norm(a - b) for a, b in samples])
        hold = np.array([np.linalg.norm(last_look - b) for _, b in samples])
        assert len(prop) > 100
        assert float(prop.max()) < 1.5, f"propagated relative position off by {prop.max():.2f} m"
        assert float(np.mean(prop)) < 0.5 * float(np.mean(hold)), (np.mean(prop), np.mean(hold))
        assert run.app.solver.counts.get("propagated_fixes", 0) > 10
        # ... but the propagated positions do not make the last look (9.9 s) younger
        # (shared.process.health.FixHealthPolicy; issue #20: they kept the fix 3-D for 3 s): 3-D for
        # output.healthy_max_fix_age_s (1 s), 2-D up to output.max_fix_age_s (2 s), then none
        late = [m for m in run.ap.received["GPS_INPUT"] if 11.0 <= m["t_s"] < 12.4]
        assert late and all(m["fix_type"] <= 2 for m in late)
        assert all(m["fix_type"] == 2 for m in late if m["t_s"] < 11.8)
        assert all(m["fix_type"] == 1 for m in late if m["t_s"] > 12.0)
        err = run.gps_input_errors_m(10.0)[:24]
        assert float(np.max(err)) < 2.0
    finally:
        run.close()


def test_a_listening_ground_unit_hears_the_companion_first_and_its_answer_is_taken(sim):
    """The ground unit's shipped partner link listens (``udpin``, ground/ground.example.toml) and can only
    answer a peer it has heard from; the companion's ``udpout`` must speak first. It sends HEARTBEAT at
    1 Hz there before it has anything to publish; the ground's FOLLOW_TARGET, sent back to where that came
    from, is then taken. Before, it sent nothing there until it had a target estimate, which needs that
    FOLLOW_TARGET: both vehicles on the real firmware stayed without a partner link (2026-12-21)."""
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    from sitl.net import free_udp_port

    world, truth, assets = sim
    port = free_udp_port()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=2, source_component=1)
    run = start_closed_loop(world, truth, assets, overrides=[f'partner.connection="udpout:127.0.0.1:{port}"'])
    try:
        heard = []
        for k in range(1, 31):  # 3 s of simulated time, the listener read between ticks
            run.run_until(0.1 * k)
            while (m := listener.recv_match(blocking=False)) is not None:
                heard.append((round(run.clock.monotonic_s(), 2), m.get_type(), m.get_srcSystem()))
        beats = [t for t, kind, src in heard if kind == "HEARTBEAT" and src == 1]
        assert len(beats) >= 2 and beats[0] <= 1.0, heard[:10]
        f = run.ground.fields(run.clock.monotonic_s())  # the ground's FOLLOW_TARGET, to the companion's address
        listener.mav.send(listener.mav.follow_target_encode(**f))
        run.run_until(3.2)
        assert run.app.inputs.get("FOLLOW_TARGET") is not None
    finally:
        run.close()
        listener.close()
