"""Gimbal Protocol v2 (and the legacy mount command) as MAVLink field sets, for a companion that
acts as a gimbal-manager client (``../shared/docs/MAVLINK.md``).

Builders return dicts named as the MAVLink XML names the fields, ready for
``mav.command_long_encode(**fields)`` or ``mav.gimbal_manager_set_attitude_encode(**fields)``.
Units are converted here, once: the *command* MAV_CMD_DO_MOUNT_CONTROL takes degrees; the
*messages* GIMBAL_MANAGER_SET_ATTITUDE and GIMBAL_MANAGER_SET_PITCHYAW take radians and rad/s.
Angles are clamped to the configured limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from shared.geometry.units import deg_from_rad
from shared.geometry.validation import require_finite

MAV_CMD_DO_MOUNT_CONTROL = 205
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE = 1001
MAV_MOUNT_MODE_MAVLINK_TARGETING = 2
MSG_GIMBAL_MANAGER_INFORMATION = 280

GIMBAL_MANAGER_FLAGS_RETRACT = 1
GIMBAL_MANAGER_FLAGS_NEUTRAL = 2
GIMBAL_MANAGER_FLAGS_ROLL_LOCK = 4
GIMBAL_MANAGER_FLAGS_PITCH_LOCK = 8
GIMBAL_MANAGER_FLAGS_YAW_LOCK = 16
FLAGS_YAW_FOLLOW = GIMBAL_MANAGER_FLAGS_ROLL_LOCK | GIMBAL_MANAGER_FLAGS_PITCH_LOCK  # 12: yaw follows vehicle
FLAGS_YAW_LOCK = FLAGS_YAW_FOLLOW | GIMBAL_MANAGER_FLAGS_YAW_LOCK  # 28: yaw locked to North

NAN = float("nan")


@dataclass(frozen=True)
class GimbalLimits:
    """Angle limits (rad; pitch negative down, yaw relative to the vehicle) and the rate limit
    (rad/s) the companion will command. Defaults match ArduPilot's MNT1_PITCH_MIN/MAX -90/20 and
    MNT1_YAW_MIN/MAX -180/180, and a 30 deg/s rate (MAVProxy's SIYI module)."""

    pitch_min_rad: float = math.radians(-90.0)
    pitch_max_rad: float = math.radians(20.0)
    yaw_min_rad: float = math.radians(-180.0)
    yaw_max_rad: float = math.radians(180.0)
    rate_max_rad_s: float = math.radians(30.0)

    def __post_init__(self) -> None:
        require_finite(pitch_min_rad=self.pitch_min_rad, pitch_max_rad=self.pitch_max_rad,
                       yaw_min_rad=self.yaw_min_rad, yaw_max_rad=self.yaw_max_rad, rate_max_rad_s=self.rate_max_rad_s)
        if not self.pitch_min_rad < self.pitch_max_rad or not self.yaw_min_rad < self.yaw_max_rad:
            raise ValueError("gimbal limits: min must be below max")
        if self.rate_max_rad_s <= 0:
            raise ValueError(f"rate_max_rad_s must be > 0, got {self.rate_max_rad_s}")

    def clamp_rate(self, rate_rad_s: float) -> float:
        require_finite(rate_rad_s=rate_rad_s)
        return max(-self.rate_max_rad_s, min(self.rate_max_rad_s, rate_rad_s))

    def clamp_pitch(self, pitch_rad: float) -> float:
        require_finite(pitch_rad=pitch_rad)
        return max(self.pitch_min_rad, min(self.pitch_max_rad, pitch_rad))

    def clamp_yaw(self, yaw_rad: float) -> float:
        require_finite(yaw_rad=yaw_rad)
        return max(self.yaw_min_rad, min(self.yaw_max_rad, yaw_rad))


def _command_long(target_system: int, target_component: int, command: int, params: list[float]) -> dict:
    p = list(params) + [0.0] * (7 - len(params))
    return {"target_system": target_system, "target_component": target_component, "command": command,
            "confirmation": 0, **{f"param{i + 1}": float(v) for i, v in enumerate(p)}}


def request_message_command(target_system: int, target_component: int, message_id: int) -> dict:
    """MAV_CMD_REQUEST_MESSAGE (512), e.g. GIMBAL_MANAGER_INFORMATION (280) to discover a manager."""
    return _command_long(target_system, target_component, MAV_CMD_REQUEST_MESSAGE, [message_id])


def set_message_interval_command(target_system: int, target_component: int, message_id: int,
                                 rate_hz: float) -> dict:
    """MAV_CMD_SET_MESSAGE_INTERVAL (511): param2 is the interval in µs (-1 disables)."""
    require_finite(rate_hz=rate_hz)
    interval_us = -1.0 if rate_hz <= 0 else 1e6 / rate_hz
    return _command_long(target_system, target_component, MAV_CMD_SET_MESSAGE_INTERVAL, [message_id, interval_us])


def gimbal_manager_configure_command(target_system: int, target_component: int, our_sysid: int, our_compid: int,
                                     gimbal_device_id: int = 0) -> dict:
    """MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE (1001) taking primary control with *our own* ids
    (never -2 "myself": PX4 and ArduPilot read it differently); secondary control unchanged (-1)."""
    if not (1 <= our_sysid <= 255 and 0 <= our_compid <= 255):
        raise ValueError(f"our sysid/compid must be real ids, got {our_sysid}/{our_compid}")
    return _command_long(target_system, target_component, MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
                         [our_sysid, our_compid, -1, -1, 0, 0, gimbal_device_id])


def release_gimbal_control_command(target_system: int, target_component: int, gimbal_device_id: int = 0) -> dict:
    """MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE with -3 (release primary and secondary control)."""
    return _command_long(target_system, target_component, MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
                         [-3, -3, -1, -1, 0, 0, gimbal_device_id])


def gimbal_manager_set_attitude_rates(target_system: int, target_component: int, pitch_rate_rad_s: float,
                                      yaw_rate_rad_s: float, limits: GimbalLimits, yaw_lock: bool = False,
                                      gimbal_device_id: int = 0) -> dict:
    """GIMBAL_MANAGER_SET_ATTITUDE (282), rate-only: quaternion all NaN, roll rate 0 (not NaN),
    pitch/yaw rates in rad/s clamped to the limit; flags 12 (yaw follows the vehicle) or 28 (yaw
    locked to North). Works on ArduPilot and PX4."""
    return {"target_system": target_system, "target_component": target_component,
            "flags": FLAGS_YAW_LOCK if yaw_lock else FLAGS_YAW_FOLLOW, "gimbal_device_id": gimbal_device_id,
            "q": [NAN, NAN, NAN, NAN], "angular_velocity_x": 0.0,
            "angular_velocity_y": limits.clamp_rate(pitch_rate_rad_s),
            "angular_velocity_z": limits.clamp_rate(yaw_rate_rad_s)}


def gimbal_manager_set_pitchyaw_rates(target_system: int, target_component: int, pitch_rate_rad_s: float,
                                      yaw_rate_rad_s: float, limits: GimbalLimits, yaw_lock: bool = False,
                                      gimbal_device_id: int = 0) -> dict:
    """GIMBAL_MANAGER_SET_PITCHYAW (287), rate form (ArduPilot >= 4.4; PX4 has no handler):
    angles NaN, rates in rad/s."""
    return {"target_system": target_system, "target_component": target_component,
            "flags": FLAGS_YAW_LOCK if yaw_lock else FLAGS_YAW_FOLLOW, "gimbal_device_id": gimbal_device_id,
            "pitch": NAN, "yaw": NAN, "pitch_rate": limits.clamp_rate(pitch_rate_rad_s),
            "yaw_rate": limits.clamp_rate(yaw_rate_rad_s)}


def do_mount_control_command(target_system: int, target_component: int, pitch_rad: float, yaw_rad: float,
                             limits: GimbalLimits, roll_rad: float = 0.0) -> dict:
    """Legacy MAV_CMD_DO_MOUNT_CONTROL (205), mode 2 (MAVLink targeting): param1 pitch, param2
    roll, param3 yaw in *degrees* (ArduPilot answers FAILED to centidegrees). The fallback when
    no gimbal manager answers."""
    require_finite(roll_rad=roll_rad)
    pitch_deg = deg_from_rad(limits.clamp_pitch(pitch_rad))
    yaw_deg = deg_from_rad(limits.clamp_yaw(yaw_rad))
    roll_deg = deg_from_rad(roll_rad)
    if abs(roll_deg) > 180.0:
        raise ValueError(f"roll {roll_deg:.1f} deg out of range")
    return _command_long(target_system, target_component, MAV_CMD_DO_MOUNT_CONTROL,
                         [pitch_deg, roll_deg, yaw_deg, 0, 0, 0, MAV_MOUNT_MODE_MAVLINK_TARGETING])
