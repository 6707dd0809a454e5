"""The closed-loop harness's own pieces: the simulated camera behind the companion's camera port
(frame times, latency, stalls, the true target pixel) and the ground unit's FOLLOW_TARGET
(decoded by the companion's decoder, it matches the truth within the configured noise)."""

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from shared.geometry.geodesy import ned_from_enu, ned_from_geodetic  # noqa: E402
from shared.mavlink.link import SimClock  # noqa: E402
from shared.mavlink.mavlink_decode import decode_follow_target  # noqa: E402
from sitl.assets import WorldAssets  # noqa: E402
from sitl.closed_loop import GroundUnit, SimCamera, free_udp_port  # noqa: E402
from sitl.fake_autopilot import FakeAutopilot  # noqa: E402
from sitl.render import uav_intrinsics  # noqa: E402
from sitl.scenario import track_with_gimbal  # noqa: E402
from sitl.trajectory import simulate_truth  # noqa: E402
from sitl.world import generate_world  # noqa: E402


@pytest.fixture(scope="module")
def sim():
    world = generate_world(4, "street")
    return world, simulate_truth(world, 6.0, 50.0, 4)


def test_sim_camera_frame_times_latency_stall_and_true_pixel(sim):
    world, truth = sim
    ap = FakeAutopilot(truth, world.origin, assets=WorldAssets(world), uav_intrinsics=uav_intrinsics(320, 180))
    track_with_gimbal(truth)  # where a tracker would point the gimbal at t = 0: start the live one there
    ap.gimbal.pitch_rad, ap.gimbal.yaw_body_rad = float(truth.gimbal_pitch_rad[0]), float(truth.gimbal_yaw_body_rad[0])
    ap.gimbal.set_angles(ap.gimbal.pitch_rad, ap.gimbal.yaw_body_rad, yaw_earth=False)
    clock = SimClock()
    cam = SimCamera(ap, clock, fps=5.0, latency_s=0.1, stalls=[(1.0, 1.5)])
    got = []
    try:
        for k in range(1, 201):
            t = k * 0.01
            ap.step(t)
            clock.set(t)
            f = cam.read(0.0)
            if f is not None:
                got.append((round(t, 3), round(f.t_s, 3), f.image.shape))
    finally:
        ap.close()
    captured = [round(t, 3) for t, _ in cam.captured]
    assert captured == [0.01, 0.2, 0.4, 0.6, 0.8, 1.6, 1.8, 2.0]  # first read, then 5 fps; 1.0-1.4 stalled
    assert all(math.isclose(d - c, 0.1, abs_tol=0.011) for d, c, _ in got) and got[0][2] == (180, 320, 3)
    uv = cam.captured[0][1]
    assert np.all(np.isfinite(uv)) and abs(uv[0] - 160) < 40 and abs(uv[1] - 90) < 40


def test_ground_unit_follow_target_matches_truth(sim):
    world, truth = sim
    port = free_udp_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=191)
    gu = GroundUnit(truth, world.origin, port, rate_hz=10.0, sigma_m=0.5, seed=1)
    errs = []
    try:
        for k in range(1, 301):
            t = k * 0.01
            gu.step(t)
            while (m := rx.recv_match(type="FOLLOW_TARGET", blocking=False)) is not None:
                assert m.get_srcSystem() == 2
                s = decode_follow_target(m)
                p = ned_from_geodetic(s.lat_deg, s.lon_deg, s.alt_amsl_m, world.origin)
                ki = truth.index(t)
                errs.append(np.hypot(*(p[:2] - ned_from_enu(truth.ground_pos_enu[ki])[:2])))
                assert s.vel_ned_mps == pytest.approx(tuple(ned_from_enu(truth.ground_vel_enu[ki])), abs=1e-5)
    finally:
        gu.close()
        rx.close()
    assert 25 <= len(errs) <= 31 and gu.sent == len(errs)
    assert 0.2 < float(np.sqrt(np.mean(np.square(errs)))) / math.sqrt(2) < 0.9  # sigma 0.5 m per axis
