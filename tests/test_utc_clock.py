"""Issue #20 item 4: GPS time. A companion without RTC or NTP boots at 1970 (GPS_INPUT raised
"before the GPS epoch" and stopped the loop) or at a restored, days-old time (a wrong week that
ArduPilot's clock then keeps: AP_RTC takes the first GPS time and never goes back). Now UTC comes
from the host clock when it is set and agrees with the autopilot's SYSTEM_TIME, else from
SYSTEM_TIME, else GPS_INPUT says its time is unknown (time_week 0: ArduPilot still takes the fix,
without jitter correction, and does not set its clock from it). Both processes, over real UDP
against the fake autopilots, which send SYSTEM_TIME as ArduPilot does (0 until a GPS time)."""

from __future__ import annotations

import dataclasses
import logging
import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from companion.app import CompanionApp  # noqa: E402
from companion.config import CompanionConfig  # noqa: E402
from ground.app import GroundApp  # noqa: E402
from ground.config import load_ground_config  # noqa: E402
from ground.scene_fix import SceneFix  # noqa: E402
from shared.mavlink.autopilot_feed import (  # noqa: E402
    GPS_EPOCH_UNIX_S,
    GPS_LEAP_SECONDS,
    gps_input_fields,
    gps_time_fields,
    gps_week_from_unix,
)
from shared.mavlink.link import SimClock  # noqa: E402
from shared.process.config import load_config  # noqa: E402
from shared.process.utc_clock import BUILD_FLOOR_UNIX_S, UtcClock  # noqa: E402
from sitl.assets import WorldAssets  # noqa: E402
from sitl.closed_loop import ClosedLoopRun, GroundUnit, SimCamera, free_udp_port  # noqa: E402
from sitl.fake_autopilot import FakeAutopilot  # noqa: E402
from sitl.fake_rover import FakeRover  # noqa: E402
from sitl.render import uav_intrinsics  # noqa: E402
from sitl.telemetry import EPOCH_UNIX_US  # noqa: E402
from sitl.trajectory import simulate_truth  # noqa: E402
from sitl.world import generate_world  # noqa: E402
from tests.test_autopilot_feed import estimate  # noqa: E402
from tests.test_ground_firmware_rules import _imu  # noqa: E402
from tests.test_ground_health import _NoFrames  # noqa: E402

EPOCH_S = EPOCH_UNIX_US * 1e-6  # the simulators' UTC at t = 0 (2025-01-15 12:00 UTC)
THREE_DAYS_S = 3 * 86400.0


def _utc_of(m: dict) -> float:
    return GPS_EPOCH_UNIX_S + m["time_week"] * 604_800 + m["time_week_ms"] * 1e-3 - GPS_LEAP_SECONDS


# --- the rule ------------------------------------------------------------------------------------
def test_a_time_before_the_gps_epoch_or_none_is_sent_as_unknown_not_raised():
    # today: gps_input_fields raised "t_unix_s 0.0 is before the GPS epoch" (the loop stopped)
    for t in (0.0, GPS_EPOCH_UNIX_S - 19.0, None):
        f = gps_input_fields(estimate(0, t_unix_s=t))
        assert (f["time_week"], f["time_week_ms"]) == (0, 0) and f["fix_type"] == 3
        assert f["time_usec"] == 5_000_000  # the estimate's boot time (MAVLink: "or time since boot")
    assert gps_time_fields(EPOCH_S, 0)["time_week"] == gps_week_from_unix(EPOCH_S)[0] == 2349
    with pytest.raises(ValueError, match="before the GPS epoch"):
        gps_week_from_unix(0.0)  # the plain conversion still says so


