"""Issue #20 items 1 and 2: never take our own feed or a wrong altitude datum for evidence.

1. ArduPilot reports our GPS_INPUT back in GPS_RAW_INT (measured on ArduPilot 4.7 SITL): the
   companion refuses the configuration that reads its "own GPS" there while feeding GPS_INPUT,
   ships one that reads the real receiver from GPS2_RAW, and recognises the echo at run time (an
   own-fix report at the position of a GPS_INPUT it sent) even when the start check is bypassed.
2. The ground unit's ``vehicle.ground_alt_amsl_m`` is required with a partner link; the companion
   uses an Eq. 16 height only when another source (GLOBAL_POSITION_INT.relative_alt, the
   rangefinder, the datum) confirms it; neither the UAV EKF nor the relative filter starts from
   one look.
"""

import dataclasses
import logging
import math
import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from companion.app import CompanionApp  # noqa: E402
from companion.config import CompanionConfig, FreshnessConfig, load_companion_config  # noqa: E402
from companion.echo import EchoDetector  # noqa: E402
from companion.inputs import VehicleInputs  # noqa: E402
from companion.positions import GROUND_POSITIONS_UAV, UAV_POSITIONS_GROUND, PositionSolver  # noqa: E402
from companion.tracking_task import Look  # noqa: E402
from ground.config import load_ground_config  # noqa: E402
from shared.estimation.cross_fix import CrossFixNoise  # noqa: E402
from shared.mavlink.autopilot_feed import AutopilotFeed, PositionEstimate  # noqa: E402
from shared.mavlink.link import SimClock  # noqa: E402
from shared.process.config import ConfigError, load_config  # noqa: E402
from sitl.assets import WorldAssets  # noqa: E402
from sitl.closed_loop import ClosedLoopRun, GroundUnit, SimCamera, free_udp_port  # noqa: E402
from sitl.fake_autopilot import FakeAutopilot  # noqa: E402
from sitl.render import uav_intrinsics  # noqa: E402
from sitl.trajectory import simulate_truth  # noqa: E402
from sitl.world import generate_world  # noqa: E402
from tests.test_companion_parts import wire  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
UAV_EXAMPLE = ROOT / "companion" / "uav.example.toml"
GROUND_EXAMPLE = ROOT / "ground" / "ground.example.toml"
LAT, LON = -35.3632620, 149.1652370


# --- 1. the echo --------------------------------------------------------------------------------
def test_feeding_gps_input_and_reading_the_own_fix_from_gps_raw_int_is_refused_at_start():
    with pytest.raises(ConfigError) as exc:
        load_companion_config(UAV_EXAMPLE, ["fallback.own_fix_message='GPS_RAW_INT'", "streams.gps_raw_int_hz=5"])
    text = str(exc.value)
    for words in ("output.mode", "fallback.role", "fallback.own_fix_message", "GPS2_RAW", "GPS1"):
        assert words in text, words
    # the combinations where GPS_RAW_INT is the real receiver, or the own fix is not used, start
    for ok in (["output.mode='vision'"], ["output.mode='odometry'"], ["fallback.role='ground_positions_uav'"]):
        load_companion_config(UAV_EXAMPLE, ["fallback.own_fix_message='GPS_RAW_INT'", "streams.gps_raw_int_hz=5",
                                            *ok])


def test_the_shipped_example_reads_the_real_receiver_from_gps2_raw():
    cfg = load_companion_config(UAV_EXAMPLE)
    assert (cfg.output.mode, cfg.fallback.role, cfg.fallback.own_fix_message) == ("gps_input", "auto", "GPS2_RAW")
    assert cfg.streams.rates_hz()["GPS2_RAW"] > 0 and CompanionConfig() == cfg


