"""The depth odometer's reading is the mean speed between its two frames, not the speed at the second
one (``ground.odometry.OdometerSpeed.t0_s`` / ``t1_s``). Fused as the speed at the frame's time, a
reading lags half its interval times the acceleration. Found on the firmware-flown ArduRover
(2026-12-22, no UAV fixes): at the drive-off, 1 m/s^2 and 3-4 frames/s, the odometer read 0.10-0.19 m/s
under SIM_STATE's speed, the EKF's speed followed it (and its accelerometer bias took up the
difference: +0.011 m/s^2), and our fix fell 1.07 m further behind along the track between the first
0.3 m/s and the 4 m/s cruise.
:meth:`ground.ins_driver.InsDriver.boresight_speed_lead_mps` carries the mean to the state's time with
the IMU's own change of the speed; checked here against the closed forms of constant acceleration and
of a turning camera."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ground.camera import ImuSample
from ground.config import load_ground_config
from ground.estimator import GroundEstimator
from ground.scene_fix import SceneFix

G = 9.80665
IMU_DT_S = 0.005


def _estimator() -> GroundEstimator:
    cfg = load_ground_config(None, ["vehicle.ground_alt_amsl_m=10.0", "vehicle.origin_lat_deg=32.06",
                                    "vehicle.origin_lon_deg=118.79"])
    return GroundEstimator(cfg)


def _batch(t0_s: float, t1_s: float, accel_fwd_mps2: float = 0.0, gyro_z_rad_s: float = 0.0) -> list:
    n = round((t1_s - t0_s) / IMU_DT_S)
    out = []
    for i in range(1, n + 1):
        t = t0_s + i * IMU_DT_S
        out += [ImuSample(t, "accel", (accel_fwd_mps2, 0.0, -G)), ImuSample(t, "gyro", (0.0, 0.0, gyro_z_rad_s))]
    return out


def _started(heading_rad: float = math.pi / 2, t_s: float = 1.25) -> GroundEstimator:
    """A confirmed start at rest, facing ``heading_rad`` (two independent views)."""
    est = _estimator()
    est.add_imu(_batch(t_s - 1.25, t_s), t_s)
    for photo in ("a.jpg", "b.jpg"):
        est.add_scene_fix(SceneFix(t_s, np.zeros(2), np.eye(2) * 0.25, heading_rad, 0.02, "resection", "S", 2,
                                   reference_image=photo), t_s)
    assert est.confirmed
    return est


def test_the_lead_is_half_the_interval_times_the_acceleration_and_all_of_it_past_the_second_frame():
    """Constant acceleration a from the state's velocity: the mean speed over [t0, t1] is a T / 2 under the
    speed at t1, and a further a (t_state - t1) under the speed at the state's time; an interval older
    than the steps kept since the start (or none) is unknown."""
    est = _started()
    a, t = 0.8, 1.25
    est.add_frame_time(t + 0.5, t + 0.5)
    est.add_imu(_batch(t, t + 0.5, a), t + 0.5)
    t_state = t + 0.5
    assert est.ins.boresight_speed_lead_mps(t_state - 0.25, t_state) == pytest.approx(a * 0.25 / 2, abs=1e-3)
    assert est.ins.boresight_speed_lead_mps(t_state - 0.4, t_state - 0.1) == pytest.approx(a * (0.3 / 2 + 0.1),
                                                                                            abs=1e-3)
    assert est.ins.boresight_speed_lead_mps(t - 0.5, t) is None  # before the start: no IMU step kept
    assert est.ins.boresight_speed_lead_mps(t_state, t_state) is None


def test_a_turning_camera_carries_the_lead_of_its_boresight_turning_across_the_motion():
    """The camera (the state's heading) turns at w while the vehicle moves at a constant v along north: the
    boresight speed is v cos(psi(s)), psi = w (s - t_a) from north, no acceleration at all. Its mean over
    [t0, t1] against its value at t1 is the closed form v (cos psi1 - (sin psi1 - sin psi0) / (w T))."""
    est = _started(heading_rad=0.0)
    v, w, t = 2.0, 0.4, 1.25
    ekf = est.ekf
    ekf.update_velocity((v, 0.0), np.eye(2) * 1e-8)  # moving north at v (measured)
    est.ins.hold_no_sideslip(5.0)  # the camera turns across the motion: the vehicle's axis is not the camera's
    est.add_frame_time(t + 1.0, t + 1.0)
    est.add_imu(_batch(t, t + 1.0, 0.0, w), t + 1.0)
    psi = float(ekf.x[4])
    assert psi == pytest.approx(w * 1.0, abs=1e-3)
    assert float(ekf.x[2]) == pytest.approx(v, abs=1e-3) and abs(float(ekf.x[3])) < 1e-3
    T = 0.3
    psi0, psi1 = psi - w * T, psi
    closed = v * (math.cos(psi1) - (math.sin(psi1) - math.sin(psi0)) / (w * T))
    assert est.ins.boresight_speed_lead_mps(t + 1.0 - T, t + 1.0) == pytest.approx(closed, abs=2e-3)
    assert closed < -0.02  # the boresight speed falls as it turns away: the mean is above the end's


@pytest.mark.parametrize("with_interval", [True, False])
def test_a_drive_off_keeps_the_speed_when_the_odometers_mean_speed_is_fused_as_one(with_interval):
    """A confirmed start facing east, then 1 s cruising at 2 m/s (measured), then 3 s at 1 m/s^2 forward:
    the IMU exact, and a reading every 0.3 s the mean speed between its frames (the closed form, to 0.01
    m/s). Fused over its interval, the EKF's speed at the end is the truth's 5 m/s within 0.03 m/s, its
    position within 0.05 m of the closed form, and it learns no accelerometer bias (measured: 0.000 m/s,
    0.001 m, -0.0001 m/s^2). Fused as the speed at the second frame (the old path, what a reading without
    its frames' times still gets), it lags: -0.18 m/s, -0.44 m, and a bias of +0.041 m/s^2 learned."""
    est = _started()
    t, dt = 1.25, 0.3
    ekf = est.ekf
    ekf.update_velocity((0.0, 2.0), np.eye(2) * 1e-4)  # the cruise's 2 m/s east, already measured

    def v_true(s):
        return 2.0 + max(s - 2.25, 0.0)  # 2 m/s until 2.25 s, then + 1 m/s^2

    def x_true(s):
        return 2.0 * (s - 1.25) + 0.5 * max(s - 2.25, 0.0) ** 2

    while t < 5.2:
        t1 = t + dt
        n = round(dt / IMU_DT_S)
        batch = []
        for i in range(1, n + 1):
            s = t + i * IMU_DT_S
            a = 1.0 if s > 2.25 + 1e-9 else 0.0
            batch += [ImuSample(s, "accel", (a, 0.0, -G)), ImuSample(s, "gyro", (0.0, 0.0, 0.0))]
        est.add_frame_time(t1, t1)
        est.add_imu(batch, t1)
        mean = (x_true(t1) - x_true(t)) / dt
        est.add_forward_speed(round(mean, 2), 0.05, t1, None, None, (t, t1) if with_interval else None)
        t = t1
    assert est.counts.get("zupt_accepted", 0) == 0  # never taken for standing
    v_err = float(ekf.x[3]) - v_true(t)
    x_err = float(ekf.x[1]) - x_true(t)
    bias = float(ekf.x[5])  # the forward accelerometer bias the readings taught it (the IMU has none)
    if with_interval:
        assert abs(v_err) < 0.03 and abs(x_err) < 0.05 and abs(bias) < 0.005, (v_err, x_err, bias)
    else:
        assert v_err < -0.1 and x_err < -0.3 and bias > 0.02, (v_err, x_err, bias)
