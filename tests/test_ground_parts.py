"""The ground process's parts, each against an independent reference: configuration (strict,
refused at start), the no-side-slip EKF constraint, the scene-fix covariance and Eq. 8 mean, the
UAV link (FOLLOW_TARGET decoded by the companion's own decoder over real pymavlink bytes;
CAMERA_TRACKING_GEO_STATUS as the companion builds it), the estimator's bad-input handling (NaN
IMU, clock jumps, blind coasting), the reconnecting camera and the never-raising sender."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from ground.camera import CameraUnavailable, ImuSample  # noqa: E402
from ground.config import GroundConfig, load_ground_config  # noqa: E402
from ground.estimator import CameraClock, GroundEstimator, UavFix  # noqa: E402
from ground.output import SafeSender  # noqa: E402
from ground.partner import decode_camera_tracking_geo_status, follow_target_fields  # noqa: E402
from ground.scene_fix import SceneFix  # noqa: E402
from ground.sources import ReconnectingCamera  # noqa: E402
from shared.estimation.ground_ins import GroundInsEkf  # noqa: E402
from shared.geometry.geodesy import geodetic_from_ned  # noqa: E402
from shared.geometry.scene_fix_geometry import eq8_fix_covariance_ne, mean_eq8_position_en  # noqa: E402
from shared.geometry.scene_geometry import camera_position_from_landmark  # noqa: E402
from shared.mavlink.autopilot_feed import AutopilotFeed, FixHealth, PositionEstimate, gps_input_fields  # noqa: E402
from shared.mavlink.feed_conformance import check_stream  # noqa: E402
from shared.mavlink.mavlink_decode import Rejected, decode_follow_target  # noqa: E402
from shared.process.config import ConfigError  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "ground" / "ground.example.toml"


# --- configuration -----------------------------------------------------------------------------
def test_example_config_loads_and_bad_values_are_refused():
    cfg = load_ground_config(EXAMPLE)
    assert cfg.autopilot.mode == "gps_input" and cfg.partner.follow_target_rate_hz >= 10
    for bad, words in (("autopilot.rate_hz=4.0", "rate_hz"), ("autopilot.satellites_visible=5", "satellites"),
                       ("partner.follow_target_rate_hz=5.0", "follow_target_rate_hz"), ("ekf.bogus=1", "unknown"),
                       ('camera.source="webcam"', "source"), ("ekf.healthy_max_hacc_m=8.0", "healthy_max_hacc_m"),
                       ("scene.depth_window_px=4", "odd"), ("scene.detector_max_regions=0", "max_regions"),
                       ("scene.detector_min_confidence=1.0", "min_confidence")):
        with pytest.raises(ConfigError, match=words):
            load_ground_config(EXAMPLE, [bad])
    with pytest.raises(ConfigError, match="own system id"):
        load_ground_config(None, ["partner.uav_sysid=2"])


def test_cli_check_config_exit_codes(tmp_path, capsys):
    from ground.cli import main

    # the example names a database and a serial port this machine does not have: it would not start
    assert main(["--config", str(EXAMPLE), "--check-config"]) == 2
    captured = capsys.readouterr()
    assert "autopilot.mode = 'gps_input'" in captured.out
    assert "scene database not found: /var/lib/scenefix/scenes.sqlite (scene.database)" in captured.err
    assert "serial device /dev/ttyACM0 does not exist" in captured.err and "Traceback" not in captured.err
    db = tmp_path / "scenes.sqlite"
    db.write_bytes(b"")
    ok = ["--set", f'scene.database="{db}"', "--set", 'autopilot.connection="udpout:127.0.0.1:14550"']
    assert main(["--config", str(EXAMPLE), "--check-config", *ok]) == 0
    bad = tmp_path / "bad.toml"
    bad.write_text("[ekf]\ngate_probability = 2.0\n")
    assert main(["--config", str(bad), "--check-config"]) == 2
    assert "gate_probability" in capsys.readouterr().err
    assert main(["run", "--config", str(tmp_path / "missing.toml")]) == 2
    # the tools stay
    assert main(["fix", "--landmark-lat-deg", "10", "--landmark-lon-deg", "20", "--range-m", "5",
                 "--heading-deg", "0", "--json"]) == 0
    assert "camera_lat_deg" in capsys.readouterr().out


# --- EKF constraint ----------------------------------------------------------------------------
def test_no_sideslip_pulls_the_velocity_onto_the_heading():
    ekf = GroundInsEkf()
    yaw = math.radians(60.0)
    ekf.initialise((0.0, 0.0), yaw, 1.0, math.radians(0.5), vel_ne_mps=(1.0, 3.0), sigma_vel_mps=2.0)
    for _ in range(20):
        assert ekf.update_no_sideslip(0.05).accepted
    v = ekf.velocity_ne_mps
    right = np.array([-math.sin(yaw), math.cos(yaw)])  # body right axis in (N, E)
    assert abs(v @ right) < 0.05
    assert np.linalg.norm(v) > 1.0  # the forward part stays


def test_a_correlated_readings_gate_is_its_own_noise_not_its_widened_weight():
    """A forward speed of 4.0 m/s known to 0.1 m/s; the odometer reads 3.2 m/s with 0.12 m/s of noise, fused
    with its sigma widened to 0.33 m/s (a 1.5 s correlation at 5 frames/s). Judged by the widened sigma the
    innovation (0.8 m/s) is 2.3 sigma: inside the 99 % gate (2.58), and the state takes 0.067 m/s of it (the
    hand-worked gain 0.1^2 / (0.1^2 + 0.33^2) = 0.084). Judged by its own 0.12 m/s it is 5.1 sigma: refused."""
    def fresh():
        ekf = GroundInsEkf(gate_probability=0.99)
        ekf.initialise((0.0, 0.0), 0.0, 1.0, math.radians(0.5), vel_ne_mps=(4.0, 0.0), sigma_vel_mps=0.1)
        return ekf

    widened = fresh()
    r = widened.update_forward_speed(3.2, 0.33)
    assert r.accepted and widened.velocity_ne_mps[0] == pytest.approx(4.0 - 0.8 * 0.1 ** 2 / (0.1 ** 2 + 0.33 ** 2),
                                                                      abs=1e-3)
    judged = fresh()
    r = judged.update_forward_speed(3.2, 0.33, gate_sigma_mps=0.12)
    assert not r.accepted and judged.velocity_ne_mps[0] == pytest.approx(4.0)
    ok = fresh().update_forward_speed(3.95, 0.33, gate_sigma_mps=0.12)  # a reading within its noise still counts
    assert ok.accepted


def test_inflate_position_grows_only_the_covariance():
    ekf = GroundInsEkf()
    ekf.initialise((1.0, 2.0), 0.0, 0.5, 0.1)
    p0 = ekf.cov_position_ne_m2.copy()
    ekf.inflate_position(3.0)
    assert np.allclose(np.diag(ekf.cov_position_ne_m2), np.diag(p0) + 9.0)
    assert np.allclose(ekf.position_ne_m, [1.0, 2.0])


# --- scene-fix geometry --------------------------------------------------------------------------
def test_mean_eq8_inverts_eq8_per_feature():
    cam_en = np.array([12.0, -4.0])
    hdg = math.radians(237.0)
    fwd, right = np.array([math.sin(hdg), math.cos(hdg)]), np.array([math.cos(hdg), -math.sin(hdg)])
    feats = [(8.0, -1.5), (11.0, 2.0), (6.5, 0.3)]
    L = [cam_en + z * fwd + xb * right for z, xb in feats]
    got = mean_eq8_position_en(L, [f[0] for f in feats], [f[1] for f in feats], hdg)
    assert np.allclose(got, cam_en, atol=1e-9)
    one = camera_position_from_landmark(L[0], feats[0][0], feats[0][1], hdg)
    assert np.allclose(mean_eq8_position_en([L[0]], [feats[0][0]], [feats[0][1]], hdg), one)


def test_eq8_covariance_matches_monte_carlo():
    rng = np.random.default_rng(4)
    z, xb, hdg, s_hdg, k, floor = np.array([9.0]), np.array([2.0]), math.radians(30.0), math.radians(3.0), 0.0026, 0.3
    L = np.array([[5.0, 7.0]])
    cov = eq8_fix_covariance_ne(z, xb, hdg, s_hdg, k, floor)
    samples = []
    for _ in range(6000):
        dz = rng.normal(0, k * z[0] ** 2)
        zz = z + dz
        xx = xb * zz / z  # the lateral offset is computed from the same depth
        e, n = mean_eq8_position_en(L, zz, xx, hdg + rng.normal(0, s_hdg)) + rng.normal(0, floor, 2)
        samples.append((n, e))
    emp = np.cov(np.asarray(samples).T)
    assert np.allclose(cov, emp, rtol=0.1, atol=0.006)


# --- the UAV link ----------------------------------------------------------------------------------
def _estimate(health=FixHealth.HEALTHY) -> PositionEstimate:
    cov = np.diag([0.3, 0.4, 0.25])
    return PositionEstimate(1.74e9, 5_000_000, 32.0613, 118.7976, 10.0, (1.0, 2.0, 0.0), cov, (1.5, -0.5, 0.0),
                            np.eye(3) * 0.01, 0.01, -0.02, math.radians(100.0), 0.05, health)


def test_follow_target_is_what_the_companion_decodes():
    est = _estimate()
    fields = follow_target_fields(est, (0.2, -0.1, 0.0), (0.0, 0.0, 0.3), 12.345, 10.0)
    mav = mavlink.MAVLink(None, srcSystem=2, srcComponent=191)
    buf = mav.follow_target_encode(**fields).pack(mav)
    parser = mavlink.MAVLink(None)
    msg = parser.parse_buffer(buf)[0]
    ft = decode_follow_target(msg)  # the companion's boundary decoder
    assert ft.t_s == pytest.approx(12.345, abs=1e-3)
    assert ft.lat_deg == pytest.approx(32.0613, abs=1e-7) and ft.lon_deg == pytest.approx(118.7976, abs=1e-7)
    assert ft.alt_amsl_m == pytest.approx(10.0)
    assert ft.vel_ned_mps == pytest.approx((1.5, -0.5, 0.0), abs=1e-6)
    assert ft.acc_ned_mps2 == pytest.approx((0.2, -0.1, 0.0), abs=1e-6)
    assert ft.rates_rad_s == pytest.approx((0.0, 0.0, 0.3), abs=1e-6)
    w, x, y, z = ft.attitude_q_wxyz
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    assert math.degrees(yaw) % 360 == pytest.approx(100.0, abs=1e-3)
    assert ft.position_cov_m2 == pytest.approx((0.3, 0.4, 0.25), abs=1e-6)


def test_camera_tracking_geo_status_as_the_companion_sends_it():
    from companion.output import camera_tracking_geo_status_fields

    fields = camera_tracking_geo_status_fields(32.06, 118.79, 10.0, np.diag([1.0, 2.0]), (1.0, 2.0, 0.0), 55.0,
                                               coasting=False)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    msg = mavlink.MAVLink(None).parse_buffer(mav.camera_tracking_geo_status_encode(**fields).pack(mav))[0]
    fix = decode_camera_tracking_geo_status(msg, 3.0)
    assert fix.lat_deg == pytest.approx(32.06, abs=1e-7) and fix.h_acc_m == pytest.approx(math.sqrt(3.0), rel=1e-6)
    assert fix.vel_ne_mps == pytest.approx((1.0, 2.0)) and fix.t_rx_s == 3.0
    for bad in ({"tracking_status": 0}, {"h_acc": float("nan")}, {"lat": 0, "lon": 0}):
        buf = mav.camera_tracking_geo_status_encode(**{**fields, **bad}).pack(mav)
        msg = mavlink.MAVLink(None).parse_buffer(buf)[0]
        with pytest.raises(Rejected):
            decode_camera_tracking_geo_status(msg, 3.0)
    # CAMERA_TRACKING_STATUS_FLAGS is a bitmask: ERROR (2) refuses, MTI (4) and COASTING (8) do not
    for status, ok in ((1 | 2, False), (1 | 4, True), (1 | 8, True), (1 | 4 | 8, True)):
        msg = mavlink.MAVLink(None).parse_buffer(
            mav.camera_tracking_geo_status_encode(**{**fields, "tracking_status": status}).pack(mav))[0]
        if ok:
            fix = decode_camera_tracking_geo_status(msg, 3.0)
            assert fix.lat_deg == pytest.approx(32.06, abs=1e-7) and fix.coasting == bool(status & 8)
        else:
            with pytest.raises(Rejected, match="not tracking"):
                decode_camera_tracking_geo_status(msg, 3.0)


# --- estimator: bad input ----------------------------------------------------------------------------
def _imu(t0, n, dt=0.005, gyro_z=0.0, nan_every=0):
    out = []
    for i in range(n):
        g = (float("nan") if nan_every and i % nan_every == 0 else 0.0, 0.0, gyro_z)
        out += [ImuSample(t0 + i * dt, "accel", (0.0, 0.0, -9.80665)), ImuSample(t0 + i * dt, "gyro", g)]
    return out


def _estimator(**over) -> GroundEstimator:
    cfg = load_ground_config(None, ["vehicle.ground_alt_amsl_m=10.0", "vehicle.origin_lat_deg=32.06",
                                    "vehicle.origin_lon_deg=118.79", *[f"{k}={v}" for k, v in over.items()]])
    return GroundEstimator(cfg)


def _start(est, t_s, cov):
    for photo in ("a.jpg", "b.jpg"):  # two independent views: a confirmed start
        est.add_scene_fix(SceneFix(t_s, np.zeros(2), cov, 0.0, 0.02, "resection", "S", 2, reference_image=photo), t_s)
    assert est.initialised and est.confirmed


def test_a_standing_vehicle_seeing_one_view_claims_no_better_than_that_view():
    """Standing in front of one sign: 50 fixes of one survey photo from the same place, 5 a second, all
    1.2 m off (the view's own error, shared by each: the ArduRover-flown runs claimed 0.4-0.5 m while
    1.2-1.4 m off after such a stand). One fix says sigma 0.5 m; fused as 50 independent ones the
    claim would fall to 0.5 / sqrt(50) = 0.07 m. A repeat brings the position's variance back to the
    fix's own at most: the claim stays at one fix's 0.5 m (the start's 2 m and the first fix: 0.485 m),
    each repeat still keeps the fix fresh (HEALTHY), and a fix of another photo is new evidence."""
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    _start(est, 1.25, np.eye(2) * 4.0)
    t = 1.25
    for _ in range(50):
        est.add_frame_time(t + 0.2, t + 0.2)
        est.add_imu(_imu(t + 0.005, 40), now_s=t + 0.2)
        t += 0.2
        assert est.add_scene_fix(SceneFix(t, np.array([1.2, 0.0]), np.eye(2) * 0.25, None, None, "eq8", "SC02", 1,
                                          reference_image="c.jpg"), t)
        sigma = math.sqrt(np.trace(est.estimate(t, 1.7e9).cov_pos_ned_m2[:2, :2]) / 2)
        assert 0.45 <= sigma <= 0.55, sigma
    e = est.estimate(t, 1.7e9)
    assert e.health is FixHealth.HEALTHY
    assert est.counts["scene_same_place_deweighted"] == 49 and est.counts["scene_accepted"] == 50
    # a repeat that says less than the state knows (sigma 1 m against 0.5 m): checked, not fused
    before = est.estimate(t, 1.7e9).pos_ned_m[:2]
    assert est.add_scene_fix(SceneFix(t, np.array([1.5, 0.0]), np.eye(2), None, None, "eq8", "SC02", 1,
                                      reference_image="c.jpg"), t)
    assert est.counts["scene_same_place_checked"] == 1 and est.counts["scene_accepted"] == 50
    assert est.estimate(t, 1.7e9).pos_ned_m[:2] == pytest.approx(before)
    # ... and one beyond the gate is refused as any fix
    assert not est.add_scene_fix(SceneFix(t, np.array([9.0, 0.0]), np.eye(2), None, None, "eq8", "SC02", 1,
                                          reference_image="c.jpg"), t)
    assert est.counts["scene_rejected"] == 1
    c = dict(est.counts)
    assert est.add_scene_fix(SceneFix(t, np.array([1.2, 0.0]), np.eye(2) * 0.25, None, None, "eq8", "SC03", 1,
                                      reference_image="d.jpg"), t)
    assert est.counts["scene_same_place_deweighted"] == c.get("scene_same_place_deweighted", 0)  # fused as new
    assert math.sqrt(np.trace(est.estimate(t, 1.7e9).cov_pos_ned_m2[:2, :2]) / 2) < 0.4


def test_the_published_velocity_is_carried_to_the_present_with_the_imus_acceleration():
    """The state is as old as the frame whose IMU came last (0.1-0.3 s at 5 frames/s): braking at
    1.2 m/s^2, its velocity uncarried was 0.25-0.38 m/s off claiming 0.11-0.14 (the ArduRover-flown
    runs). Hand-worked: heading east, accelerating forward at 1 m/s^2, published 0.25 s after the state:
    the east velocity + 0.25 m/s, the north one unchanged, the east position + 1/2 a dt^2 = 0.031 m
    beyond the velocity's carry, and each axis's variance + (1/2 x 5 m/s^3 x 0.25^2)^2 = 0.15625^2."""
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    for photo in ("a.jpg", "b.jpg"):  # a confirmed start facing east
        est.add_scene_fix(SceneFix(1.25, np.zeros(2), np.eye(2) * 0.25, math.pi / 2, 0.02, "resection", "S", 2,
                                   reference_image=photo), 1.25)
    assert est.confirmed
    t = 1.25
    for _ in range(10):  # 1 s at 1 m/s^2 forward (FRD x), the frames' IMU batches every 0.1 s
        est.add_frame_time(t + 0.1, t + 0.1)
        est.add_imu([ImuSample(t + 0.005 * (i + 1), kind, (1.0, 0.0, -9.80665) if kind == "accel" else (0.0, 0.0, 0.0))
                     for i in range(20) for kind in ("accel", "gyro")], now_s=t + 0.1)
        t += 0.1
        est.add_forward_speed(t - 1.25, 0.05, t)  # the depth odometer: the speed known
    x, P = est.ekf.x.copy(), est.ekf.P.copy()
    e = est.estimate(t + 0.25, 1.7e9)
    assert e.vel_ned_mps[1] == pytest.approx(x[3] + 1.0 * 0.25, abs=0.02)
    assert e.vel_ned_mps[0] == pytest.approx(x[2], abs=0.02)
    assert e.cov_vel_ned_m2ps2[0, 0] == pytest.approx(P[2, 2] + 0.15625 ** 2)
    assert e.cov_vel_ned_m2ps2[1, 1] == pytest.approx(P[3, 3] + 0.15625 ** 2)
    assert e.pos_ned_m[1] == pytest.approx(x[1] + x[3] * 0.25 + 0.5 * 1.0 * 0.25 ** 2, abs=0.005)
    e0 = est.estimate(t, 1.7e9)  # at the state's own time nothing is carried
    assert e0.vel_ned_mps[1] == pytest.approx(x[3]) and e0.cov_vel_ned_m2ps2[1, 1] == pytest.approx(P[3, 3])


@pytest.mark.parametrize("sideways_measured", [True, False])
def test_a_camera_moving_sideways_is_not_standing_and_its_sideways_speed_replaces_no_side_slip(sideways_measured):
    """ArduRover creeping back to its waypoint at 0.7 m/s while the camera head had panned 90 deg: the
    boresight speed reads ~0, so "standing" (zero-velocity updates) and the no-side-slip constraint
    held the estimate while the rover went 5.6 m (5.7 m off, claiming 1.7 m). Here the camera faces
    north and moves east, 1 s accelerating to 0.7 m/s then 4 s at it: with the odometer's sideways
    speed the estimate goes east with it (3.15 m); without it (an odometer that does not measure it)
    it stays behind, as before."""
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    _start(est, 1.25, np.eye(2) * 0.04)
    t = 1.25
    for _ in range(25):  # 5 s of 0.2 s frames
        a = 0.7 if t - 1.25 < 1.0 - 1e-9 else 0.0
        est.add_frame_time(t + 0.2, t + 0.2)
        est.add_imu([ImuSample(t + 0.005 * (i + 1), kind, (0.0, a, -9.80665) if kind == "accel" else (0.0, 0.0, 0.0))
                     for i in range(40) for kind in ("accel", "gyro")], now_s=t + 0.2)
        t += 0.2
        v = min(0.7 * (t - 1.25), 0.7)
        if sideways_measured:
            est.add_forward_speed(0.0, 0.05, t, v, 0.05)
        else:
            est.add_forward_speed(0.0, 0.05, t)
    e = est.estimate(t, 1.7e9)
    if sideways_measured:
        assert e.pos_ned_m[1] == pytest.approx(0.35 + 0.7 * 4.0, abs=0.5)
        assert e.vel_ned_mps[1] == pytest.approx(0.7, abs=0.15)
        assert est.counts["lateral_speed_accepted"] >= 15 and est.counts["no_sideslip_held_camera_sideways"] > 0
    else:
        assert e.pos_ned_m[1] < 1.5  # held back by "standing" and no side-slip


def test_first_scene_fixes_that_disagree_do_not_start_the_filter():
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    est.add_scene_fix(SceneFix(1.25, np.zeros(2), np.eye(2) * 0.25, 0.0, 0.05, "eq8", "SC01", 1), 1.25)
    est.add_scene_fix(SceneFix(1.35, np.array([80.0, 0.0]), np.eye(2) * 0.25, 0.0, 0.05, "eq8", "SC07", 1), 1.35)
    assert not est.initialised and est.counts["init_disagree"] == 1


def test_estimator_nothing_before_a_fix_then_healthy_then_degrades_without_imu():
    est = _estimator()
    est.add_imu(_imu(0.0, 300), now_s=1.5)
    assert est.estimate(1.5, 1.7e9) is None  # no fix: nothing to publish
    fix = SceneFix(1.5, np.array([3.0, 4.0]), np.eye(2) * 0.25, math.radians(90.0), math.radians(2.0), "resection",
                   "SC01", 2, reference_image="sc01_a.jpg")
    assert not est.add_scene_fix(fix, 1.5)  # one recognition does not start the filter ...
    assert not est.initialised
    assert est.add_scene_fix(dataclasses.replace(fix, reference_image="sc01_b.jpg"), 1.5)  # ... a second, agreeing one
    assert est.confirmed  # from another photo does
    for k in range(1, 20):  # IMU flowing with every 0.1 s "frame"
        est.add_imu(_imu(1.5 + 0.1 * (k - 1) + 0.005, 20), now_s=1.5 + 0.1 * k)
    e = est.estimate(3.4, 1.7e9)
    assert e.health is FixHealth.HEALTHY and e.yaw_rad == pytest.approx(math.radians(90.0), abs=0.05)
    assert e.pos_ned_m[0] == pytest.approx(3.0, abs=0.3) and e.pos_ned_m[1] == pytest.approx(4.0, abs=0.3)
    # the camera (and its IMU) goes away: accuracy grows honestly, fix type drops, then lost
    hacc = [math.sqrt(np.trace(est.estimate(t, 1.7e9).cov_pos_ned_m2[:2, :2])) for t in (3.6, 4.5, 12.0)]
    assert hacc[0] < hacc[1] < hacc[2]
    assert est.estimate(4.5, 1.7e9).health is FixHealth.DEGRADED
    assert est.estimate(12.0, 1.7e9).health is FixHealth.LOST


def test_nan_imu_samples_are_dropped_and_counted_and_never_reach_the_state():
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    _start(est, 1.25, np.eye(2))
    est.add_imu(_imu(1.25, 200, nan_every=3), 2.25)
    assert est.counts["imu_nonfinite"] == len(range(0, 200, 3))
    x = est.ekf.x
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(est.ekf.P))


def test_camera_clock_jump_restarts_the_imu_chain():
    clock = CameraClock(jump_s=1.0)
    assert not clock.observe(100.0, 5.0)
    assert not clock.observe(100.1, 5.1)
    assert clock.observe(500.2, 5.2)  # the camera's timestamps jumped 400 s
    assert clock.to_process(500.3) == pytest.approx(5.3)
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    _start(est, 1.25, np.eye(2))
    est.add_frame_time(1.25, 1.25)
    est.add_frame_time(901.25, 1.35)
    assert est.counts["imu_chain_restarts"] == 1
    est.add_imu(_imu(901.25, 20), 1.35)
    assert np.all(np.isfinite(est.ekf.x))


def test_uav_fix_starts_the_filter_only_when_moving_and_is_gated():
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    assert not est.add_uav_fix(UavFix(1.25, 32.06, 118.79, 1.5, (0.0, 0.0), 0.5), 1.25)  # standing: no heading
    assert not est.initialised
    assert est.add_uav_fix(UavFix(1.3, 32.06, 118.79, 1.5, (0.0, 3.0), 0.5), 1.3)  # driving East
    assert est.ekf.yaw_rad == pytest.approx(math.radians(90.0), abs=0.01)
    far = UavFix(1.4, 32.07, 118.79, 1.5, None, None)  # 1.1 km away: refused by the gate
    assert not est.add_uav_fix(far, 1.4)
    assert est.counts["uav_rejected"] == 1
    # a coasting cross fix (the UAV propagating our own FOLLOW_TARGET acceleration since its last
    # look) is our information coming back: not fused, and the fix age not refreshed (issue #20)
    last = est.last_fix_s
    assert not est.add_uav_fix(UavFix(1.5, 32.06, 118.79, 1.5, (0.0, 3.0), 0.5, coasting=True), 1.5)
    assert est.counts["uav_coasting_skipped"] == 1 and est.last_fix_s == last


# --- camera reconnect, sender -------------------------------------------------------------------------
class _FlakyCamera:
    def __init__(self):
        self.reads = 0

    def read(self, timeout_s):
        self.reads += 1
        raise CameraUnavailable("unplugged")

    def close(self):
        pass


def test_reconnecting_camera_backs_off_exponentially_and_never_raises():
    now = [0.0]
    opens = []

    def open_fn():
        opens.append(now[0])
        if len(opens) == 1:
            return _FlakyCamera()
        raise CameraUnavailable("no device")

    cam = ReconnectingCamera(open_fn, lambda: now[0], min_s=0.5, max_s=4.0)
    for _ in range(2000):
        assert cam.read(0.0) is None
        now[0] += 0.01
    assert cam.disconnects == 1 and not cam.connected
    gaps = np.diff(opens[1:])
    assert gaps[0] == pytest.approx(0.5, abs=0.02) and gaps[1] == pytest.approx(1.0, abs=0.02)
    assert max(gaps) == pytest.approx(4.0, abs=0.02)


class _DeadLink:
    def send(self, name, **fields):
        raise OSError("network is unreachable")


class _ListLink:
    def __init__(self):
        self.sent = []

    def send(self, name, **fields):
        self.sent.append((name, fields))


def test_sender_counts_a_dead_link_and_refuses_nan():
    s = SafeSender(_DeadLink(), "autopilot")
    assert not s("GPS_INPUT", {"lat": 1})
    assert s.counts["failed"] == 1
    link = _ListLink()
    s = SafeSender(link, "autopilot")
    assert not s("GPS_INPUT", {"hdop": float("nan")}) and not link.sent
    assert s.counts["refused_nonfinite"] == 1


def test_vision_mode_announces_the_origin_first_and_again_after_a_reboot():
    link = _ListLink()
    out = AutopilotFeed(SafeSender(link, "ap"), "vision", 2)
    from shared.geometry.geodesy import GeodeticOrigin

    o = GeodeticOrigin(32.06, 118.79, 10.0)
    out.publish(_estimate(), o, 0)
    out.publish(_estimate(), o, 0)
    out.reset()
    out.publish(_estimate(), o, 1)
    vpe, origin = "VISION_POSITION_ESTIMATE", "SET_GPS_GLOBAL_ORIGIN"
    assert [n for n, _ in link.sent] == [origin, vpe, vpe, origin, vpe]
    assert link.sent[-1][1]["reset_counter"] == 1
    # the origin counts as announced only once it went out: a dead link then a live one
    dead = AutopilotFeed(SafeSender(_DeadLink(), "ap"), "vision", 2)
    dead.publish(_estimate(), o, 0)
    assert not dead.origin_sent and dead.sent == 0
    dead._send = SafeSender(link, "ap")
    link.sent.clear()
    dead.publish(_estimate(), o, 0)
    assert [n for n, _ in link.sent] == [origin, vpe] and dead.sent == 2


def test_default_config_is_self_consistent():
    GroundConfig()  # no exception: the defaults start


class _SteppingClock:
    def __init__(self):
        self.mono, self.unix_offset = 100.0, 1.7e9

    def monotonic_s(self):
        return self.mono

    def unix_s(self):
        return self.mono + self.unix_offset


def test_wall_clock_step_is_logged_counted_and_adopted_once():
    from shared.process.utc_clock import UtcClock

    clock = _SteppingClock()
    clock.unix_offset = 1.8e9  # 2027 (1.7e9 is 2023-11: before the build floor, a clock not set)
    ut = UtcClock(clock)
    t0 = ut.now_unix_s()
    clock.mono += 0.1
    assert ut.now_unix_s() == pytest.approx(t0 + 0.1)
    clock.unix_offset -= 3600.0  # NTP / RTC step back by an hour
    clock.mono += 0.1
    assert ut.now_unix_s() == pytest.approx(t0 + 0.2 - 3600.0) and ut.host_jumps == 1
    clock.mono += 0.1
    assert ut.now_unix_s() == pytest.approx(t0 + 0.3 - 3600.0) and ut.host_jumps == 1


def test_consistent_refused_fixes_relocalise_and_bump_the_reset_counter():
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    _start(est, 1.25, np.eye(2) * 0.04)
    far = np.array([30.0, -12.0])
    for k in range(3):  # the filter is confidently wrong: the gate refuses, then it restarts there
        t = 1.35 + 0.1 * k
        est.add_imu(_imu(t - 0.1 + 0.005, 20), t)
        est.add_scene_fix(SceneFix(t, far + 0.05 * k, np.eye(2) * 0.09, None, None, "eq8", "S", 1), t)
    assert est.counts["scene_rejected"] == 3 and est.reset_counter == 1
    assert np.allclose(est.ekf.position_ne_m, far + 0.1, atol=0.2)


def _frames(est, t0_s, t1_s):
    """IMU flowing with a 0.1 s "frame" cadence from t0_s to t1_s (standing still)."""
    t = t0_s
    while t < t1_s - 1e-9:
        est.add_imu(_imu(t + 0.005, 20), now_s=t + 0.1)
        t += 0.1


def test_a_wrong_but_repeated_fix_of_one_photo_never_makes_a_healthy_start():
    """The occluded-preset failure: two consecutive frames matched the same reference photo and its
    homography gave the same heading, 38 deg off, with positions off by metres. Before the fix the
    filter started on the pair and reported fix_type 3 with a sub-metre accuracy."""
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    truth_ne, truth_yaw = np.array([-55.0, -62.0]), math.radians(183.0)
    wrong = SceneFix(1.25, np.array([-50.0, -58.0]), np.eye(2) * 0.3, truth_yaw + math.radians(38.0),
                     math.radians(6.0), "eq8", "SC02", 2, reference_image="sc02_03.jpg")
    est.add_scene_fix(wrong, 1.25)
    est.add_scene_fix(dataclasses.replace(wrong, t_s=1.35, pos_ne_m=wrong.pos_ne_m + 0.1), 1.35)
    assert est.initialised and not est.confirmed and est.counts["provisional_starts"] == 1
    _frames(est, 1.35, 3.0)
    e = est.estimate(3.0, 1.7e9)
    hacc = math.sqrt(np.trace(e.cov_pos_ned_m2[:2, :2]))
    assert e.health is FixHealth.DEGRADED and hacc > est.cfg.ekf.healthy_max_hacc_m  # honest: not fix_type 3
    assert float(np.linalg.norm(np.array(e.pos_ned_m[:2]) - truth_ne)) < hacc  # and the error is within it
    # more fixes of the same photo add nothing independent (fused, they would shrink the covariance
    # around the biased position): not fused, still provisional
    assert not est.add_scene_fix(dataclasses.replace(wrong, t_s=3.0), 3.0)
    assert est.counts["provisional_same_photo"] == 1 and est.counts["scene_accepted"] == 0
    assert not est.confirmed and est.estimate(3.0, 1.7e9).health is FixHealth.DEGRADED
    # an independent view (another photo of the scene) disagrees: restart on it, still provisional
    right = SceneFix(3.1, truth_ne + 0.2, np.eye(2) * 0.3, truth_yaw, math.radians(6.0), "eq8", "SC02", 2,
                     reference_image="sc02_05.jpg")
    _frames(est, 3.0, 3.1)
    est.add_scene_fix(right, 3.1)
    assert est.reset_counter == 1 and not est.confirmed
    assert est.ekf.yaw_rad == pytest.approx(truth_yaw, abs=math.radians(1.0))
    assert est.estimate(3.1, 1.7e9).health is FixHealth.DEGRADED
    # a third, agreeing view confirms: now (and only now) a healthy fix near the truth
    _frames(est, 3.1, 3.5)
    est.add_scene_fix(dataclasses.replace(right, t_s=3.5, pos_ne_m=truth_ne - 0.2, reference_image="sc03_01.jpg",
                                          scene_id="SC03"), 3.5)
    assert est.confirmed
    _frames(est, 3.5, 4.0)
    e = est.estimate(4.0, 1.7e9)
    assert e.health is FixHealth.HEALTHY
    assert float(np.linalg.norm(np.array(e.pos_ned_m[:2]) - truth_ne)) < 1.0


def test_an_agreeing_independent_fix_confirms_a_provisional_start():
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    f = SceneFix(1.25, np.array([3.0, 4.0]), np.eye(2) * 0.25, 0.5, math.radians(4.0), "eq8", "SC01", 2,
                 reference_image="a.jpg")
    est.add_scene_fix(f, 1.25)
    est.add_scene_fix(f, 1.25)
    assert not est.confirmed
    _frames(est, 1.25, 2.0)
    est.add_scene_fix(dataclasses.replace(f, reference_image="b.jpg", pos_ne_m=np.array([3.3, 4.1])), 2.0)
    assert est.confirmed and est.reset_counter == 0 and est.counts["confirmed_starts"] == 1
    _frames(est, 2.0, 2.5)
    assert est.estimate(2.5, 1.7e9).health is FixHealth.HEALTHY


# --- blind intervals (camera and its IMU unplugged) ------------------------------------------------------
def _imu_batches(est, t0_s, t1_s, cam_offset_s=0.0):
    """IMU flowing with 0.1 s frames from process time t0_s to t1_s; camera time = process + offset."""
    t = t0_s
    while t < t1_s - 1e-9:
        est.add_frame_time(t + 0.1 + cam_offset_s, t + 0.1)
        est.add_imu(_imu(t + 0.005 + cam_offset_s, 20), now_s=t + 0.1)
        t += 0.1


@pytest.mark.parametrize("clock_restarts", [False, True])
def test_a_blind_interval_is_coasted_once_whatever_the_camera_clock_does(clock_restarts):
    """A reconnected RealSense restarts its clock (or not); the 5 s without IMU must grow the
    position variance by (blind_speed x 5 s)^2 exactly once, not twice, not never."""
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    _start(est, 1.25, np.eye(2))
    _imu_batches(est, 1.25, 3.0)
    var0 = float(est.ekf.P[0, 0])
    offset = -1000.0 if clock_restarts else 0.0  # camera time after the reconnect
    _imu_batches(est, 8.0, 8.2, cam_offset_s=offset)
    grown = float(est.ekf.P[0, 0]) - var0
    once = (est.cfg.ekf.blind_speed_mps * 5.05) ** 2  # 2.95 -> 8.0 s: no batch
    # once: the inflation plus the coasted velocity's share (measured 156 m^2); twice would be > 4x
    assert once <= grown < 2.0 * once
    assert est.counts["imu_gaps"] == 1
    assert not est.confirmed and est.trust.after_blind  # blind for seconds: provisional until confirmed
    assert np.all(np.isfinite(est.ekf.x))


def _uav_fix_at(est, t_s, ne_m, vel_ne):
    lat, lon, _ = geodetic_from_ned(np.array([ne_m[0], ne_m[1], 0.0]), est.origin)
    return UavFix(t_s, float(lat), float(lon), 0.5, tuple(vel_ne), 0.3)


def test_after_a_blind_interval_the_uav_confirms_only_with_the_imu_back_and_the_heading_known():
    """The unplug60 failure: the UAV's fix and velocity re-confirmed the filter while the IMU was
    still silent, the heading (off by the 90 deg turn made meanwhile) stayed wrong, and the
    ground reported fix_type 3 while drifting to 10.8 m."""
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    _start(est, 1.25, np.eye(2))  # heading 0 (North)
    _imu_batches(est, 1.25, 3.0)
    vel = (0.0, 3.0)  # meanwhile the vehicle turned East and drives at 3 m/s
    for k in range(10):  # UAV fixes while the camera is still unplugged (IMU silent)
        t = 6.0 + 0.2 * k
        est.add_uav_fix(_uav_fix_at(est, t, (0.0, 3.0 * (t - 5.0)), vel), t)
    assert not est.confirmed and est.counts["uav_confirm_wait_heading"] >= 1
    assert est.estimate(7.8, 1.7e9).health is not FixHealth.HEALTHY
    assert est.accel_ned_mps2(7.8) is None and est.rates_frd_rad_s(7.8) is None  # nothing stale to the UAV
    # the camera is back: the first UAV fix while moving gives the heading from the course
    t = 8.0
    while t < 10.0 - 1e-9:
        _imu_batches(est, t, t + 0.2)
        t += 0.2
        est.add_uav_fix(_uav_fix_at(est, t, (0.0, 3.0 * (t - 5.0)), vel), t)
    assert est.counts["heading_from_course"] == 1
    assert est.ekf.yaw_rad == pytest.approx(math.radians(90.0), abs=math.radians(5.0))
    assert est.confirmed and not est.trust.after_blind and est.counts["relocalisations"] == 0
    e = est.estimate(10.0, 1.7e9)
    assert e.health is FixHealth.HEALTHY
    assert float(np.linalg.norm(np.array(e.pos_ned_m[:2]) - np.array([0.0, 15.0]))) < 1.0


def test_one_reference_photo_gives_its_heading_once_not_every_frame():
    """Frames matched to one survey photo share its heading error: fused each time, 20 of them would
    shrink a 6 deg error to ~1.3 deg of claimed sigma."""
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    _start(est, 1.25, np.eye(2))
    est.ekf.inflate_heading(math.radians(30.0))
    s6 = math.radians(6.0)
    for k in range(20):
        est.add_heading(math.radians(8.0), s6, key=("SC01", "a.jpg"), now_s=1.3 + 0.1 * k)
    assert est.counts["ref_heading_accepted"] == 1 and est.counts["ref_heading_same_photo"] == 19
    assert est.ekf.sigma_yaw_rad > math.radians(5.0)
    est.add_heading(math.radians(8.0), s6, key=("SC01", "b.jpg"), now_s=3.5)  # another photo: independent
    assert est.counts["ref_heading_accepted"] == 2
    est.add_heading(math.radians(8.0), s6, key=("SC01", "a.jpg"), now_s=40.0)  # the first photo, 30 s later
    assert est.counts["ref_heading_accepted"] == 3


def test_follow_target_drops_the_acceleration_and_rates_bits_it_does_not_know():
    fields = follow_target_fields(_estimate(), None, None, 12.3, 10.0)  # the IMU is silent
    mav = mavlink.MAVLink(None, srcSystem=2, srcComponent=191)
    ft = decode_follow_target(mavlink.MAVLink(None).parse_buffer(mav.follow_target_encode(**fields).pack(mav))[0])
    assert ft.acc_ned_mps2 is None and ft.rates_rad_s is None and ft.attitude_q_wxyz is None
    assert ft.vel_ned_mps is not None and ft.position_cov_m2 is not None


def test_the_starts_zero_velocity_is_not_published_until_something_measured_it():
    """Started on two scene fixes, the state's velocity is the start's prior: exactly 0, its sigma shrunk
    by the no-side-slip constraint alone (0.69 m/s on ArduRover, under the 0.7 m/s limit of
    ``ground.reported.MAX_SIGMA_VEL_MPS``: one GPS_INPUT asserted a standing vehicle that nothing had
    measured). Not published until the odometer's speed (or a zero-velocity update) is fused; then it is."""
    est = _estimator(**{"ekf.init_sigma_vel_mps": 0.6})  # a prior under the limit: only the rule withholds it
    est.add_imu(_imu(0.0, 250), 1.25)
    _start(est, 1.25, np.eye(2) * 0.04)
    est.add_imu(_imu(1.255, 40), now_s=1.45)
    e = est.estimate(1.45, 1.7e9)
    assert e is not None and e.vel_ned_mps is None and e.cov_vel_ned_m2ps2 is None
    est.add_forward_speed(0.0, 0.08, 1.45)
    e = est.estimate(1.5, 1.7e9)
    assert e.vel_ned_mps is not None and max(abs(v) for v in e.vel_ned_mps[:2]) < 0.1


def test_a_zero_velocity_update_on_the_start_is_not_published_before_the_imu_carries_it():
    """In real time the scene thread may start the filter between a frame's IMU and its odometer speed
    (the odometer runs outside the lock): the standing vehicle's zero-velocity update then lands on the
    start's prior before any IMU step, and leaves its 0 bit for bit (innovation 0 - 0) with a sigma of
    0.05 m/s. ArduRover's first GPS_INPUT of one run in six sent that: vn = ve = 0 at speed_accuracy 0.17 m/s
    (0.18 s after the state's time, as here), which the conformance check reads as the start's unmeasured
    zero. Not published until an IMU step has carried the state; the next frame's does, and then it is sent,
    measured and carried (not exactly 0 on a noisy IMU: the SITL camera's noise, a bias), and the stream
    conforms."""
    rng = np.random.default_rng(3)

    def imu(t0, n, dt=0.005):  # a standing camera's IMU with a bias and white noise (sitl.imu.ImuNoise-like)
        out = []
        for i in range(n):
            a = np.array([0.03, -0.02, -9.80665]) + rng.normal(0.0, 0.05, 3)
            g = rng.normal(0.0, 0.002, 3)
            out += [ImuSample(t0 + i * dt, "accel", tuple(a)), ImuSample(t0 + i * dt, "gyro", tuple(g))]
        return out

    def frame(est, t):  # one 0.2 s frame's IMU (the vision thread, under the lock)
        est.add_frame_time(t + 0.2, t + 0.2)
        est.add_imu(imu(t + 0.005, 40), now_s=t + 0.2)
        return t + 0.2

    est = _estimator()
    t = frame(est, -0.2)
    for _ in range(10):  # standing before the start: the odometer reads ~0 on both axes
        t = frame(est, t)
        est.add_forward_speed(0.01, 0.12, t, 0.0, 0.12)
    t = frame(est, t)
    _start(est, t, np.eye(2))  # the scene thread, between this frame's IMU and its speed
    est.add_forward_speed(0.01, 0.12, t, 0.0, 0.12)
    assert est.counts["zupt_accepted"] == 1 and est.fusion.velocity_measured
    assert est.ekf.velocity_ne_mps.tolist() == [0.0, 0.0]  # the start's 0, untouched by the update
    sent = [est.estimate(t + 0.18, 1.7e9)]
    assert sent[0].vel_ned_mps is None and sent[0].cov_vel_ned_m2ps2 is None
    t = frame(est, t)
    est.add_forward_speed(0.01, 0.12, t, 0.0, 0.12)
    sent.append(est.estimate(t + 0.05, 1.7e9))
    v = sent[1].vel_ned_mps
    assert v is not None and 0.0 < max(abs(v[0]), abs(v[1])) < 0.1
    assert check_stream([(0.2 * k, "GPS_INPUT", gps_input_fields(e)) for k, e in enumerate(sent)]) == []


def test_standing_is_not_a_creep_after_braking():
    """:class:`ground.evidence.StillWindow` on odometer readings written by hand (sigma 0.12 m/s, the
    odometer's floor at 5 frames/s): a stop with +-0.05 m/s of noise is standing; ArduRover's run onto its
    waypoint (braking 0.24 -> 0.10, then backing at 0.17-0.28 m/s, every reading within 3 sigma of zero)
    is not standing once the last three readings say it moves, although the whole window's mean (-0.04
    at the third backing reading: the braking cancels it) is under 0.15 m/s."""
    from ground.evidence import StillWindow

    w = StillWindow()
    for k, v in enumerate([0.03, -0.05, 0.01, 0.04, -0.02, 0.05, -0.04]):
        assert w.observe(v, 0.12, 0.2 * k)
    assert w.still()
    w = StillWindow()
    w.observe(0.51, 0.12, 0.0)  # still braking: moving
    assert not w.still()
    seen = []
    for k, v in enumerate([0.24, 0.10, -0.08, -0.17, -0.27, -0.27, -0.28, -0.26, -0.24]):
        assert w.observe(v, 0.12, 0.2 * (k + 1))  # each reading alone could be a stop
        seen.append(w.still())
    assert abs(np.mean(w.speeds[:5])) < 0.15  # the window's mean alone would have said standing
    # standing between braking and backing (the readings cross zero), then moving from the third backing
    assert seen[:4] == [False, False, True, True] and not any(seen[4:]), seen


@pytest.mark.parametrize("zupt_sigma_mps", [0.05, 0.0])
def test_standing_the_zero_velocity_update_holds_the_position_against_the_odometers_false_motion(zupt_sigma_mps):
    """The street scenario's stops: the head pans and the depth odometer read 0.10-0.17 m/s of
    motion that is not there (measured on the demo, seed 0: 0.125 m/s mean while truly stopped; the
    gyro's bias read as motion, 0.007 m/s since the image corrects it: benchmarks.odometer_accuracy).
    Standing (its speeds average under 0.15 m/s, the IMU at rest), the zero-velocity update replaces
    that speed: over 10 s at a stop the position stays within 0.1 m of where it was (truth: the
    vehicle does not move). Without it (0 = off) the false speed is fused and the state walks off by
    about that speed times the time, which the same bound catches."""
    est = _estimator(**{"ekf.zupt_sigma_mps": zupt_sigma_mps})
    est.add_imu(_imu(0.0, 250), 1.25)
    _start(est, 1.25, np.eye(2) * 0.04)
    t = 1.25
    while t < 11.25 - 1e-9:
        est.add_imu(_imu(t + 0.005, 40), now_s=t + 0.2)
        t += 0.2
        est.add_forward_speed(0.12, 0.08, t)
    drift_m = float(np.linalg.norm(est.ekf.position_ne_m))
    if zupt_sigma_mps > 0:
        assert est.counts["zupt_accepted"] >= 45 and est.counts["speed_accepted"] == 0
        assert drift_m < 0.1, drift_m
    else:
        assert est.counts["zupt_accepted"] == 0 and est.counts["speed_accepted"] >= 45
        assert drift_m > 0.3, drift_m  # the false motion, fused


def test_a_fix_the_odometer_carries_outlives_the_fix_age_rule_until_its_own_limit():
    """``ekf.max_fix_age_s`` (10 s) ended our 3-D fix 8 s into a drive without scenes, 1.1 m off claiming
    1.3 m, while the firmware-flown rover's claim stayed honest coasting on the odometer (four drives,
    2026-12-21: error / claim at most 1.47; :meth:`ground.fusion.FixFusion.health_fix_age_s`): while the
    depth odometer is fused the accuracy ends the fix, up to ``ekf.max_odometry_coast_s``; without it (the
    odometer silent 1 s) the age rule does, as before."""
    # the gyro's bias known to 0.002 rad/s: the heading stays within MAX_SIGMA_YAW_RAD for the 30 s (at
    # the default 0.01 rad/s it is 10 deg after 15 s, and an unknown heading is no 3-D fix either)
    gyro = {"ekf.init_sigma_gyro_bias_rad_s": 0.002}
    est = _estimator(**{"ekf.max_odometry_coast_s": 30.0}, **gyro)
    est.add_imu(_imu(0.0, 250), 1.25)
    _start(est, 1.25, np.eye(2) * 0.04)
    t = 1.25

    def run(until_s, odometer=True):
        nonlocal t
        while t < until_s - 1e-9:
            est.add_frame_time(t + 0.2, t + 0.2)
            est.add_imu(_imu(t + 0.005, 40), now_s=t + 0.2)
            t += 0.2
            if odometer:
                est.add_forward_speed(0.0, 0.1, t)

    run(16.25)  # 15 s after the last fix, standing on the odometer's word
    e = est.estimate(t, 1.7e9)
    assert e.health is FixHealth.HEALTHY and est.fusion.health_fix_age_s(t) < 0.5, est.counts
    assert est.counts["zupt_accepted"] + est.counts["speed_accepted"] > 50
    run(17.45, odometer=False)  # the odometer silent 1.2 s: the fix is 16 s old, beyond the age rule
    assert est.estimate(t, 1.7e9).health is FixHealth.DEGRADED
    assert est.fusion.health_fix_age_s(t) == pytest.approx(t - 1.25)
    run(30.25)  # the odometer back: carried again, up to 30 s after the fix
    assert est.estimate(t, 1.7e9).health is FixHealth.HEALTHY
    run(31.65)
    assert est.estimate(t, 1.7e9).health is FixHealth.DEGRADED  # 30.4 s: the coast's own limit
    # the default: the odometer's coast off where it is no longer than the age rule
    off = _estimator(**{"ekf.max_odometry_coast_s": 10.0}, **gyro)
    off.add_imu(_imu(0.0, 250), 1.25)
    _start(off, 1.25, np.eye(2) * 0.04)
    est, t = off, 1.25
    run(11.05)
    assert est.estimate(t, 1.7e9).health is FixHealth.HEALTHY
    run(11.45)
    assert est.estimate(t, 1.7e9).health is FixHealth.DEGRADED


def test_a_standing_vehicle_keeps_its_3d_fix_while_its_heading_grows_uncertain():
    """The pair runs of 2026-12-22: at a stop the head's sweeps left the gyro's bias unobserved, the heading's
    sigma passed ``MAX_SIGMA_YAW_RAD`` (10 deg) and our fix went 2-D for 10.4-10.5 s while claiming 0.31 m, so
    ArduRover's EKF3 dropped our position. Standing under zero-velocity updates the position does not hang on
    the heading: it stays a 3-D fix (its yaw sent as unknown). Here the default gyro-bias sigma (0.01 rad/s)
    takes the heading past 10 deg within 30 s of standing; once the odometer says the vehicle moves, the
    heading's rule holds again."""
    from ground.fusion import MAX_SIGMA_YAW_RAD

    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    _start(est, 1.25, np.eye(2) * 0.04)
    t = 1.25
    while t < 31.25 - 1e-9:  # 30 s standing: the odometer reads 0
        est.add_frame_time(t + 0.2, t + 0.2)
        est.add_imu(_imu(t + 0.005, 40), now_s=t + 0.2)
        t += 0.2
        est.add_forward_speed(0.0, 0.1, t)
    assert est.ekf.sigma_yaw_rad > MAX_SIGMA_YAW_RAD and est.counts["zupt_accepted"] > 100
    e = est.estimate(t, 1.7e9)
    assert e.health is FixHealth.HEALTHY and e.yaw_rad is None, (e.health, math.degrees(est.ekf.sigma_yaw_rad))
    for _ in range(3):  # the odometer says it moves at 1 m/s: no longer standing
        est.add_frame_time(t + 0.2, t + 0.2)
        est.add_imu(_imu(t + 0.005, 40), now_s=t + 0.2)
        t += 0.2
        est.add_forward_speed(1.0, 0.1, t)
    assert not est.standing_confirmation.standing(t)
    assert est.estimate(t, 1.7e9).health is FixHealth.DEGRADED
