"""Gimbal tracking loop in closed loop against a rate-limited, lagging, delayed gimbal model and
a moving target rendered through the camera model (Eq. 13-15)."""

import math
from collections import deque

import numpy as np
import pytest

from shared.estimation.tracking import (
    LosVectorRate,
    PiGains,
    PiRateController,
    PixelTrack,
    gimbal_axis_errors,
    los_ned_from_pixel,
    los_yaw_pitch_rates,
    max_stable_kp,
    search_pattern,
)
from shared.geometry.camera import CameraIntrinsics, pixel_from_ned_point, yaw_pitch_from_ned
from shared.geometry.rotations import R_ned_from_body_euler
from shared.mavlink.gimbal_commands import (
    FLAGS_YAW_FOLLOW,
    FLAGS_YAW_LOCK,
    GimbalLimits,
    do_mount_control_command,
    gimbal_manager_configure_command,
    gimbal_manager_set_attitude_rates,
    gimbal_manager_set_pitchyaw_rates,
    set_message_interval_command,
)

CAM = CameraIntrinsics.from_hfov(1280, 720, math.radians(70))


def circle_path(t):
    if t < 6.0:
        return np.array([30.0, -15.0 + 5.0 * t, 0.0])
    a = (t - 6.0) * 5.0 / 20.0  # angular position on the circle, rad
    return np.array([30.0 + 20.0 * (1 - math.cos(a)), 15.0 + 20.0 * math.sin(a), 0.0])


def pass_beneath_path(t):
    """A vehicle driving almost under the UAV: depression up to ~87 deg, azimuth swinging 180 deg."""
    return np.array([-20.0 + 4.0 * t, 2.5, 0.0])


def closed_loop(use_ff=True, duration_s=20.0, delay_s=0.05, seed=0, path=circle_path):
    """A yaw/pitch gimbal (earth-frame angles, delayed rate commands with first-order lag) on a
    UAV hovering at 50 m, driven through the product's tracking math: the detection's line of
    sight, nadir-safe joint errors, LOS-rate feed-forward, PI."""
    rng = np.random.default_rng(seed)
    uav = np.array([0.0, 0.0, -50.0])
    yaw, pitch = yaw_pitch_from_ned(path(0.0) - uav)
    yaw += math.radians(8)
    pitch = max(pitch - math.radians(5), -math.pi / 2)
    rates = np.zeros(2)
    rate_max = math.radians(60)
    ctrl = PiRateController(PiGains(kp_per_s=3.0, ki_per_s2=0.5), rate_max, loop_delay_s=delay_s + 0.05)
    los_rate = LosVectorRate(0.3)
    pending = deque()
    dt_sim, dt_ctrl = 0.005, 0.05
    tau = 0.08
    errors_px = []
    cmd = np.zeros(2)
    for k in range(int(duration_s / dt_sim)):
        t = k * dt_sim
        # delayed command reaches the gimbal; first-order lag on the rate
        while pending and pending[0][0] <= t:
            cmd = pending.popleft()[1]
        rates += (cmd - rates) * dt_sim / tau
        yaw = (yaw + rates[0] * dt_sim) % (2 * math.pi)
        pitch = min(max(pitch + rates[1] * dt_sim, -math.pi / 2), 0.3)
        if k % int(dt_ctrl / dt_sim) == 0:
            uv, ok = pixel_from_ned_point(path(t), uav, CAM, yaw, pitch)
            assert ok
            uv = uv + rng.normal(0, 1.0, 2)
            errors_px.append((t, math.hypot(uv[0] - CAM.cx_px, uv[1] - CAM.cy_px)))
            R_g = R_ned_from_body_euler(0.0, pitch, yaw)
            d = los_ned_from_pixel(uv[0], uv[1], CAM, R_g)
            e = gimbal_axis_errors(R_g, d)
            omega = los_rate.update(t, d)
            ff = los_yaw_pitch_rates(d, omega, rate_max) if use_ff else (0.0, 0.0)
            out = ctrl.step(e, dt_ctrl, ff)
            pending.append((t + delay_s, out))
    return np.array(errors_px)


def test_closed_loop_tracking_keeps_target_centred():
    err = closed_loop()
    settled = err[err[:, 0] > 2.0, 1]
    assert np.percentile(settled, 95) < 0.1 * CAM.width_px  # the bound; measured ~4 px
    assert np.median(settled) < 10.0
    no_ff = closed_loop(use_ff=False)  # PI alone lags a target that keeps moving
    assert np.median(no_ff[no_ff[:, 0] > 2.0, 1]) > 3.0 * np.median(settled)


def test_closed_loop_tracking_through_nadir():
    """The vehicle passes almost under the UAV: the azimuth of the line of sight swings by ~180 deg
    in a few seconds, where differences of Euler angles break down."""
    err = closed_loop(path=pass_beneath_path, duration_s=10.0)
    settled = err[err[:, 0] > 1.0, 1]
    assert np.percentile(settled, 95) < 0.1 * CAM.width_px
    assert np.median(settled) < 15.0  # measured: median 6.5 px, p95 36 px


