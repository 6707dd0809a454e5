"""A look is fused where the UAV was when its frame was taken, not where it is when the frame has been
processed (:meth:`shared.estimation.ins_ekf.PlanarInsEkf.update_position`'s ``age_s``, the EKF's state
time kept by :class:`companion.uav_track.UavTrack`).

On ArduCopter 4.7 SITL (the flight of ``tests/test_ardupilot_copter.py``) the looks reached the UAV EKF
0.08 s after their frame (median; 0.18 s p95) on a quiet machine; with each frame's detection 0.1 s (wall)
slower, as on a slower host, 0.48 s. Fused as current, the companion's fix then trailed the UAV on the
5 m/s legs: 12.9 % of its 3-D fixes beyond twice their claim (CI's run of stop 34: 14.3 %), the
autopilot's own p95 9.8 m. Here the UAV flies north at 5 m/s and every look arrives 0.3 s after its
frame, through the real solver (its IMU path, its inputs decoded from real MAVLink bytes)."""

import os
from collections import deque
from types import SimpleNamespace

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from companion.config import FreshnessConfig  # noqa: E402
from companion.control_loop import CompanionLoop, sample_times_s  # noqa: E402
from companion.inputs import VehicleInputs  # noqa: E402
from companion.positions import GROUND_POSITIONS_UAV, PositionSolver  # noqa: E402
from companion.tracking_task import Look  # noqa: E402
from companion.uav_track import IMU_SILENT_S  # noqa: E402
from shared.estimation.cross_fix import CrossFixNoise  # noqa: E402
from shared.estimation.ins_ekf import MAX_FIX_AGE_S  # noqa: E402
from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_ned  # noqa: E402
from tests.test_companion_parts import wire  # noqa: E402

GROUND = GeodeticOrigin(-35.3632620, 149.1652370, 584.0)  # the ground vehicle, standing
UAV_ALT_AMSL_M = 634.0  # 50 m above the street
ROOF_M = 1.5
SPEED_N_MPS = 5.0
LOOK_DELAY_S = 0.3  # each frame reaches the solver this long after it was taken


def north_m(t_s: float) -> float:
    return -60.0 + SPEED_N_MPS * t_s


def fly(look_delay_s: float, duration_s: float = 8.0) -> tuple[PositionSolver, list[float]]:
    """The flight with every look ``look_delay_s`` late; returns the solver and the EKF's north error
    against the truth (m) after each look of the last 4 s."""
    inputs = VehicleInputs(1, 2)
    solver = PositionSolver(inputs, CrossFixNoise(), FreshnessConfig(), target_height_m=ROOF_M)
    inputs.imu_listeners.append(solver.on_imu)
    errors = []
    for k in range(1, int(round(duration_s / 0.02)) + 1):
        t_s = round(k * 0.02, 6)
        ms = int(round(t_s * 1000))
        inputs.handle(wire(mavlink2.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)), t_s)
        inputs.handle(wire(mavlink2.MAVLink_highres_imu_message(int(t_s * 1e6), 0.0, 0.0, -9.80665, 0.0, 0.0, 0.0,
                                                                0.0, 0.0, 0.0, 1000.0, 0.0, 0.0, 20.0, 0x3F)), t_s)
        if ms % 100:
            continue
        lat, lon, _ = geodetic_from_ned(np.array([north_m(t_s), 0.0, 0.0]), GROUND)
        inputs.handle(wire(mavlink2.MAVLink_global_position_int_message(
            ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(UAV_ALT_AMSL_M * 1000), 50_000,
            int(SPEED_N_MPS * 100), 0, 0, 0)), t_s)
        ft = mavlink2.MAVLink_follow_target_message(ms, 7, int(round(GROUND.lat_deg * 1e7)),
                                                    int(round(GROUND.lon_deg * 1e7)), GROUND.alt_m, [0.0, 0.0, 0.0],
                                                    [0.0, 0.0, 0.0], [1, 0, 0, 0], [0, 0, 0], [0.25] * 3, 0)
        inputs.handle(wire(ft, sysid=2), t_s)
        t_frame_s = t_s - look_delay_s
        if t_frame_s <= 0.0:
            continue
        los = np.array([-north_m(t_frame_s), 0.0, 50.0 - ROOF_M])  # from the UAV, when the frame was taken
        solver.on_look(Look(t_frame_s, (320, 180), los / np.linalg.norm(los), np.eye(3)), GROUND_POSITIONS_UAV, t_s)
        if solver.ekf.initialised and t_s > duration_s - 4.0:
            truth = solver.ned(lat, lon, UAV_ALT_AMSL_M)
            errors.append(float(solver.ekf.position_ne_m[0] - truth[0]))
    return solver, errors