def test_the_host_clock_is_used_only_when_set_and_agreeing_with_the_autopilot(caplog):
    clock = SimClock(t0_unix_s=0.0)  # a board without RTC: 1970
    utc = UtcClock(clock)
    with caplog.at_level(logging.WARNING, logger="shared.process.utc_clock"):
        assert utc.now_unix_s() is None and utc.source == "none"
        assert utc.now_unix_s() is None  # said once
    assert caplog.text.count("no UTC") == 1
    clock.advance(1.0)
    utc.on_system_time(None, clock.monotonic_s())  # the autopilot has none either (time_unix_usec 0)
    utc.on_system_time(1.6e9, clock.monotonic_s() + 0.1)  # 2020: before the build floor, not a time
    assert utc.now_unix_s() is None
    # SYSTEM_TIME with delays of 30, 0 and 50 ms: the least delayed one (the largest offset) is kept
    for k, delay in enumerate((0.03, 0.0, 0.05)):
        clock.advance(1.0)  # monotonic 2, 3, 4 s
        utc.on_system_time(EPOCH_S + k, clock.monotonic_s() + delay)
    assert utc.now_unix_s(4.0) == pytest.approx(EPOCH_S + 2.0, abs=1e-9) and utc.source == "autopilot"
    # the autopilot's clock set again (by a GPS, 100 s on): re-anchored, counted
    utc.on_system_time(EPOCH_S + 103.0, 4.5)
    assert utc.autopilot_jumps == 1 and utc.now_unix_s(4.0) == pytest.approx(EPOCH_S + 102.5, abs=1e-9)

    # a plausible host clock three days behind (a restored fake-hwclock): the autopilot's wins
    host = SimClock(t0_unix_s=EPOCH_S - THREE_DAYS_S)
    utc = UtcClock(host)
    assert utc.now_unix_s() == EPOCH_S - THREE_DAYS_S and utc.source == "host"
    with caplog.at_level(logging.WARNING, logger="shared.process.utc_clock"):
        utc.on_system_time(EPOCH_S, 0.0)
        assert utc.now_unix_s() == pytest.approx(EPOCH_S) and utc.source == "autopilot"
    assert "the host clock is -259200.0 s off it" in caplog.text
    # one that agrees within 2 s keeps the host's (NTP-grade; SYSTEM_TIME has a transport delay)
    utc = UtcClock(SimClock(t0_unix_s=EPOCH_S + 0.4))
    utc.on_system_time(EPOCH_S, 0.0)
    assert utc.now_unix_s() == pytest.approx(EPOCH_S + 0.4) and utc.source == "host"
    # the floor: a host clock that reads a minute before it is not set, a minute after it is
    for dt_s, ok in ((-60.0, False), (60.0, True)):
        assert (UtcClock(SimClock(t0_unix_s=BUILD_FLOOR_UNIX_S + dt_s)).now_unix_s() is not None) is ok


# --- the ground process against the fake rover, over UDP -----------------------------------------
@dataclasses.dataclass
class _Run:
    gps_input: list
    commands: list
    source: str
    rtc_offset_us: int | None


def _ground_run(host_unix0_s: float, rtc_set_at_s: float | None, t_end_s: float = 6.0) -> _Run:
    """The ground process (the real GroundApp, its EKF started from two scene fixes at 1.25 / 1.35
    s) feeding the fake ArduRover over UDP for ``t_end_s`` on a simulated clock (50 ms steps)."""
    rover = FakeRover(rtc_set_at_s=rtc_set_at_s)
    clock = SimClock(t0_unix_s=host_unix0_s, t0_monotonic_s=0.0)
    cfg = load_ground_config(None, [f'autopilot.connection="udpout:127.0.0.1:{rover.port}"', 'camera.source="external"',
                                    "vehicle.ground_alt_amsl_m=10.0", "vehicle.origin_lat_deg=32.06",
                                    "vehicle.origin_lon_deg=118.79", "ekf.depth_odometry=false"])
    app = GroundApp(cfg, clock, _NoFrames())
    try:
        fix = SceneFix(1.25, np.array([2.0, 1.0]), np.eye(2) * 0.09, math.radians(35.0), math.radians(6.0), "eq8",
                       "SC03", 2, ranges_m=(8.0,), reference_image="SC03_E_035.jpg")
        t = 0.0
        while t < t_end_s - 1e-9:
            t = round(t + 0.05, 6)
            clock.set(t)
            rover.step(t)
            app.estimator.add_imu(_imu(t - 0.045, 10), t)
            if t in (1.25, 1.35):
                app.estimator.add_scene_fix(dataclasses.replace(fix, t_s=t), t)
            app.step()  # today: ValueError "before the GPS epoch" here, with the host clock at 1970
        rover.step(t + 0.05)
    finally:
        app.close()
        rover.close()
    return _Run(rover.received["GPS_INPUT"], rover.received["COMMAND_LONG"], app.unix.source, rover.rtc_offset_us)