def test_los_rates_feed_forward():
    d = np.array([1.0, 0.0, 1.0]) / math.sqrt(2)  # North, 45 deg down
    yaw_rate, pitch_rate = los_yaw_pitch_rates(d, np.array([0.0, 0.0, 0.1]), math.radians(60))
    assert yaw_rate == pytest.approx(0.1, rel=1e-2) and pitch_rate == pytest.approx(0.0, abs=1e-3)
    down = np.array([0.0, 0.0, 1.0])
    assert los_yaw_pitch_rates(down, np.array([0.0, 0.0, 0.3]), 1.0)[0] == 0.0  # no azimuth at nadir
    assert los_yaw_pitch_rates(d, np.array([0.0, 5.0, 0.0]), 0.5)[1] == pytest.approx(0.5)  # tilting up, clipped


def test_gain_is_bounded_by_loop_delay():
    assert max_stable_kp(0.1) == pytest.approx(8.0)
    c = PiRateController(PiGains(kp_per_s=50.0), math.radians(30), loop_delay_s=0.2)
    assert c.kp == pytest.approx(4.0)


def test_no_windup_while_saturated():
    c = PiRateController(PiGains(kp_per_s=2.0, ki_per_s2=1.0, i_limit_rad_s=1.0), math.radians(30), 0.1)
    for _ in range(200):
        out = c.step([1.0, 0.0], 0.05)
    assert out[0] == pytest.approx(math.radians(30))
    assert c.integral[0] == pytest.approx(0.0)  # never grew while saturated
    out = c.step([-0.01, 0.0], 0.05)
    assert out[0] < 0  # reverses at once


def test_pixel_track_predicts_and_loses():
    tr = PixelTrack(lost_after_s=0.5)
    for k in range(20):
        tr.update(k * 0.05, [100.0 + 40.0 * k * 0.05, 200.0])
    assert tr.predict(1.2) == pytest.approx([100 + 40 * 1.2, 200.0], abs=2.0)
    assert tr.predict(2.0) is None and tr.lost(2.0)


def test_search_pattern_sweeps_and_looks_down():
    angles = np.array([search_pattern(t, 1.0, -0.6) for t in np.linspace(0, 12, 241)])
    yaw_dev = np.array([math.remainder(y - 1.0, 2 * math.pi) for y in angles[:, 0]])
    assert yaw_dev.max() > math.radians(60) and yaw_dev.min() < -math.radians(60)
    assert np.all(angles[:, 1] <= math.radians(-5.0))


def test_command_builders_units_and_limits():
    lim = GimbalLimits()
    cfg = gimbal_manager_configure_command(1, 1, 245, 191)
    assert cfg["command"] == 1001 and (cfg["param1"], cfg["param2"]) == (245.0, 191.0)
    with pytest.raises(ValueError):
        gimbal_manager_configure_command(1, 1, -2, -2)
    att = gimbal_manager_set_attitude_rates(1, 1, -1.0, 0.2, lim)
    assert att["flags"] == FLAGS_YAW_FOLLOW == 12 and all(math.isnan(q) for q in att["q"])
    assert att["angular_velocity_x"] == 0.0 and att["angular_velocity_y"] == pytest.approx(-math.radians(30))
    assert gimbal_manager_set_attitude_rates(1, 1, 0, 0, lim, yaw_lock=True)["flags"] == FLAGS_YAW_LOCK == 28
    py = gimbal_manager_set_pitchyaw_rates(1, 1, -1.0, 0.2, lim)  # rad/s, clamped; angles NaN
    assert py["pitch_rate"] == pytest.approx(-math.radians(30)) and py["yaw_rate"] == pytest.approx(0.2)
    assert math.isnan(py["pitch"]) and math.isnan(py["yaw"]) and py["flags"] == FLAGS_YAW_FOLLOW
    mount = do_mount_control_command(1, 1, math.radians(-45), math.radians(10), lim)
    assert mount["command"] == 205 and mount["param1"] == pytest.approx(-45.0) and mount["param7"] == 2
    assert set_message_interval_command(1, 1, 285, 20.0)["param2"] == pytest.approx(50_000.0)


def test_builders_encode_with_pymavlink():
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=245, srcComponent=191)
    lim = GimbalLimits()
    for fields in (gimbal_manager_configure_command(1, 1, 245, 191), do_mount_control_command(1, 1, -0.5, 0.2, lim)):
        buf = mav.command_long_encode(**fields).pack(mav)
        msg = mavlink2.MAVLink(None).parse_char(buf)
        assert msg.command == fields["command"]
    buf = mav.gimbal_manager_set_attitude_encode(**gimbal_manager_set_attitude_rates(1, 1, 0.1, -0.1, lim)).pack(mav)
    msg = mavlink2.MAVLink(None).parse_char(buf)
    assert msg.angular_velocity_y == pytest.approx(0.1) and math.isnan(msg.q[0])
