"""Gimbal attitude models, on constructed cases and on the real ArduPilot 4.7 SITL gimbal flight."""

import math
from pathlib import Path

import numpy as np
import pytest

from shared.geometry.camera import yaw_pitch_from_ned
from shared.geometry.conversion import ray_ground_intersection_ned
from shared.geometry.geodesy import GeodeticOrigin, ned_from_geodetic
from shared.geometry.rotations import quat_from_euler
from shared.mavlink.gimbal_models import (
    GimbalAttitudeModel,
    R_ned_from_gimbal,
    yaw_is_earth_frame,
)


def boresight_ned(model, q_gimbal_wxyz, flags, roll_rad, pitch_rad, yaw_rad):
    """The camera's line of sight (NED): the gimbal frame's x axis."""
    return R_ned_from_gimbal(model, q_gimbal_wxyz, flags, roll_rad, pitch_rad, yaw_rad)[:, 0]

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mavlink"
GIMBAL_TLOG = DATA / "ardupilot_sitl_copter_gimbal_flight.tlog"
ROI = GeodeticOrigin(-35.3632161, 149.1653402, 0.0)  # DO_SET_ROI_LOCATION, alt 0 rel-home


def test_flags_yaw_frame():
    assert not yaw_is_earth_frame(44)  # ArduPilot normal: roll|pitch lock|yaw in vehicle frame
    assert not yaw_is_earth_frame(60)  # + YAW_LOCK, still reported in the vehicle frame
    assert yaw_is_earth_frame(64 | 12)
    assert yaw_is_earth_frame(16)  # legacy: lock without frame flags -> earth
    assert not yaw_is_earth_frame(12)


def test_level_vehicle_models_agree():
    q = quat_from_euler(0.0, math.radians(-30), math.radians(45))
    a = boresight_ned("servo_joints", q, 44, 0.0, 0.0, math.radians(90))
    b = boresight_ned("stabilised", q, 44, 0.0, 0.0, math.radians(90))
    np.testing.assert_allclose(a, b, atol=1e-12)
    yaw, pitch = yaw_pitch_from_ned(a)
    assert math.degrees(yaw) == pytest.approx(135.0) and math.degrees(pitch) == pytest.approx(-30.0)
    # earth-frame flag: the vehicle yaw is not added
    c = boresight_ned("stabilised", q, 64, 0.0, 0.0, math.radians(90))
    assert math.degrees(yaw_pitch_from_ned(c)[0]) == pytest.approx(45.0)


def test_servo_joints_follow_vehicle_lean_stabilised_do_not():
    q = quat_from_euler(0.0, math.radians(-45), 0.0)
    lean = math.radians(10)  # nose down 10 deg: a servo mount's pitch joint moves with the body
    servo = boresight_ned(GimbalAttitudeModel.SERVO_JOINTS, q, 44, 0.0, -lean, 0.0)
    stab = boresight_ned(GimbalAttitudeModel.STABILISED, q, 44, 0.0, -lean, 0.0)
    assert math.degrees(yaw_pitch_from_ned(servo)[1]) == pytest.approx(-55.0)
    assert math.degrees(yaw_pitch_from_ned(stab)[1]) == pytest.approx(-45.0)
    R = R_ned_from_gimbal("servo_joints", q, 44, 0.1, -0.2, 0.3)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_bad_model_and_quaternion():
    with pytest.raises(ValueError, match="servo_joints, stabilised"):
        GimbalAttitudeModel.parse("gyro")
    with pytest.raises(ValueError, match="norm"):
        boresight_ned("stabilised", [0, 0, 0, 0], 44, 0.0, 0.0, 0.0)


def _roi_window_errors(model: str) -> np.ndarray:
    mavutil = pytest.importorskip("pymavlink.mavutil")
    log = mavutil.mavlink_connection(str(GIMBAL_TLOG), dialect="ardupilotmega")
    att, gpi, looks = None, [], []
    while True:
        msg = log.recv_match(type=["GIMBAL_DEVICE_ATTITUDE_STATUS", "ATTITUDE", "GLOBAL_POSITION_INT"])
        if msg is None:
            break
        kind = msg.get_type()
        if kind == "ATTITUDE":
            att = msg
        elif kind == "GLOBAL_POSITION_INT":
            gpi.append((msg.time_boot_ms * 1e-3, msg.lat * 1e-7, msg.lon * 1e-7, msg.relative_alt * 1e-3))
        elif att is not None and 131.0 <= msg.time_boot_ms * 1e-3 <= 165.0:
            looks.append((msg.time_boot_ms * 1e-3, list(msg.q), msg.flags, att.roll, att.pitch, att.yaw))
    gpi = np.array(gpi)
    errors = []
    for t, q, flags, roll, pitch, yaw in looks:
        lat, lon, rel_alt = (np.interp(t, gpi[:, 0], gpi[:, k]) for k in (1, 2, 3))
        cam = ned_from_geodetic(lat, lon, rel_alt, ROI)
        los = boresight_ned(model, q, flags, roll, pitch, yaw)
        hit = ray_ground_intersection_ned(cam, los, 0.0)
        errors.append(math.hypot(hit[0], hit[1]))
    assert len(errors) > 500  # 20 Hz over 34 s
    return np.array(errors)


@pytest.mark.skipif(not GIMBAL_TLOG.exists(), reason=f"real recording not present: {GIMBAL_TLOG}")
def test_roi_segment_of_the_real_flight_servo_joints_model():
    """The autopilot pointed its servo gimbal at a ROI while flying a rectangle at 40 m: the
    boresight's ground point must land on it with the servo-joint reading, and must not with
    the horizon-referenced reading (the wrong model for this mount)."""
    servo = _roi_window_errors("servo_joints")
    assert np.median(servo) < 1.0 and np.percentile(servo, 95) < 2.5
    stab = _roi_window_errors("stabilised")
    assert np.median(stab) > 5.0 or np.percentile(stab, 95) > 2.5


def test_servo_joint_quaternion_inverts_the_servo_model():
    from shared.geometry.rotations import R_ned_from_body_euler
    from shared.mavlink.gimbal_models import R_ned_from_gimbal_servo_joints, servo_joint_quaternion

    rng = np.random.default_rng(2)
    for _ in range(200):  # a mount's joints stay within +-90 deg of pitch: tilt + gimbal pitch kept inside
        Rb = R_ned_from_body_euler(*rng.uniform([-0.3, -0.3, -3.1], [0.3, 0.3, 3.1]))
        Rg = R_ned_from_body_euler(rng.uniform(-0.1, 0.1), rng.uniform(-1.1, 0.3), rng.uniform(-3.1, 3.1))
        q = servo_joint_quaternion(Rg, Rb)
        np.testing.assert_allclose(R_ned_from_gimbal_servo_joints(q, Rb), Rg, atol=1e-9)