def _estimate(t_s: float, north_m: float) -> PositionEstimate:
    lat = LAT + north_m / 111_320.0
    return PositionEstimate(1.8e9 + t_s, int(t_s * 1e6), lat, LON, 634.0, (north_m, 0.0, -50.0), np.eye(3) * 0.5,
                            vel_ned_mps=(1.0, 0.0, 0.0), cov_vel_ned_m2ps2=np.eye(3) * 0.04, yaw_rad=0.0)


def test_our_gps_input_echoed_by_the_fake_autopilot_is_recognised_over_udp():
    """The real feed (shared.mavlink.autopilot_feed) sends GPS_INPUT over UDP to the fake ArduPilot; its
    GPS_RAW_INT echo is refused as the own fix, its GPS2_RAW (the receiver) is taken."""
    world = generate_world(1, "street")
    truth = simulate_truth(world, 10.0, 50.0, 1)
    ap = FakeAutopilot(truth, world.origin)
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ap.port}", source_system=1, source_component=191)
    clock = SimClock()
    echo = EchoDetector(0.05, 2.0)
    feed = AutopilotFeed(echo.wrap(lambda name, f: getattr(conn.mav, name.lower() + "_send")(**f), clock),
                         "gps_input", 1)
    on_gps1 = VehicleInputs(1, 2, "GPS_RAW_INT", echo=echo)
    on_gps2 = VehicleInputs(1, 2, "GPS2_RAW", echo=echo)
    got = []
    try:
        for k in range(1, 301):
            t = k * 0.01
            clock.set(t)
            if k % 10 == 0:
                feed.publish(_estimate(t, 0.1 * k), world.origin)
            ap.step(t)
            while (m := conn.recv_match(blocking=False)) is not None:
                got.append(m.get_type())
                on_gps1.handle(m, t)
                on_gps2.handle(m, t)
    finally:
        ap.close()
        conn.close()
    assert ap.gps_input_last is not None and ap.gps_input_last[1]["fix_type"] == 3  # the autopilot took it
    assert got.count("GPS_RAW_INT") >= 10 and got.count("GPS2_RAW") >= 10
    assert on_gps1.gps_fix_type is None and on_gps1.rejected["GPS_RAW_INT.echo"] >= 8
    assert on_gps2.gps_fix_type == 3 and not on_gps2.rejected
    assert echo.echoes >= 8 and echo.distance_to_sent_m(int(LAT * 1e7), int(LON * 1e7), 100.0) is None


@pytest.fixture(scope="module")
def echo_run():
    """The companion forced past the start check to read its own fix from GPS_RAW_INT, which the
    fake ArduPilot fills with our own GPS_INPUT (as ArduPilot does): NO_GPS until the first
    GPS_INPUT (so the ground positions the UAV from 1 s), then the echo of our feed, 3-D."""
    world = generate_world(3, "street")
    truth = simulate_truth(world, 22.0, 50.0, 3)
    intr = uav_intrinsics(640, 360)
    ap = FakeAutopilot(truth, world.origin, assets=WorldAssets(world), uav_intrinsics=intr,
                       gps_denied_windows_s=[(4.0, 1e9)])
    partner_port = free_udp_port()
    cfg = load_config(CompanionConfig, None, [
        f'autopilot.connection="udpout:127.0.0.1:{ap.port}"', f'partner.connection="udpin:127.0.0.1:{partner_port}"',
        'camera.source="external"', "camera.width_px=640", "camera.height_px=360",
        f"camera.hfov_deg={math.degrees(2 * math.atan(intr.cx_px / intr.fx_px))!r}", "gimbal.rate_max_deg_s=90.0",
        "streams.gps_raw_int_hz=5"])
    # the second line of defence: a setup that passed the start check but still reads the echo
    object.__setattr__(cfg, "fallback", dataclasses.replace(cfg.fallback, own_fix_message="GPS_RAW_INT"))
    clock = SimClock()
    camera = SimCamera(ap, clock, 10.0)
    app = CompanionApp(cfg, clock, camera)
    run = ClosedLoopRun(app, ap, GroundUnit(truth, world.origin, partner_port), camera, clock)
    run.run_until(22.0)
    yield run
    run.close()


