"""Issue #20 item 4: the no-side-slip constraint holds across the *vehicle's* axis, while the
ground EKF's yaw is the camera's (the D435i's IMU): a camera mounted turned (``camera.mount_yaw_deg``)
is in the model (:meth:`shared.estimation.ground_ins.GroundInsEkf.update_no_sideslip`), and the depth
odometer, whose 1-D model assumes motion along its optical axis, is refused beyond 30 degrees.

Measured for the refusal (the odometer on rendered street frames, 0.4 m along the vehicle's axis
in 0.1 s, 8 views per mount): within 30 degrees as at 0 (at most 1 speed beyond 3 sigma of the
axial truth 4 cos(mount) m/s); 45, 60, 120, 150 degrees: 2 of 5, 5 of 7, 5 of 6, 4 of 6 beyond 3
sigma (up to 4.3 m/s off at a claimed 0.2); at 90 degrees it reads the axial 0, which only repeats
the no-side-slip constraint."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ground.camera import ImuSample
from ground.config import load_ground_config
from ground.estimator import GroundEstimator
from ground.scene_fix import SceneFix
from shared.estimation.ground_ins import GroundInsEkf
from shared.geometry.rotations import R_ned_from_body_euler
from shared.process.config import ConfigError

SPEED_MPS = 3.0
BASE = ["vehicle.ground_alt_amsl_m=10.0", "vehicle.origin_lat_deg=32.06", "vehicle.origin_lon_deg=118.79"]


def _drive(mount_yaw_deg: float, t_end_s: float = 25.0):
    """A vehicle heading north: stands 1.5 s (tilt calibration, a confirmed start on two photos
    with the camera's heading), accelerates at 1 m/s^2 to 3 m/s, drives straight on; position-only
    scene fixes (0.3 m) every 0.5 s. The camera (and its IMU) is turned ``mount_yaw_deg`` clockwise
    off the vehicle's axis. Returns the estimator and the true north position at the end."""
    est = GroundEstimator(load_ground_config(None, [*BASE, f"camera.mount_yaw_deg={mount_yaw_deg}",
                                                    "ekf.depth_odometry=false"]))
    cam_yaw = math.radians(mount_yaw_deg)
    R = R_ned_from_body_euler(0.0, 0.0, cam_yaw)
    dt, frame_s = 0.005, 0.1
    north = v = 0.0
    t = 0.0
    cov = np.eye(2) * 0.3 ** 2
    for k in range(int(round(t_end_s / frame_s))):
        samples = []
        for i in range(int(round(frame_s / dt))):
            ts = round(t + (i + 1) * dt, 6)
            a = 1.0 if 1.5 <= ts < 1.5 + SPEED_MPS else 0.0
            f = R.T @ np.array([a, 0.0, -9.80665])  # specific force in the camera's FRD
            samples += [ImuSample(ts, "accel", tuple(float(c) for c in f)), ImuSample(ts, "gyro", (0.0, 0.0, 0.0))]
            north += v * dt + 0.5 * a * dt * dt
            v += a * dt
        t = round(t + frame_s, 6)
        est.add_imu(samples, t)
        if k == 12:  # 1.3 s: a confirmed start (two survey photos), heading = the camera's
            for photo in ("a.jpg", "b.jpg"):
                est.add_scene_fix(SceneFix(t, np.array([north, 0.0]), cov, cam_yaw, math.radians(2.0), "resection",
                                           "S", 2, reference_image=photo), t)
            assert est.initialised and est.confirmed
        elif k > 12 and k % 5 == 0:
            est.add_scene_fix(SceneFix(t, np.array([north, 0.0]), cov, None, None, "eq8", "S", 1), t)
    return est, north, v


@pytest.mark.parametrize("mount_yaw_deg", [0.0, 90.0, -60.0])
def test_a_straight_drive_with_the_camera_turned_keeps_heading_and_velocity(mount_yaw_deg):
    est, north, v = _drive(mount_yaw_deg)
    e = est.ekf
    yaw_err_deg = math.degrees(math.remainder(e.yaw_rad - math.radians(mount_yaw_deg), 2 * math.pi))
    # today (the constraint across the camera's axis): at 90 deg it held the northward velocity at 0
    # against the fixes, 3 refused, a relocalisation, then provisional: 4.8 m north for 66.0 m, v (0, 0)
    # for (3, 0); at -60 deg (21.5, -26.9) m and v (0.8, -1.3) m/s
    assert abs(yaw_err_deg) < 2.0, yaw_err_deg
    assert np.allclose(e.velocity_ne_mps, [v, 0.0], atol=0.15), e.velocity_ne_mps
    assert abs(e.position_ne_m[0] - north) < 0.5 and abs(e.position_ne_m[1]) < 0.5
    assert est.counts["scene_rejected"] == 0


def test_no_sideslip_is_across_the_vehicles_axis():
    ekf = GroundInsEkf()
    ekf.initialise((0.0, 0.0), math.radians(90.0), 1.0, math.radians(1.0), vel_ne_mps=(3.0, 0.0), sigma_vel_mps=0.5)
    # the camera looks east, the vehicle drives north: no velocity across the vehicle's axis
    r = ekf.update_no_sideslip(0.1, mount_yaw_rad=math.radians(90.0))
    assert r.accepted and np.allclose(ekf.velocity_ne_mps, [3.0, 0.0], atol=1e-9)
    with pytest.raises(ValueError, match="mount_yaw_rad"):
        ekf.update_no_sideslip(0.1, mount_yaw_rad=float("nan"))


def test_the_cameras_sideways_speed_is_across_its_own_axis():
    """The camera looks east (yaw 90 deg), the vehicle moves north at 0.7 m/s (a head panned across the
    motion): to the camera's left, a sideways speed of -0.7 m/s, which leaves the velocity as it is and
    says nothing of the speed along the boresight; +0.7 m/s pulls the north velocity towards -0.7."""
    ekf = GroundInsEkf()
    ekf.initialise((0.0, 0.0), math.radians(90.0), 1.0, math.radians(1.0), vel_ne_mps=(0.7, 0.0), sigma_vel_mps=0.5)
    r = ekf.update_lateral_speed(-0.7, 0.1)
    assert r.accepted and r.mahalanobis_sq == pytest.approx(0.0, abs=1e-12)
    assert np.allclose(ekf.velocity_ne_mps, [0.7, 0.0], atol=1e-9)
    ekf = GroundInsEkf()  # afresh: the first update left it sure of -0.7 (+0.7 would be refused by the gate)
    ekf.initialise((0.0, 0.0), math.radians(90.0), 1.0, math.radians(1.0), vel_ne_mps=(0.7, 0.0), sigma_vel_mps=0.5)
    assert ekf.update_lateral_speed(0.7, 0.1).accepted
    assert ekf.velocity_ne_mps[0] < 0.0 and abs(ekf.velocity_ne_mps[1]) < 1e-6
    with pytest.raises(ValueError):
        ekf.update_lateral_speed(float("nan"), 0.1)


def test_the_depth_odometer_is_refused_with_a_camera_turned_off_the_vehicles_axis():
    for mount in (45.0, -90.0, 180.0):
        with pytest.raises(ConfigError, match=r"ekf\.depth_odometry.*camera\.mount_yaw_deg"):
            load_ground_config(None, [*BASE, f"camera.mount_yaw_deg={mount}"])
        load_ground_config(None, [*BASE, f"camera.mount_yaw_deg={mount}", "ekf.depth_odometry=false"])
    for mount in (0.0, 30.0, -30.0):
        load_ground_config(None, [*BASE, f"camera.mount_yaw_deg={mount}"])
