"""Gimbal attitude models: GIMBAL_DEVICE_ATTITUDE_STATUS + vehicle attitude -> camera line of
sight in NED.

What a gimbal reports depends on the hardware, whatever the MAVLink flags say, so the model is
a per-gimbal setting:

- ``servo_joints`` (ArduPilot servo mounts, MNT1_TYPE = 1): the quaternion is the body-frame
  servo *demand*; its ZYX Euler angles are joint angles applied yaw -> roll -> pitch from the
  vehicle body outwards: ``R_ned_from_gimbal = R_ned_from_body @ R_z(yaw) @ R_x(roll) @ R_y(pitch)``.
  It includes the lean correction the mount applies, so it is *not* horizon-referenced even
  though the flags claim roll/pitch lock (measured on ArduCopter 4.7 SITL, see
  ``../shared/docs/MAVLINK.md``).
- ``stabilised`` (Siyi, Gremsy, Storm32 and most MAVLink gimbals): roll and pitch are
  horizon-referenced; the yaw is in the vehicle frame or the earth frame as the flags say.

The frame of a stabilised gimbal's yaw (MAVLink GIMBAL_DEVICE_FLAGS): YAW_IN_VEHICLE_FRAME (32)
-> earth yaw = gimbal yaw + vehicle yaw; YAW_IN_EARTH_FRAME (64) -> the yaw is already earth
referenced; neither (older devices) -> YAW_LOCK (16) set means earth frame, clear means vehicle
frame. Pure numpy; angles in rad; the gimbal frame is FRD with x along the boresight.
"""

from __future__ import annotations

import math
from enum import Enum

import numpy as np

from shared.geometry.rotations import R_from_quat, R_ned_from_body_euler, euler_from_quat, rot_x, rot_y, rot_z
from shared.geometry.validation import require_finite

EARTH_RADIUS_M = 6_371_000.0
GIMBAL_DEVICE_FLAGS_RETRACT = 1
GIMBAL_DEVICE_FLAGS_NEUTRAL = 2
GIMBAL_DEVICE_FLAGS_ROLL_LOCK = 4
GIMBAL_DEVICE_FLAGS_PITCH_LOCK = 8
GIMBAL_DEVICE_FLAGS_YAW_LOCK = 16
GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME = 32
GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME = 64


class GimbalAttitudeModel(str, Enum):
    """How to read a gimbal's reported quaternion (a per-gimbal config setting)."""

    SERVO_JOINTS = "servo_joints"
    STABILISED = "stabilised"

    @classmethod
    def parse(cls, text: str) -> GimbalAttitudeModel:
        try:
            return cls(text)
        except ValueError as exc:
            allowed = ", ".join(m.value for m in cls)
            raise ValueError(f"gimbal attitude model must be one of {allowed}, got {text!r}") from exc


def yaw_is_earth_frame(flags: int) -> bool:
    """True when GIMBAL_DEVICE_ATTITUDE_STATUS.flags say the yaw is earth-referenced."""
    if flags & GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME:
        return True
    if flags & GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME:
        return False
    return bool(flags & GIMBAL_DEVICE_FLAGS_YAW_LOCK)


def R_ned_from_gimbal_servo_joints(q_gimbal_wxyz, R_ned_from_body) -> np.ndarray:
    """``servo_joints`` model: gimbal (FRD, x = boresight) -> NED rotation from the body-frame
    servo demand quaternion (w, x, y, z) and the vehicle's body -> NED rotation (ATTITUDE)."""
    roll_j, pitch_j, yaw_j = euler_from_quat(q_gimbal_wxyz)
    R_b = np.asarray(R_ned_from_body, dtype=float)
    require_finite(R_ned_from_body=R_b)
    return R_b @ rot_z(yaw_j) @ rot_x(roll_j) @ rot_y(pitch_j)


def R_ned_from_gimbal_stabilised(q_gimbal_wxyz, flags: int, vehicle_yaw_rad: float) -> np.ndarray:
    """``stabilised`` model: horizon-referenced roll/pitch from the quaternion, yaw in the frame
    the flags name (vehicle frame: plus ``vehicle_yaw_rad``, clockwise from North)."""
    require_finite(vehicle_yaw_rad=vehicle_yaw_rad)
    if yaw_is_earth_frame(int(flags)):
        return R_from_quat(q_gimbal_wxyz)
    roll, pitch, yaw = euler_from_quat(q_gimbal_wxyz)
    return R_ned_from_body_euler(roll, pitch, yaw + vehicle_yaw_rad)


