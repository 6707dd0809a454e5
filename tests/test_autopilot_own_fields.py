"""Issue #20 item 4: the companion never sends the autopilot its own altitude, vertical speed and
yaw back as if measured, nor a velocity that is only the start's prior ("stationary").

What ArduPilot does with each GPS_INPUT flag (``libraries/AP_GPS/AP_GPS_MAV.cpp``, EKF3
``readGpsData`` / ``SelectVelPosFusion``) decided how each field is marked:

- yaw: 0 = no yaw (a non-zero yaw is a GPS heading for EKF3 where EK3_SRC1_YAW names the GPS);
- vertical velocity: IGNORE_VEL_VERT (``have_vertical_velocity`` stays false, EKF3 fuses no GPS
  vertical velocity even with EK3_SRC1_VELZ = 3);
- altitude: still sent, with VDOP and VERTICAL_ACCURACY ignored, *not* IGNORE_ALT: with that flag
  ArduPilot does not keep a previous altitude, it sets the GPS altitude to 0 m AMSL
  (``Location loc = {}``; ``loc.alt`` only when the flag is clear) with the fix type unchanged,
  and EKF3 takes its origin's height from it when it has no origin yet;
- a velocity whose sigma is still the start's prior: VEL_HORIZ | VEL_VERT | SPEED_ACCURACY.

The stream is encoded with pymavlink and read back from a real UDP socket.
"""

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from companion.config import FreshnessConfig  # noqa: E402
from companion.inputs import VehicleInputs  # noqa: E402
from companion.positions import GROUND_POSITIONS_UAV, PositionSolver  # noqa: E402
from companion.tracking_task import Look  # noqa: E402
from shared.estimation.cross_fix import CrossFixNoise  # noqa: E402
from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_ned  # noqa: E402
from shared.mavlink.autopilot_feed import (  # noqa: E402
    IGNORE_ALT,
    IGNORE_SPEED_ACCURACY,
    IGNORE_VDOP,
    IGNORE_VEL_HORIZ,
    IGNORE_VEL_VERT,
    IGNORE_VERTICAL_ACCURACY,
    AutopilotFeed,
)
from tests.test_companion_parts import wire  # noqa: E402

GROUND = GeodeticOrigin(-35.3632620, 149.1652370, 584.0)  # the ground vehicle, standing; street 584 m AMSL
UAV_ALT_AMSL_M = 634.0  # 50 m above the street
ROOF_M = 1.5
SPEED_N_MPS = 5.0  # the UAV flies north at 5 m/s towards the ground vehicle
CLIMB_DOWN_MPS = 0.4  # and sinks 0.4 m/s (GLOBAL_POSITION_INT.vz: the autopilot's own)
YAW_DEG = 30.0  # ATTITUDE.yaw (the autopilot's own)


def _fly(solver, inputs, t_s: float) -> None:
    """The autopilot's telemetry at ``t_s``, over the wire (ATTITUDE, HIGHRES_IMU at 50 Hz through
    the solver's IMU path, GLOBAL_POSITION_INT), the partner's FOLLOW_TARGET, and a look at 10 Hz."""
    ms = int(round(t_s * 1000))
    north = -60.0 + SPEED_N_MPS * t_s
    lat, lon, _ = geodetic_from_ned(np.array([north, 0.0, 0.0]), GROUND)
    inputs.handle(wire(mavlink2.MAVLink_attitude_message(ms, 0.0, 0.0, math.radians(YAW_DEG), 0.0, 0.0, 0.0)), t_s)
    inputs.handle(wire(mavlink2.MAVLink_highres_imu_message(int(t_s * 1e6), 0.0, 0.0, -9.80665, 0.0, 0.0, 0.0,
                                                            0.0, 0.0, 0.0, 1000.0, 0.0, 0.0, 20.0, 0x3F)), t_s)
    if ms % 100:
        return
    inputs.handle(wire(mavlink2.MAVLink_global_position_int_message(
        ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(UAV_ALT_AMSL_M * 1000), 50_000,
        int(SPEED_N_MPS * 100), 0, int(CLIMB_DOWN_MPS * 100), 0)), t_s)
    ft = mavlink2.MAVLink_follow_target_message(ms, 7, int(round(GROUND.lat_deg * 1e7)),
                                                int(round(GROUND.lon_deg * 1e7)), GROUND.alt_m, [0.0, 0.0, 0.0],
                                                [0.0, 0.0, 0.0], [1, 0, 0, 0], [0, 0, 0], [0.25] * 3, 0)
    inputs.handle(wire(ft, sysid=2), t_s)
    los = np.array([-north, 0.0, 50.0 - ROOF_M])  # from the UAV to the roof marker
    solver.on_look(Look(t_s, (320, 180), los / np.linalg.norm(los), np.eye(3)), GROUND_POSITIONS_UAV, t_s)


