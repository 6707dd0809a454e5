"""The gimbal attitude model matters: against a fake gimbal that reports like an ArduPilot servo
mount (body-frame joint demand), the companion positions the UAV well only when configured with the
``servo_joints`` model; reading the same quaternion as ``stabilised`` is measurably worse."""

import numpy as np
import pytest

from sitl.assets import WorldAssets
from sitl.closed_loop import start_closed_loop
from sitl.trajectory import simulate_truth
from sitl.world import generate_world


@pytest.fixture(scope="module")
def sim():
    world = generate_world(3, "street")
    truth = simulate_truth(world, 22.0, 50.0, 3)
    return world, truth, WorldAssets(world)


def _uav_errors_m(sim, model: str) -> np.ndarray:
    world, truth, assets = sim
    run = start_closed_loop(world, truth, assets, gps_denied_windows_s=[(4.0, 1e9)], gimbal_report="servo_joints",
                            overrides=["gimbal.rate_max_deg_s=90.0", f"gimbal.model='{model}'"])
    try:
        run.run_until(22.0)
        return run.gps_input_errors_m(t_from_s=8.0)
    finally:
        run.close()


def test_servo_mount_needs_the_servo_joints_model(sim):
    right = _uav_errors_m(sim, "servo_joints")
    wrong = _uav_errors_m(sim, "stabilised")
    assert len(right) > 50 and len(wrong) > 50
    # measured: servo_joints 0.13 m median / 0.35 m p95; stabilised 0.99 / 1.76 m (UAV tilt up to 8.8 deg)
    assert np.median(right) < 0.5
    assert np.median(wrong) > 3.0 * np.median(right)