def R_ned_from_gimbal(model: GimbalAttitudeModel | str, q_gimbal_wxyz, flags: int, vehicle_roll_rad: float,
                      vehicle_pitch_rad: float, vehicle_yaw_rad: float) -> np.ndarray:
    """Gimbal -> NED rotation for either model, from GIMBAL_DEVICE_ATTITUDE_STATUS (q, flags)
    and the vehicle's ATTITUDE (roll, pitch, yaw in rad)."""
    model = GimbalAttitudeModel.parse(model) if isinstance(model, str) else model
    if model is GimbalAttitudeModel.SERVO_JOINTS:
        return R_ned_from_gimbal_servo_joints(
            q_gimbal_wxyz, R_ned_from_body_euler(vehicle_roll_rad, vehicle_pitch_rad, vehicle_yaw_rad))
    return R_ned_from_gimbal_stabilised(q_gimbal_wxyz, flags, vehicle_yaw_rad)


def servo_joint_quaternion(R_ned_from_gimbal_, R_ned_from_body) -> np.ndarray:
    """What an ArduPilot servo mount reports for a camera attitude: the body-frame joint demand
    (yaw -> roll -> pitch) packed as ZYX Euler angles in a (w, x, y, z) quaternion — the inverse
    of :func:`R_ned_from_gimbal_servo_joints` (for simulators and tests).

    Solves ``R_body_from_gimbal = R_z(yaw_j) @ R_x(roll_j) @ R_y(pitch_j)``.
    """
    from shared.geometry.rotations import quat_from_euler

    Rg = np.asarray(R_ned_from_gimbal_, dtype=float)
    Rb = np.asarray(R_ned_from_body, dtype=float)
    require_finite(R_ned_from_gimbal=Rg, R_ned_from_body=Rb)
    M = Rb.T @ Rg
    roll_j = float(np.arcsin(np.clip(M[2, 1], -1.0, 1.0)))
    pitch_j = float(np.arctan2(-M[2, 0], M[2, 2]))
    yaw_j = float(np.arctan2(-M[0, 1], M[1, 1]))
    return quat_from_euler(roll_j, pitch_j, yaw_j)


def boresight_ground_point(camera_lat_deg: float, camera_lon_deg: float, camera_alt_m: float, ground_alt_m: float,
                           R_ned_from_gimbal_) -> tuple[float, float] | None:
    """Where the camera's line of sight (the gimbal frame's x axis, the image centre) meets flat
    ground at ``ground_alt_m`` (same datum as ``camera_alt_m``): (lat_deg, lon_deg), or None when
    it does not: at or above the horizon, the ground not below the camera, or a flat-ground hit
    farther than the geometric horizon of a spherical earth, ``sqrt(2 R h + h^2)`` (a line of sight
    a hair below the horizontal would otherwise "hit" the plane thousands of km away). Local
    tangent plane at the camera (curvature drop < 1 cm within 300 m, ~2 m at 5 km)."""
    from shared.geometry.conversion import NoGroundIntersection, ray_ground_intersection_ned
    from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_ned

    require_finite(camera_lat_deg=camera_lat_deg, camera_lon_deg=camera_lon_deg, camera_alt_m=camera_alt_m,
                   ground_alt_m=ground_alt_m)
    R = np.asarray(R_ned_from_gimbal_, dtype=float)
    require_finite(R_ned_from_gimbal=R)
    origin = GeodeticOrigin(camera_lat_deg, camera_lon_deg, camera_alt_m)
    try:
        hit = ray_ground_intersection_ned(np.zeros(3), R[:, 0], camera_alt_m - ground_alt_m)
    except NoGroundIntersection:
        return None
    h = camera_alt_m - ground_alt_m
    if float(np.linalg.norm(hit)) > math.sqrt(2.0 * EARTH_RADIUS_M * h + h * h):
        return None
    lat, lon, _ = geodetic_from_ned(hit, origin)
    return float(lat), float(lon)