@pytest.fixture(scope="module")
def stream():
    """A UAV started from two looks and flown 6 s at 5 m/s: every GPS_INPUT the real feed sent,
    as a receiver on UDP decoded it, with the solver's state at each."""
    inputs = VehicleInputs(1, 2)
    solver = PositionSolver(inputs, CrossFixNoise(), FreshnessConfig(), target_height_m=ROOF_M)
    inputs.imu_listeners.append(solver.on_imu)
    rx = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255)
    port = rx.port.getsockname()[1]
    tx = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=191)
    feed = AutopilotFeed(lambda name, f: getattr(tx.mav, name.lower() + "_send")(**f), "gps_input", 1)
    out = []
    try:
        for k in range(1, 301):
            t = round(k * 0.02, 6)
            _fly(solver, inputs, t)
            if k % 5 == 0:
                est = solver.uav_estimate(t, 1.8e9 + t, 2.0)
                if est is not None:
                    feed.publish(est, solver.origin)
                    m = rx.recv_match(type="GPS_INPUT", blocking=True, timeout=2.0)
                    assert m is not None, "GPS_INPUT did not arrive over UDP"
                    out.append((t, m.to_dict(), math.sqrt(solver.ekf.P[2, 2])))
    finally:
        tx.close()
        rx.close()
    assert solver.counts["uav_fixes"] > 40 and out
    return out


def test_the_autopilots_own_altitude_vertical_speed_and_yaw_are_not_sent_as_measured(stream):
    for _, f, _ in stream:
        assert f["yaw"] == 0  # not ATTITUDE's 30 deg back as a GPS heading (3000 cdeg today)
        assert f["ignore_flags"] & IGNORE_VEL_VERT and f["vd"] == 0.0  # not GLOBAL_POSITION_INT.vz
        # the altitude is GLOBAL_POSITION_INT's, sent (IGNORE_ALT would make ArduPilot's GPS say
        # 0 m AMSL), without a vertical accuracy we never measured
        assert not f["ignore_flags"] & IGNORE_ALT and f["alt"] == pytest.approx(UAV_ALT_AMSL_M)
        assert f["ignore_flags"] & (IGNORE_VDOP | IGNORE_VERTICAL_ACCURACY) == IGNORE_VDOP | IGNORE_VERTICAL_ACCURACY
        assert f["fix_type"] == (3 if f["horiz_accuracy"] <= 2.5 else 2), f  # 3-D within EKF3's gate (process.health)


def test_a_velocity_that_is_only_the_starts_prior_is_sent_as_unknown(stream):
    t0, first, _ = stream[0]
    # right after the start from two looks: no velocity (today: vn = ve = 0 claimed at 1.5 m/s)
    no_vel = IGNORE_VEL_HORIZ | IGNORE_SPEED_ACCURACY
    assert first["ignore_flags"] & no_vel == no_vel
    known = [(t, f, s) for t, f, s in stream if not f["ignore_flags"] & IGNORE_VEL_HORIZ]
    assert known, "the velocity never became known"
    t_known, f, sigma = known[0]
    # measured: known 1.6 s after the first GPS_INPUT, vn 4.98 m/s, speed accuracy 0.88 m/s (with a
    # 1 m/s prior: known after 1.3 s at vn 2.96 m/s, speed accuracy 0.93: 2.2 of it short)
    assert t_known - t0 < 3.0
    # once sent, it is the UAV's velocity within its claimed accuracy (a 1 m/s prior around 0 pulls
    # it to about half the speed when its sigma first drops below 0.7 m/s)
    for _, f, _ in known:
        assert abs(f["vn"] - SPEED_N_MPS) <= 2.0 * f["speed_accuracy"] and f["speed_accuracy"] < 1.0
        assert abs(f["ve"]) <= 2.0 * f["speed_accuracy"]
    assert abs(known[-1][1]["vn"] - SPEED_N_MPS) < 0.3


