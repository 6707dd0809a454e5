"""The companion's gimbal client: Gimbal Protocol v2 first, MAV_CMD_DO_MOUNT_CONTROL as fallback.

A state machine driven by the messages the autopilot sends and by ``tick`` (time from an injected
clock), which emits MAVLink through an injected ``send(msg_name, fields)``:

    DISCOVERING --GIMBAL_MANAGER_INFORMATION--> CONFIGURING --ACK ACCEPTED--> MANAGER
         | no answer after the retries, or            | ACK DENIED/FAILED/UNSUPPORTED, or no ACK
         | refused and no answer within the time      |
         v                                             v
    MOUNT_FALLBACK  <----------------------------------+

In MANAGER mode rate setpoints go out as GIMBAL_MANAGER_SET_ATTITUDE (rad/s); in MOUNT_FALLBACK
the rates are integrated into angle targets sent with DO_MOUNT_CONTROL (degrees). Every switch is
logged with its reason and kept in ``events``. ``stop`` (shutdown: Ctrl-C, SIGTERM) sends an
explicit zero rate (the 4.7 SITL kept turning after a rate stream stopped) and hands primary control
back (DO_GIMBAL_MANAGER_CONFIGURE -3), so the pilot's ground station can point the gimbal again.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import replace
from enum import Enum

from shared.mavlink import gimbal_commands as gc
from shared.mavlink.gimbal_commands import GimbalLimits

log = logging.getLogger(__name__)

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
                    5: "IN_PROGRESS", 6: "CANCELLED"}


class GimbalMode(str, Enum):
    DISCOVERING = "discovering"
    CONFIGURING = "configuring"
    MANAGER = "manager"
    MOUNT_FALLBACK = "mount_fallback"


class GimbalClient:
    """Takes and keeps control of one gimbal. ``send(msg_name, fields)`` sends a MAVLink message;
    ``now_s()`` is the clock."""

    READS = frozenset({"GIMBAL_MANAGER_INFORMATION", "COMMAND_ACK", "GIMBAL_MANAGER_STATUS"})
    """The messages :meth:`handle` reads (the link decodes only what its owner reads)."""

    def __init__(self, send: Callable[[str, dict], None], now_s: Callable[[], float], our_sysid: int,
                 our_compid: int, target_system: int = 1, target_component: int = 1,
                 limits: GimbalLimits | None = None, answer_timeout_s: float = 1.5, retries: int = 3,
                 yaw_lock: bool = True, setpoint_message: str = "set_attitude") -> None:
        if setpoint_message not in ("set_attitude", "set_pitchyaw"):
            raise ValueError(f"setpoint_message must be set_attitude or set_pitchyaw, got {setpoint_message!r}")
        self.setpoint_message = setpoint_message
        self._send = send
        self._now = now_s
        self.our_sysid, self.our_compid = our_sysid, our_compid
        self.target = (target_system, target_component)
        self.limits = limits or GimbalLimits()
        self.answer_timeout_s = answer_timeout_s
        self.retries = retries
        self.yaw_lock = yaw_lock
        self.mode = GimbalMode.DISCOVERING
        self.gimbal_device_id = 0
        self.events: list[str] = []
        self._tries = 0
        self._asked_at: float | None = None
        self._refused: str | None = None  # a REQUEST_MESSAGE refused while discovering (maybe not ours)
        self._mount_target = [math.radians(-45.0), 0.0]  # pitch, yaw (vehicle frame), rad
        self._last_t: float | None = None
        self.in_control_confirmed = False
        # a DO_GIMBAL_MANAGER_CONFIGURE went out and no ACK refused it: the autopilot may have given
        # us primary control although its ACK has not been read yet (or was lost), so stop() releases
        self._may_hold_control = False
        self._stopped = False

    # --- protocol -------------------------------------------------------------------------------
    def start(self) -> None:
        """Begin discovery: MAV_CMD_REQUEST_MESSAGE(GIMBAL_MANAGER_INFORMATION)."""
        self._stopped = False
        self._switch(GimbalMode.DISCOVERING, "start")
        self._ask()

    def _ask(self) -> None:
        self._tries += 1
        self._asked_at = self._now()
        self._refused = None
        if self.mode is GimbalMode.DISCOVERING:
            fields = gc.request_message_command(*self.target, gc.MSG_GIMBAL_MANAGER_INFORMATION)
        else:
            fields = gc.gimbal_manager_configure_command(*self.target, self.our_sysid, self.our_compid,
                                                         self.gimbal_device_id)
            self._may_hold_control = True
        self._send("COMMAND_LONG", fields)

    def _switch(self, mode: GimbalMode, reason: str) -> None:
        if mode is not self.mode or reason == "start":
            text = f"gimbal: {self.mode.value} -> {mode.value}: {reason}"
            log.info(text)
            self.events.append(text)
        self.mode = mode
        self._tries = 0

    def handle(self, msg) -> None:
        """Feed every message from the autopilot's system."""
        if msg.get_srcSystem() != self.target[0]:
            return
        kind = msg.get_type()
        if kind == "GIMBAL_MANAGER_INFORMATION" and self.mode is GimbalMode.DISCOVERING:
            self.gimbal_device_id = int(msg.gimbal_device_id)
            self.limits = self._intersect_limits(msg)
            self._switch(GimbalMode.CONFIGURING, f"manager found (device {self.gimbal_device_id})")
            self._ask()
        elif kind == "COMMAND_ACK" and getattr(msg, "target_system", self.our_sysid) in (0, self.our_sysid):
            self._handle_ack(msg)
        elif kind == "GIMBAL_MANAGER_STATUS" and self.mode is GimbalMode.MANAGER:
            ours = (msg.primary_control_sysid, msg.primary_control_compid) == (self.our_sysid, self.our_compid)
            if ours and not self.in_control_confirmed:
                self.events.append("gimbal: GIMBAL_MANAGER_STATUS confirms primary control")
            self.in_control_confirmed = ours

    def _handle_ack(self, msg) -> None:
        result = MAV_RESULT_NAMES.get(msg.result, str(msg.result))
        if msg.command == gc.MAV_CMD_REQUEST_MESSAGE and self.mode is GimbalMode.DISCOVERING and msg.result not in (
                MAV_RESULT_ACCEPTED, 5):
            # A COMMAND_ACK does not say which message was requested: this one may answer another
            # request on the link (gimbal.model = "auto" asks GIMBAL_DEVICE_INFORMATION at the same
            # moment, and a servo mount refuses that one). ArduCopter 4.7 SITL, both asked back to
            # back: ACK(280) ACCEPTED at 2.5 ms, ACK(283) FAILED at 3.3 ms, GIMBAL_MANAGER_INFORMATION
            # at 5.0 ms (its answer is deferred to the next stream slot). So a refusal ends the
            # discovery only if no GIMBAL_MANAGER_INFORMATION comes within the answer time (tick).
            if self._asked_at is not None:
                self._refused = result
        elif msg.command == gc.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE and self.mode is GimbalMode.CONFIGURING:
            if msg.result == MAV_RESULT_ACCEPTED:
                self._switch(GimbalMode.MANAGER, "DO_GIMBAL_MANAGER_CONFIGURE accepted")
            else:
                self._may_hold_control = False
                self._switch(GimbalMode.MOUNT_FALLBACK, f"DO_GIMBAL_MANAGER_CONFIGURE {result}: gimbal control "
                                                        "refused, using DO_MOUNT_CONTROL")
        elif msg.command == gc.MAV_CMD_DO_MOUNT_CONTROL and msg.result != MAV_RESULT_ACCEPTED:
            text = f"gimbal: DO_MOUNT_CONTROL {result}"
            log.warning(text)
            self.events.append(text)

    def _intersect_limits(self, info) -> GimbalLimits:
        vals = [info.pitch_min, info.pitch_max, info.yaw_min, info.yaw_max]
        if not all(math.isfinite(v) for v in vals) or info.pitch_min >= info.pitch_max:
            return self.limits
        return replace(self.limits, pitch_min_rad=max(self.limits.pitch_min_rad, info.pitch_min),
                       pitch_max_rad=min(self.limits.pitch_max_rad, info.pitch_max),
                       yaw_min_rad=max(self.limits.yaw_min_rad, info.yaw_min),
                       yaw_max_rad=min(self.limits.yaw_max_rad, info.yaw_max))

    def tick(self) -> None:
        """Retries and time-outs; call at the loop rate."""
        if self.mode not in (GimbalMode.DISCOVERING, GimbalMode.CONFIGURING) or self._asked_at is None:
            return
        if self._now() - self._asked_at < self.answer_timeout_s:
            return
        if self.mode is GimbalMode.DISCOVERING and self._refused is not None:
            self._switch(GimbalMode.MOUNT_FALLBACK, f"REQUEST_MESSAGE(GIMBAL_MANAGER_INFORMATION) {self._refused}, "
                                                    f"no GIMBAL_MANAGER_INFORMATION within {self.answer_timeout_s:g} s")
            return
        if self._tries < self.retries:
            self._ask()
            return
        what = "no GIMBAL_MANAGER_INFORMATION" if self.mode is GimbalMode.DISCOVERING else "no ACK to CONFIGURE"
        self._switch(GimbalMode.MOUNT_FALLBACK, f"{what} after {self.retries} tries")

    # --- setpoints ------------------------------------------------------------------------------
    def command_rates(self, yaw_rate_rad_s: float, pitch_rate_rad_s: float) -> bool:
        """Send one rate setpoint (call at 20-50 Hz). Returns False while still negotiating."""
        t = self._now()
        dt = 0.0 if self._last_t is None else min(max(t - self._last_t, 0.0), 0.5)
        self._last_t = t
        if self.mode is GimbalMode.MANAGER:
            if self.setpoint_message == "set_pitchyaw":  # ArduPilot >= 4.4 only
                self._send("GIMBAL_MANAGER_SET_PITCHYAW", gc.gimbal_manager_set_pitchyaw_rates(
                    *self.target, pitch_rate_rad_s, yaw_rate_rad_s, self.limits, yaw_lock=self.yaw_lock,
                    gimbal_device_id=self.gimbal_device_id))
            else:
                self._send("GIMBAL_MANAGER_SET_ATTITUDE", gc.gimbal_manager_set_attitude_rates(
                    *self.target, pitch_rate_rad_s, yaw_rate_rad_s, self.limits, yaw_lock=self.yaw_lock,
                    gimbal_device_id=self.gimbal_device_id))
            return True
        if self.mode is GimbalMode.MOUNT_FALLBACK:
            self._mount_target[0] = self.limits.clamp_pitch(self._mount_target[0]
                                                            + self.limits.clamp_rate(pitch_rate_rad_s) * dt)
            self._mount_target[1] = self.limits.clamp_yaw(self._mount_target[1]
                                                          + self.limits.clamp_rate(yaw_rate_rad_s) * dt)
            self._send("COMMAND_LONG", gc.do_mount_control_command(*self.target, self._mount_target[0],
                                                                   self._mount_target[1], self.limits))
            return True
        return False

    def sync_mount_target(self, pitch_rad: float, yaw_vehicle_rad: float) -> None:
        """Start the DO_MOUNT_CONTROL angle integration from the gimbal's reported angles (pitch
        from the horizon, yaw in the vehicle frame, rad) instead of the -45 deg default."""
        self._mount_target = [self.limits.clamp_pitch(pitch_rad),
                              self.limits.clamp_yaw(math.remainder(yaw_vehicle_rad, 2 * math.pi))]

    def stop(self) -> None:
        """An explicit zero rate (do not rely on the autopilot's rate timeout), then release
        primary control of the gimbal manager. Also when the request to take control is still
        unanswered (a stop right after CONFIGURE went out: the autopilot may already have given it)
        or never came; only a refused or never-sent request leaves nothing to release."""
        if self.mode is GimbalMode.MANAGER:
            self.command_rates(0.0, 0.0)
            self._release("stopped: gimbal control released")
        elif self._may_hold_control:
            why = "its ACK not read yet" if self.mode is GimbalMode.CONFIGURING else "never refused"
            self._release(f"stopped: gimbal control released (asked for with DO_GIMBAL_MANAGER_CONFIGURE, {why})")
        elif not self._stopped:
            text = f"gimbal: stopped in {self.mode.value}: gimbal control never taken, nothing to release"
            log.info(text)
            self.events.append(text)
        self._stopped = True

    def _release(self, reason: str) -> None:
        self._send("COMMAND_LONG", gc.release_gimbal_control_command(*self.target, self.gimbal_device_id))
        self._may_hold_control = False
        self._switch(GimbalMode.DISCOVERING, reason)