def test_ground_with_its_clock_at_1970_takes_the_rovers_utc_and_keeps_running():
    run = _ground_run(0.0, rtc_set_at_s=0.0)
    assert len(run.gps_input) > 40 and run.source == "autopilot"
    # the rover's UTC at each arrival, one 50 ms step after it was sent (to the ms of time_week_ms)
    errs = [_utc_of(m) - (EPOCH_S + m["t_s"]) for m in run.gps_input]
    assert max(abs(e + 0.05) for e in errs) < 0.002, errs[:5]
    assert {m["time_week"] for m in run.gps_input} == {2349}
    # it asked for SYSTEM_TIME at start (ArduPilot streams it only where SRn_EXTRA3 asks), once
    assert [(c["command"], c["param1"], c["param2"]) for c in run.commands] == [(511, 2.0, 1e6)]


def test_ground_with_a_restored_clock_days_off_takes_the_rovers_utc():
    run = _ground_run(EPOCH_S - THREE_DAYS_S, rtc_set_at_s=0.0)
    assert run.gps_input and run.source == "autopilot"
    # today: three days early, a wrong week the autopilot's clock would keep
    assert max(abs(_utc_of(m) - (EPOCH_S + m["t_s"])) for m in run.gps_input) < 0.1


def test_ground_with_no_utc_anywhere_sends_time_unknown_and_says_why_once(caplog):
    with caplog.at_level(logging.WARNING):
        run = _ground_run(0.0, rtc_set_at_s=None)
    assert len(run.gps_input) > 40 and run.source == "none"
    assert all((m["time_week"], m["time_week_ms"]) == (0, 0) for m in run.gps_input)
    assert caplog.text.count("GPS time from nowhere: no UTC") == 1
    assert run.rtc_offset_us is None  # a week-0 GPS_INPUT did not set the rover's clock


# --- the companion in closed loop with the fake ArduCopter ---------------------------------------
def _companion_run(gps_denied_windows_s, host_unix0_s: float = 0.0, t_end_s: float = 8.0):
    """The companion (host clock at ``host_unix0_s``) and the fake ArduCopter, whose receiver has a
    fix outside ``gps_denied_windows_s``; the ground unit positions the UAV once the GPS is gone."""
    world = generate_world(3, "street")
    truth = simulate_truth(world, t_end_s + 1.0, 50.0, 3)
    intr = uav_intrinsics(640, 360)
    ap = FakeAutopilot(truth, world.origin, assets=WorldAssets(world), uav_intrinsics=intr,
                       gps_denied_windows_s=gps_denied_windows_s)
    partner_port = free_udp_port()
    cfg = load_config(CompanionConfig, None, [
        f'autopilot.connection="udpout:127.0.0.1:{ap.port}"', f'partner.connection="udpin:127.0.0.1:{partner_port}"',
        'camera.source="external"', "camera.width_px=640", "camera.height_px=360",
        f"camera.hfov_deg={math.degrees(2 * math.atan(intr.cx_px / intr.fx_px))!r}", "gimbal.rate_max_deg_s=90.0"])
    clock = SimClock(t0_unix_s=host_unix0_s)
    camera = SimCamera(ap, clock, 10.0)
    run = ClosedLoopRun(CompanionApp(cfg, clock, camera), ap, GroundUnit(truth, world.origin, partner_port), camera,
                        clock)
    try:
        run.run_until(t_end_s)  # today: ValueError "before the GPS epoch" at the first GPS_INPUT
    finally:
        run.close()
    return run


