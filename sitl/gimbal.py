"""A 3-axis stabilised gimbal with rate limits and first-order lag, driven like an ArduPilot mount.

State (what ArduPilot reports in GIMBAL_DEVICE_ATTITUDE_STATUS): ``roll_rad`` and ``pitch_rad``
referenced to the horizon (earth frame, pitch negative looking down), ``yaw_body_rad`` relative to
the vehicle's heading. Earth-frame yaw = ``yaw_body_rad + vehicle yaw``.

Targets are angles (the gimbal follows with a first-order lag of time constant ``tau_s``, rates
clipped to the limits) or rates (integrated, also rate-limited). A yaw target is either in the
vehicle frame (follows the vehicle as it turns) or in the earth frame ("yaw lock": the gimbal
counter-rotates against the vehicle's yaw). Rate targets either decay to zero ``rate_timeout_s``
after the last rate command (what the ArduPilot sources do) or, with ``rate_timeout_s=None``,
keep turning until a new command arrives (what the 4.7.0-dev SITL recording did: see
``../shared/docs/MAVLINK.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from shared.geometry.rotations import quat_from_euler
from shared.geometry.units import wrap_pi

# GIMBAL_DEVICE_FLAGS
FLAG_RETRACT = 1
FLAG_NEUTRAL = 2
FLAG_ROLL_LOCK = 4
FLAG_PITCH_LOCK = 8
FLAG_YAW_LOCK = 16
FLAG_YAW_IN_VEHICLE_FRAME = 32
FLAG_YAW_IN_EARTH_FRAME = 64


@dataclass(frozen=True)
class GimbalLimits:
    """Mechanical and dynamic limits (rad, rad/s, s)."""

    pitch_min_rad: float = -math.pi / 2
    pitch_max_rad: float = math.radians(20.0)
    roll_max_rad: float = math.radians(30.0)
    pitch_rate_max_rad_s: float = math.radians(90.0)
    yaw_rate_max_rad_s: float = math.radians(120.0)
    tau_s: float = 0.12


class GimbalModel:
    """Simulated gimbal; call :meth:`step` with the simulation time and the vehicle's yaw.

    ``t_s`` arguments are simulated seconds; all angles rad.
    """

    def __init__(self, limits: GimbalLimits | None = None, rate_timeout_s: float | None = 3.0,
                 pitch_rad: float = math.radians(-45.0), yaw_body_rad: float = 0.0):
        self.limits = limits or GimbalLimits()
        self.rate_timeout_s = rate_timeout_s
        self.roll_rad = 0.0
        self.pitch_rad = float(pitch_rad)
        self.yaw_body_rad = float(yaw_body_rad)
        self.mode = "angle"
        self.roll_target_rad = 0.0
        self.pitch_target_rad = float(pitch_rad)
        self.yaw_target_rad = float(yaw_body_rad)
        self.yaw_target_earth = False
        self.pitch_rate_target_rad_s = 0.0
        self.yaw_rate_target_rad_s = 0.0
        self.yaw_rate_earth = False
        self.t_last_rate_cmd_s = -math.inf
        self.pitch_rate_rad_s = 0.0
        self.yaw_body_rate_rad_s = 0.0
        self.neutral = False
        self.retract = False
        self.commands = 0

    # -- commands --------------------------------------------------------------------------
    def set_angles(self, pitch_rad: float, yaw_rad: float, yaw_earth: bool, roll_rad: float = 0.0) -> None:
        """Angle target: pitch from the horizon, yaw in the earth (``yaw_earth``) or vehicle frame."""
        self.mode = "angle"
        self.neutral = self.retract = False
        self.pitch_target_rad = min(max(pitch_rad, self.limits.pitch_min_rad), self.limits.pitch_max_rad)
        self.roll_target_rad = min(max(roll_rad, -self.limits.roll_max_rad), self.limits.roll_max_rad)
        self.yaw_target_rad = wrap_pi(yaw_rad)
        self.yaw_target_earth = bool(yaw_earth)
        self.commands += 1

    def set_rates(self, t_s: float, pitch_rate_rad_s: float, yaw_rate_rad_s: float, yaw_earth: bool) -> None:
        """Rate target (rad/s) for pitch and yaw; yaw rate in the earth or vehicle frame."""
        self.mode = "rate"
        self.neutral = self.retract = False
        self.pitch_rate_target_rad_s = float(pitch_rate_rad_s)
        self.yaw_rate_target_rad_s = float(yaw_rate_rad_s)
        self.yaw_rate_earth = bool(yaw_earth)
        self.t_last_rate_cmd_s = float(t_s)
        self.commands += 1

    def set_neutral(self) -> None:
        self.set_angles(0.0, 0.0, yaw_earth=False)
        self.neutral = True

    def set_retract(self) -> None:
        self.set_angles(0.0, 0.0, yaw_earth=False)
        self.retract = True

    # -- dynamics --------------------------------------------------------------------------
    def step(self, t_s: float, dt_s: float, vehicle_yaw_rad: float, vehicle_yaw_rate_rad_s: float = 0.0) -> None:
        """Advance the gimbal by ``dt_s`` ending at simulated time ``t_s``."""
        if dt_s <= 0:
            return
        lim = self.limits
        a = min(dt_s / lim.tau_s, 1.0)
        if self.mode == "angle":
            pitch_rate = (self.pitch_target_rad - self.pitch_rad) / lim.tau_s
            if self.yaw_target_earth:
                err = wrap_pi(self.yaw_target_rad - (self.yaw_body_rad + vehicle_yaw_rad))
                yaw_rate = err / lim.tau_s - vehicle_yaw_rate_rad_s
            else:
                yaw_rate = wrap_pi(self.yaw_target_rad - self.yaw_body_rad) / lim.tau_s
            self.roll_rad += (self.roll_target_rad - self.roll_rad) * a
        else:
            expired = (self.rate_timeout_s is not None
                       and t_s - self.t_last_rate_cmd_s > self.rate_timeout_s)
            p_tgt = 0.0 if expired else self.pitch_rate_target_rad_s
            y_tgt = 0.0 if expired else self.yaw_rate_target_rad_s
            if self.yaw_rate_earth and not expired:
                y_tgt -= vehicle_yaw_rate_rad_s
            elif self.yaw_rate_earth:
                y_tgt = 0.0
            # first-order lag on the rate itself
            pitch_rate = self.pitch_rate_rad_s + (p_tgt - self.pitch_rate_rad_s) * a
            yaw_rate = self.yaw_body_rate_rad_s + (y_tgt - self.yaw_body_rate_rad_s) * a
        pitch_rate = max(min(pitch_rate, lim.pitch_rate_max_rad_s), -lim.pitch_rate_max_rad_s)
        yaw_rate = max(min(yaw_rate, lim.yaw_rate_max_rad_s), -lim.yaw_rate_max_rad_s)
        if self.mode == "angle":
            # do not overshoot the target within one step
            dp = self.pitch_target_rad - self.pitch_rad
            if abs(pitch_rate * dt_s) > abs(dp):
                pitch_rate = dp / dt_s
        new_pitch = self.pitch_rad + pitch_rate * dt_s
        clipped = min(max(new_pitch, lim.pitch_min_rad), lim.pitch_max_rad)
        self.pitch_rate_rad_s = (clipped - self.pitch_rad) / dt_s
        self.pitch_rad = clipped
        self.yaw_body_rate_rad_s = yaw_rate
        self.yaw_body_rad = wrap_pi(self.yaw_body_rad + yaw_rate * dt_s)

    # -- reporting -------------------------------------------------------------------------
    def earth_angles(self, vehicle_yaw_rad: float) -> tuple[float, float, float]:
        """(roll_rad, pitch_rad, yaw_rad) of the camera in the earth frame (yaw from North)."""
        return self.roll_rad, self.pitch_rad, wrap_pi(self.yaw_body_rad + vehicle_yaw_rad)

    @property
    def device_flags(self) -> int:
        """GIMBAL_DEVICE_ATTITUDE_STATUS flags as ArduPilot sends them: 44 normally
        (ROLL_LOCK | PITCH_LOCK | YAW_IN_VEHICLE_FRAME), 60 with an earth-frame yaw target
        (+ YAW_LOCK), 46 / 45 in NEUTRAL / RETRACT."""
        flags = FLAG_ROLL_LOCK | FLAG_PITCH_LOCK | FLAG_YAW_IN_VEHICLE_FRAME
        if self.retract:
            return flags | FLAG_RETRACT
        if self.neutral:
            return flags | FLAG_NEUTRAL
        earth = self.yaw_target_earth if self.mode == "angle" else self.yaw_rate_earth
        return flags | FLAG_YAW_LOCK if earth else flags

    def quaternion(self):
        """(w, x, y, z): horizon-referenced roll/pitch with vehicle-frame yaw, as ArduPilot."""
        return quat_from_euler(self.roll_rad, self.pitch_rad, self.yaw_body_rad)

    def snapshot(self) -> dict:
        return {"roll_rad": self.roll_rad, "pitch_rad": self.pitch_rad, "yaw_body_rad": self.yaw_body_rad,
                "mode": self.mode, "flags": self.device_flags}