def test_the_companion_does_not_take_its_own_echo_for_its_gps(echo_run):
    run = echo_run
    assert run.ap.gps_input_last is not None and run.ap.gps_input_last[1]["fix_type"] == 3  # the echo said 3-D
    assert run.app.inputs.rejected["GPS_RAW_INT.echo"] > 20
    assert run.app.echo.echoes > 20
    assert run.app.roles.role == GROUND_POSITIONS_UAV and run.app.roles.switches == 1, run.app.roles.events
    ok, why = run.app.loop.own_fix_ok(run.t_s)
    assert not ok and "echoes our GPS_INPUT" in why
    # the UAV was positioned from the ground all along: nothing went back to the ground unit as a fix
    assert not [t for t, _ in run.ground.received if t > 1.5]
    assert len(run.ap.received["GPS_INPUT"]) > 100


# --- 2. the datum -------------------------------------------------------------------------------
def test_ground_datum_is_required_with_a_partner_link():
    with pytest.raises(ConfigError, match=r"vehicle\.ground_alt_amsl_m .*required with partner\.connection"):
        load_ground_config(None, ['partner.connection="udpin:127.0.0.1:14560"'])
    load_ground_config(None, ['partner.connection="udpin:127.0.0.1:14560"', "vehicle.ground_alt_amsl_m=584.0"])
    load_ground_config(None, [])  # no partner: no datum needed (GPS_INPUT then carries no altitude)
    with pytest.raises(ConfigError, match="ground_alt_amsl_m"):
        load_ground_config(None, ["vehicle.ground_alt_amsl_m=1e6"])
    cfg = load_ground_config(GROUND_EXAMPLE)
    assert cfg.partner.connection and cfg.vehicle.ground_alt_amsl_m is not None


def uav_inputs(t_s: float, alt_amsl_m: float = 634.0, relative_alt_m: float = 50.0, range_m: float | None = None,
               partner_alt_amsl_m: float = 584.0, inputs=None):
    """The UAV's telemetry and the partner's FOLLOW_TARGET at ``t_s``, over the wire."""
    inputs = inputs or VehicleInputs(1, 2)
    ms = int(t_s * 1000)
    inputs.handle(wire(mavlink2.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)), t_s)
    if range_m is not None:
        inputs.handle(wire(mavlink2.MAVLink_distance_sensor_message(ms, 20, 13000, int(range_m * 100), 0, 0, 25,
                                                                     255)), t_s)
    inputs.handle(wire(mavlink2.MAVLink_global_position_int_message(ms, int(LAT * 1e7), int(LON * 1e7),
                                                                     int(alt_amsl_m * 1000),
                                                                     int(relative_alt_m * 1000), 0, 0, 0, 0)), t_s)
    ft = mavlink2.MAVLink_follow_target_message(ms, 7, int((LAT + 3e-4) * 1e7), int(LON * 1e7),
                                                partner_alt_amsl_m, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1, 0, 0, 0],
                                                [0, 0, 0], [0.25] * 3, 0)
    inputs.handle(wire(ft, sysid=2), t_s)
    return inputs


def down_look(t_s: float, depression_deg: float = 60.0) -> Look:
    e = math.radians(depression_deg)
    return Look(t_s, (320, 180), np.array([math.cos(e), 0.0, math.sin(e)]), np.eye(3))