def test_a_late_look_is_fused_where_the_uav_was_when_its_frame_was_taken():
    solver, errors = fly(LOOK_DELAY_S)
    assert solver.counts["uav_fixes"] > 50 and solver.counts["ekf_rejected"] == 0, solver.counts
    # fused as current the EKF settles 5 m/s x 0.3 s = 1.5 m behind (measured on the old code: -1.50 m all
    # through the last 4 s); where the UAV was, within a few cm (the looks here carry no noise)
    assert max(abs(e) for e in errors) < 0.15, (min(errors), max(errors))
    assert solver.track.fix_age_s(solver.track.state_t_s - LOOK_DELAY_S) == pytest.approx(LOOK_DELAY_S)


def test_the_age_is_bounded_and_none_without_a_moving_state():
    solver, _ = fly(0.0, duration_s=0.5)
    track = solver.track
    assert track.state_t_s is not None and track.fix_age_s(track.state_t_s) == 0.0
    assert track.fix_age_s(track.state_t_s - 60.0) == pytest.approx(MAX_FIX_AGE_S)  # not a minute
    assert track.fix_age_s(track.state_t_s + 0.1) == pytest.approx(-0.1)  # the IMU a sample behind
    # the IMU silent (no predict for more than IMU_SILENT_S): the state holds still, fused as current
    assert track.fix_age_s(track.state_t_s + IMU_SILENT_S + 0.1) == 0.0
    track.state_t_s = None
    assert track.fix_age_s(123.0) == 0.0


def test_a_burst_of_telemetry_is_placed_by_the_autopilots_own_clock():
    """A hand-worked table: samples every 0.1 s of the autopilot's clock, the first three received 0.02 s
    after they were stamped, then a stall, and the next 20 (2 s of them) all received at once at 2.32 s.
    Their own times are the boot time plus the fastest delay (0.02 s): a frame taken at 2.3 s pairs with the
    newest sample, not with the burst's oldest (1.9 s stale) as by receive time."""
    t_boot = [round(0.1 * k, 6) for k in range(23)]
    t_rx = [t + 0.02 for t in t_boot[:3]] + [2.32] * 20
    times = sample_times_s(t_rx, t_boot)
    np.testing.assert_allclose(times, np.asarray(t_boot) + 0.02, atol=1e-9)
    history = deque((r, b, f"R{k}") for k, (r, b) in enumerate(zip(t_rx, t_boot, strict=True)))
    loop = SimpleNamespace(gimbal_history=history, cfg=SimpleNamespace(freshness=FreshnessConfig()))
    assert CompanionLoop._gimbal_R_at(loop, 2.3) == "R22"  # by receive time: R3, the burst's first
    assert CompanionLoop._gimbal_R_at(loop, 1.0) == "R10"
    assert CompanionLoop._gimbal_R_at(loop, 3.0) is None  # 0.78 s after the newest: stale
    # boot times that go back (a reboot) or stand still (no clock): the receive times
    np.testing.assert_allclose(sample_times_s([1.0, 1.1, 1.2], [5.0, 0.1, 0.2]), [1.0, 1.1, 1.2])
    np.testing.assert_allclose(sample_times_s([1.0, 1.1, 1.2], [0.0, 0.0, 0.0]), [1.0, 1.1, 1.2])
