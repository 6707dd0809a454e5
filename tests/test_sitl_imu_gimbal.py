"""IMU consistency with the truth (dead reckoning within the expected drift) and the gimbal model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.geometry.conversion import accel_ned_from_imu
from shared.geometry.geodesy import ned_from_enu
from shared.geometry.rotations import R_from_quat, integrate_quat_body_rates, quat_from_euler
from sitl.gimbal import GimbalModel
from sitl.imu import ImuNoise, expected_position_drift_m, simulate_imu
from sitl.trajectory import DT_S, simulate_truth
from sitl.world import generate_world


@pytest.fixture(scope="module")
def truth():
    return simulate_truth(generate_world(7, "street"), 40.0, 50.0, 7)


def _dead_reckon(truth, imu, k0: int, k1: int, remove_bias: bool):
    """Strapdown integration of the ground camera head's IMU from the true state at k0 (NED)."""
    gyro = imu.gyro_rad_s - (imu.gyro_bias_rad_s if remove_bias else 0.0)
    acc = imu.accel_mps2 - (imu.accel_bias_mps2 if remove_bias else 0.0)
    q = quat_from_euler(0.0, 0.0, float(truth.ground_cam_yaw_rad[k0]))
    p = ned_from_enu(truth.ground_cam_pos_enu[k0])
    v = ned_from_enu(truth.ground_vel_enu[k0])
    a_prev = accel_ned_from_imu(acc[k0], R_from_quat(q))
    for k in range(k0, k1):
        q = integrate_quat_body_rates(q, 0.5 * (gyro[k] + gyro[k + 1]), DT_S)
        a = accel_ned_from_imu(acc[k + 1], R_from_quat(q))
        v_new = v + 0.5 * (a_prev + a) * DT_S
        p = p + 0.5 * (v + v_new) * DT_S
        v, a_prev = v_new, a
    return p, q


def test_noiseless_imu_integrates_to_the_truth(truth):
    imu = simulate_imu(truth.t_s, truth.ground_omega_body, truth.ground_f_body, np.random.default_rng(0),
                       ImuNoise(0.0, 0.0, 0.0, 0.0))
    k0, k1 = 0, int(20.0 / DT_S)
    p, q = _dead_reckon(truth, imu, k0, k1, remove_bias=True)
    err = np.linalg.norm(p[:2] - ned_from_enu(truth.ground_cam_pos_enu[k1])[:2])
    assert err < 0.05, f"noiseless dead reckoning off by {err:.3f} m after 20 s"
    yaw = math.atan2(R_from_quat(q)[1, 0], R_from_quat(q)[0, 0])
    assert abs(math.remainder(yaw - truth.ground_cam_yaw_rad[k1], 2 * math.pi)) < 1e-3


def test_noisy_imu_drift_matches_the_noise_model(truth):
    noise = ImuNoise()
    T = 10.0
    k1 = int(T / DT_S)
    errs = []
    for seed in range(6):
        imu = simulate_imu(truth.t_s, truth.ground_omega_body, truth.ground_f_body, np.random.default_rng(seed), noise)
        p, _ = _dead_reckon(truth, imu, 0, k1, remove_bias=True)
        errs.append(p[:2] - ned_from_enu(truth.ground_cam_pos_enu[k1])[:2])
    sigma = expected_position_drift_m(noise, DT_S, T)
    errs = np.array(errs)
    assert np.abs(errs).max() < 5 * sigma, (np.abs(errs).max(), sigma)
    rms_ratio = float(np.sqrt(np.mean(errs ** 2)) / sigma)
    assert 0.3 < rms_ratio < 2.0, f"drift {rms_ratio:.2f} x the noise model: IMU and model disagree"
    # with the biases left in, the error is dominated by b T^2 / 2: far larger
    imu = simulate_imu(truth.t_s, truth.ground_omega_body, truth.ground_f_body, np.random.default_rng(9),
                       ImuNoise(0.0, 0.0, 0.05, 0.0))
    p, _ = _dead_reckon(truth, imu, 0, k1, remove_bias=False)
    b_h = np.linalg.norm(imu.accel_bias_mps2[:2])
    err = np.linalg.norm(p[:2] - ned_from_enu(truth.ground_cam_pos_enu[k1])[:2])
    assert err == pytest.approx(0.5 * b_h * T * T, rel=0.5, abs=0.05)


def test_truth_derivatives_are_consistent(truth):
    v_num = np.gradient(truth.uav_pos_enu, DT_S, axis=0)
    assert np.percentile(np.abs(v_num - truth.uav_vel_enu), 99) < 0.02
    v_num = np.gradient(truth.ground_pos_enu, DT_S, axis=0)
    assert np.percentile(np.abs(v_num - truth.ground_vel_enu), 99) < 0.01
    # UAV lags and overtakes the ground vehicle
    fwd = np.stack([np.sin(truth.ground_yaw_rad), np.cos(truth.ground_yaw_rad)], axis=1)
    along = np.sum((truth.uav_pos_enu[:, :2] - truth.ground_pos_enu[:, :2]) * fwd, axis=1)
    assert along.min() < -5 and along.max() > 2
    assert truth.ground_stopped.any() and not truth.ground_stopped.all()
    assert np.abs(truth.ground_pan_rad).max() > math.radians(50)


def test_gimbal_angle_target_first_order_lag_and_rate_limit():
    g = GimbalModel(pitch_rad=0.0)
    g.set_angles(math.radians(-60), math.radians(90), yaw_earth=False)
    t, pitches, yaws = 0.0, [], []
    for _ in range(400):
        t += 0.005
        g.step(t, 0.005, vehicle_yaw_rad=0.3)
        pitches.append(g.pitch_rad)
        yaws.append(g.yaw_body_rad)
    rates = np.abs(np.diff(yaws)) / 0.005
    assert rates.max() <= g.limits.yaw_rate_max_rad_s + 1e-9
    assert g.pitch_rad == pytest.approx(math.radians(-60), abs=1e-3)
    assert g.yaw_body_rad == pytest.approx(math.radians(90), abs=1e-3)
    assert g.device_flags == 44
    # earth-frame yaw lock counter-rotates against the vehicle's yaw
    g.set_angles(math.radians(-45), math.radians(10), yaw_earth=True)
    assert g.device_flags == 60
    yaw_v = 0.0
    for _ in range(600):
        t += 0.005
        yaw_v += math.radians(20) * 0.005
        g.step(t, 0.005, yaw_v, math.radians(20))
    assert g.earth_angles(yaw_v)[2] == pytest.approx(math.radians(10), abs=2e-3)


@pytest.mark.parametrize("timeout_s,expect_moving", [(3.0, False), (None, True)])
def test_gimbal_rate_targets_time_out_or_keep_turning(timeout_s, expect_moving):
    g = GimbalModel(rate_timeout_s=timeout_s, pitch_rad=0.0)
    g.set_rates(0.0, 0.0, math.radians(10), yaw_earth=False)
    t = 0.0
    for _ in range(int(5.0 / 0.005)):
        t += 0.005
        g.step(t, 0.005, 0.0)
    y5 = g.yaw_body_rad
    for _ in range(int(1.0 / 0.005)):
        t += 0.005
        g.step(t, 0.005, 0.0)
    moved = abs(g.yaw_body_rad - y5)
    if expect_moving:
        assert moved == pytest.approx(math.radians(10), rel=0.05)
        assert y5 == pytest.approx(math.radians(50), rel=0.05)
    else:
        assert moved < 1e-6
        assert y5 == pytest.approx(math.radians(30), rel=0.05)  # 3 s of turning, then stopped