def test_the_uavs_velocity_is_never_claimed_better_than_its_floor():
    """``noise.sigma_velocity_floor_mps`` (companion.estimates.VELOCITY_FLOOR_SIGMA_MPS): the same flight
    with the floor and without (0): the same velocity, known at the same moments, and each axis' sigma
    the larger of the EKF's and the floor, so speed_accuracy (the horizontal part: the vertical one is
    the autopilot's own) = sqrt(max(P_nn, f^2) + max(P_ee, f^2))."""
    from companion.estimates import VELOCITY_FLOOR_SIGMA_MPS
    from shared.mavlink.autopilot_feed import gps_input_fields

    def fly(floor_mps):
        inputs = VehicleInputs(1, 2)
        solver = PositionSolver(inputs, CrossFixNoise(), FreshnessConfig(), target_height_m=ROOF_M,
                                sigma_velocity_floor_mps=floor_mps)
        inputs.imu_listeners.append(solver.on_imu)
        out = []
        for k in range(1, 301):
            t = round(k * 0.02, 6)
            _fly(solver, inputs, t)
            if k % 5 == 0 and (est := solver.uav_estimate(t, 1.8e9 + t, 2.0)) is not None:
                out.append((gps_input_fields(est), float(solver.ekf.P[2, 2]), float(solver.ekf.P[3, 3])))
        return out

    assert 0.0 < VELOCITY_FLOOR_SIGMA_MPS <= 0.7
    floor = 0.5  # above this short flight's EKF sigma once it settles (the default bites on longer flights)
    with_floor, without = fly(floor), fly(0.0)
    assert len(with_floor) == len(without) > 40
    n_floored = 0
    for (f, p_nn, p_ee), (g, q_nn, q_ee) in zip(with_floor, without, strict=True):
        assert (f["vn"], f["ve"], f["ignore_flags"]) == (g["vn"], g["ve"], g["ignore_flags"])
        assert (p_nn, p_ee) == (q_nn, q_ee)  # the floor is in what is sent, not in the filter
        if f["ignore_flags"] & IGNORE_VEL_HORIZ:
            continue
        assert g["speed_accuracy"] == pytest.approx(math.sqrt(p_nn + p_ee), rel=1e-6)
        assert f["speed_accuracy"] == pytest.approx(math.sqrt(max(p_nn, floor ** 2) + max(p_ee, floor ** 2)), rel=1e-6)
        n_floored += f["speed_accuracy"] > g["speed_accuracy"] * 1.01
    assert n_floored > 10  # this flight's EKF claims better than the floor once its velocity settles


def test_the_velocity_floor_is_the_configs_and_checked():
    """``noise.sigma_velocity_floor_mps`` reaches what the companion sends; outside 0..0.7 m/s (above it the
    velocity would be reported unknown) the config is refused, naming the key."""
    from companion.app import CompanionApp
    from companion.config import CompanionConfig
    from shared.mavlink.link import SimClock
    from shared.process.config import load_config
    from sitl.closed_loop import free_udp_port

    base = [f'autopilot.connection="udpout:127.0.0.1:{free_udp_port()}"', 'partner.connection=""',
            'camera.source="none"']
    app = CompanionApp(load_config(CompanionConfig, None, base + ["noise.sigma_velocity_floor_mps=0.45"]), SimClock(),
                       None)
    try:
        assert app.solver.estimates.velocity_floor_var_m2ps2 == pytest.approx(0.45 ** 2)
    finally:
        app.close()
    for bad in ("0.8", "-0.1", "nan"):
        with pytest.raises(ValueError, match="sigma_velocity_floor_mps"):
            load_config(CompanionConfig, None, base + [f"noise.sigma_velocity_floor_mps={bad}"])
