"""Optional MAVSDK gimbal backend (``gimbal.backend = "mavsdk"``, for PX4 users): the ``mavsdk``
package's Gimbal plugin behind the same port as :class:`companion.gimbal_client.GimbalClient`
(``mode``, ``events``, ``start``, ``tick``, ``handle``, ``command_rates``, ``stop``).

MAVSDK opens its own MAVLink connection (``gimbal.mavsdk_connection``, MAVSDK URL syntax such as
``udpout://127.0.0.1:14555`` or ``serial:///dev/ttyAMA0:921600``) with its own ids
(``gimbal.mavsdk_system`` / ``gimbal.mavsdk_component``); discovery and ``take_control``
(DO_GIMBAL_MANAGER_CONFIGURE with those ids) run in a background thread because the plugin calls
block. Rates go out as deg/s through ``set_angular_rates`` (MAVSDK converts to the rad/s of
GIMBAL_MANAGER_SET_ATTITUDE). Telemetry still comes over the pymavlink link: the Telemetry plugin
is not used. A failure to find or take the gimbal ends in ``MOUNT_FALLBACK`` with no setpoints
(there is no DO_MOUNT_CONTROL through MAVSDK): the process keeps running and logs why.
"""

from __future__ import annotations

import logging
import math
import threading

from companion.gimbal_client import GimbalMode
from shared.mavlink.gimbal_commands import GimbalLimits

log = logging.getLogger(__name__)


class MavsdkGimbal:
    def __init__(self, connection: str, system_id: int, component_id: int, limits: GimbalLimits,
                 yaw_lock: bool = True, discovery_timeout_s: float = 10.0) -> None:
        from mavsdk import Configuration, Mavsdk  # optional dependency, imported only when selected

        self.limits = limits
        self.yaw_lock = yaw_lock
        self.discovery_timeout_s = discovery_timeout_s
        self.mode = GimbalMode.DISCOVERING
        self.events: list[str] = []
        self.in_control_confirmed = False
        self.ids = (system_id, component_id)
        self._drone = Mavsdk(Configuration.create_manual(system_id, component_id, True))
        result = self._drone.add_any_connection(connection)
        if int(result) != 0:  # ConnectionResult.SUCCESS
            raise ConnectionError(f"mavsdk cannot open {connection!r}: {result}")
        self._gimbal = None
        self._gimbal_id = None
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.errors = 0

    def _switch(self, mode: GimbalMode, reason: str) -> None:
        text = f"gimbal (mavsdk): {self.mode.value} -> {mode.value}: {reason}"
        log.info(text) if mode is GimbalMode.MANAGER else log.warning(text)
        self.events.append(text)
        self.mode = mode

    def _negotiate(self) -> None:
        from mavsdk.plugins.gimbal import ControlMode, Gimbal

        try:
            system = self._drone.first_autopilot(self.discovery_timeout_s)
            if system is None:
                self._switch(GimbalMode.MOUNT_FALLBACK, "no autopilot found by mavsdk")
                return
            gimbal = Gimbal(system)
            gimbals = []
            t_wait = 0.0
            while not gimbals and t_wait < self.discovery_timeout_s:
                gimbals = gimbal.gimbal_list().gimbals
                if not gimbals:
                    threading.Event().wait(0.1)
                    t_wait += 0.1
            if not gimbals:
                self._switch(GimbalMode.MOUNT_FALLBACK, "mavsdk found no gimbal manager")
                return
            gid = gimbals[0].gimbal_id
            self._switch(GimbalMode.CONFIGURING, f"manager found by mavsdk (gimbal id {gid})")
            gimbal.take_control(gid, ControlMode.PRIMARY)
            with self._lock:
                self._gimbal, self._gimbal_id = gimbal, gid
            self._switch(GimbalMode.MANAGER, f"take_control accepted (ids {self.ids[0]}/{self.ids[1]})")
        except Exception as exc:  # the plugin raises its own GimbalError types and OSError
            self._switch(GimbalMode.MOUNT_FALLBACK, f"mavsdk gimbal control refused: {exc}")

    # --- the gimbal port -------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self.mode = GimbalMode.DISCOVERING
        self._thread = threading.Thread(target=self._negotiate, name="mavsdk-gimbal", daemon=True)
        self._thread.start()

    def tick(self) -> None:
        pass

    READS = frozenset({"GIMBAL_MANAGER_STATUS"})
    """The messages :meth:`handle` reads from the pymavlink link."""

    def handle(self, msg) -> None:
        if msg.get_type() == "GIMBAL_MANAGER_STATUS" and self.mode is GimbalMode.MANAGER:
            self.in_control_confirmed = (msg.primary_control_sysid, msg.primary_control_compid) == self.ids

    def sync_mount_target(self, pitch_rad: float, yaw_vehicle_rad: float) -> None:
        pass

    def command_rates(self, yaw_rate_rad_s: float, pitch_rate_rad_s: float) -> bool:
        from mavsdk.plugins.gimbal import GimbalMode as MavsdkMode
        from mavsdk.plugins.gimbal import SendMode

        with self._lock:
            gimbal, gid = self._gimbal, self._gimbal_id
        if self.mode is not GimbalMode.MANAGER or gimbal is None:
            return False
        pitch = math.degrees(self.limits.clamp_rate(pitch_rate_rad_s))
        yaw = math.degrees(self.limits.clamp_rate(yaw_rate_rad_s))
        mode = MavsdkMode.YAW_LOCK if self.yaw_lock else MavsdkMode.YAW_FOLLOW
        try:
            gimbal.set_angular_rates(gid, 0.0, pitch, yaw, mode, SendMode.ONCE)
        except Exception as exc:  # a refused setpoint must not stop the control loop
            self.errors += 1
            if self.errors == 1 or self.errors % 100 == 0:
                log.warning("mavsdk set_angular_rates failed (%d so far): %s", self.errors, exc)
            return False
        return True

    def stop(self) -> None:
        """Zero rate, then hand primary control back."""
        if self.mode is GimbalMode.MANAGER:
            self.command_rates(0.0, 0.0)
            with self._lock:
                gimbal, gid = self._gimbal, self._gimbal_id
            try:
                gimbal.release_control(gid)
            except Exception as exc:  # noqa: BLE001 - shutting down: say so, go on closing
                log.warning("mavsdk gimbal release_control failed: %s", exc)
            self.mode = GimbalMode.DISCOVERING

    def close(self) -> None:
        destroy = getattr(self._drone, "destroy", None)
        if destroy:
            destroy()