def test_a_partner_at_0_m_amsl_gives_no_fix_without_a_confirming_height(caplog):
    """FOLLOW_TARGET alt = 0 (the datum left unset): our altitude 634 m would be the Eq. 16 height;
    GLOBAL_POSITION_INT.relative_alt says 50 m: refused and logged why."""
    inputs = uav_inputs(1.0, partner_alt_amsl_m=0.0)
    solver = PositionSolver(inputs, CrossFixNoise(), FreshnessConfig(), target_height_m=1.5)
    with caplog.at_level(logging.WARNING, logger="companion.positions"):
        for role in (GROUND_POSITIONS_UAV, UAV_POSITIONS_GROUND):
            assert solver.on_look(down_look(1.0), role, 1.0) is None
    assert solver.counts["height_disagree"] == 2 and not solver.ekf.initialised
    assert "datum 634.0 m is not confirmed by relative_alt 50.0 m" in caplog.text
    assert "ground_alt_amsl_m" in caplog.text
    # a fresh rangefinder that agrees with relative_alt is used; the wrong datum stays unused
    uav_inputs(1.1, partner_alt_amsl_m=0.0, range_m=50.0, inputs=inputs)
    fix = solver.on_look(down_look(1.1), UAV_POSITIONS_GROUND, 1.1)
    assert fix is not None and fix.range_m == pytest.approx((50.0 - 1.5) / math.tan(math.radians(60)), rel=1e-3)


def test_a_rangefinder_that_disagrees_with_both_other_heights_is_not_used(caplog):
    """The rangefinder reads 12 m (a roof under the UAV); datum and relative_alt agree on 50 m."""
    inputs = uav_inputs(1.0, range_m=12.0)
    solver = PositionSolver(inputs, CrossFixNoise(), FreshnessConfig(), target_height_m=1.5)
    with caplog.at_level(logging.WARNING, logger="companion.positions"):
        fix = solver.on_look(down_look(1.0), UAV_POSITIONS_GROUND, 1.0)
    assert fix is not None and fix.range_m == pytest.approx((50.0 - 1.5) / math.tan(math.radians(60)), rel=1e-3)
    assert "rangefinder 12.0 m is not confirmed" in caplog.text


def test_the_uav_ekf_does_not_start_from_one_look():
    inputs = uav_inputs(1.0)
    solver = PositionSolver(inputs, CrossFixNoise(), FreshnessConfig(), target_height_m=1.5)
    assert solver.on_look(down_look(1.0), GROUND_POSITIONS_UAV, 1.0) is not None
    assert not solver.ekf.initialised and solver.counts["awaiting_confirmation"] == 1
    assert solver.uav_estimate(1.0, 1.8e9, 2.0) is None  # nothing to send the autopilot yet
    # a second look 25 m off (a false detection) does not confirm it
    uav_inputs(1.1, inputs=inputs)
    assert solver.on_look(down_look(1.1, 45.0), GROUND_POSITIONS_UAV, 1.1) is not None
    assert not solver.ekf.initialised and solver.counts["unconfirmed"] == 1
    # two that agree start it
    uav_inputs(1.2, inputs=inputs)
    solver.on_look(down_look(1.2, 45.0), GROUND_POSITIONS_UAV, 1.2)
    assert solver.ekf.initialised and solver.counts["uav_fixes"] == 1
    assert solver.uav_estimate(1.2, 1.8e9, 2.0) is not None


def test_the_target_estimate_for_the_ground_unit_needs_two_agreeing_looks():
    inputs = uav_inputs(1.0)
    solver = PositionSolver(inputs, CrossFixNoise(), FreshnessConfig(), target_height_m=1.5)
    solver.on_look(down_look(1.0), UAV_POSITIONS_GROUND, 1.0)
    assert solver.target_estimate(1.0) is None  # one look: nothing published
    uav_inputs(1.1, inputs=inputs)
    solver.on_look(down_look(1.1, 30.0), UAV_POSITIONS_GROUND, 1.1)  # 57 m further: disagrees, restarts
    assert solver.relative.restarts == 1 and solver.target_estimate(1.1) is None
    uav_inputs(1.2, inputs=inputs)
    solver.on_look(down_look(1.2, 30.0), UAV_POSITIONS_GROUND, 1.2)
    est = solver.target_estimate(1.2)
    assert est is not None and est[5] == pytest.approx(math.hypot(48.5 / math.tan(math.radians(30)), 48.5), rel=0.01)