def test_companion_with_its_clock_at_1970_takes_the_autopilots_utc():
    run = _companion_run([(2.0, 1e9)])  # the receiver's fix until 2 s set the autopilot's clock
    gps = run.ap.received["GPS_INPUT"]
    assert len(gps) > 20 and run.ap.rtc_source == "receiver" and run.app.loop.utc.source == "autopilot"
    # the autopilot's UTC when it was sent (the fake reads it before it moves its clock on)
    errs = [_utc_of(m) - (EPOCH_S + m["t_s"]) for m in gps]
    assert max(abs(e) for e in errs) < 0.002, errs[:5]
    assert all(m["fix_type"] == 3 for m in gps[-10:])


def test_companion_with_no_utc_anywhere_sends_time_unknown(caplog):
    with caplog.at_level(logging.WARNING, logger="shared.process.utc_clock"):
        run = _companion_run([(0.0, 1e9)])  # no GPS since boot: the autopilot's SYSTEM_TIME says 0
    gps = run.ap.received["GPS_INPUT"]
    assert len(gps) > 20 and run.app.loop.utc.source == "none"
    assert all((m["time_week"], m["time_week_ms"]) == (0, 0) for m in gps)
    assert any(m["fix_type"] == 3 for m in gps)  # the position still goes out as a 3-D fix
    assert run.ap.rtc_offset_us is None  # ... and did not set the autopilot's clock
    assert caplog.text.count("no UTC") == 1


def test_the_fake_autopilots_system_time_is_its_rtc_as_ardupilot():
    """0 until a GPS time (GCS_MAVLINK::send_system_time sends 0 while AP_RTC is unset); then the
    time of the first GPS with a 3-D fix and a week, here a GPS_INPUT 3 days off, kept as ArduPilot
    keeps it (never backwards, never again while armed): why a wrong week must never be sent."""
    from pymavlink import mavutil

    world = generate_world(1, "street")
    ap = FakeAutopilot(simulate_truth(world, 4.0, 50.0, 1), world.origin, gps_denied_windows_s=[(0.0, 1e9)])
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ap.port}", source_system=1, source_component=191)
    got = []

    def step_to(t0, t1, send=None):
        for k in range(int(round((t1 - t0) / 0.01))):
            t = round(t0 + (k + 1) * 0.01, 6)
            if send is not None and k % 10 == 0:
                f = gps_input_fields(estimate(0, t_unix_s=send(t)))
                conn.mav.gps_input_send(**f)
            ap.step(t)
            while (m := conn.recv_match(type="SYSTEM_TIME", blocking=False)) is not None:
                got.append((t, m.time_unix_usec))

    try:
        conn.mav.heartbeat_send(18, 8, 0, 0, 4)  # the fake streams to whoever talks to it
        step_to(0.0, 1.5)
        assert got and all(us == 0 for _, us in got)
        n = len(got)
        step_to(1.5, 3.0, send=lambda t: EPOCH_S - THREE_DAYS_S + t)  # a companion on a restored clock
        assert ap.rtc_source == "gps_input"
        later = got[n + 1:]
        assert later and all(abs(us * 1e-6 - (EPOCH_S - THREE_DAYS_S + t)) < 0.2 for t, us in later)
        step_to(3.0, 4.0, send=lambda t: EPOCH_S + t)  # the right time now: the clock keeps the wrong one
        assert all(abs(us * 1e-6 - (EPOCH_S - THREE_DAYS_S + t)) < 0.2 for t, us in got[-3:])
    finally:
        ap.close()
        conn.close()
