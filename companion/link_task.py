"""The autopilot link task: HEARTBEAT at 1 Hz as an onboard controller, the streams the companion
needs asked with MAV_CMD_SET_MESSAGE_INTERVAL (and asked again when one does not arrive), and the
handshakes redone when the autopilot reboots (boot time going backwards) or comes back after a
heartbeat gap (link loss and return). Never blocks: ``tick`` sends what is due, ``dispatch``
routes one polled message.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from shared.mavlink import gimbal_commands as gc

log = logging.getLogger(__name__)

MESSAGE_IDS = {"ATTITUDE": 30, "GLOBAL_POSITION_INT": 33, "GPS_RAW_INT": 24, "GPS2_RAW": 124, "HIGHRES_IMU": 105,
               "SCALED_IMU": 26, "GIMBAL_DEVICE_ATTITUDE_STATUS": 285, "DISTANCE_SENSOR": 132, "SYSTEM_TIME": 2}


class AutopilotLinkTask:
    """``send(msg_name, fields)``, ``now_s()``; ``on_handshake()`` is called whenever the
    handshakes must be (re)done (start, reboot, link back)."""

    def __init__(self, send: Callable[[str, dict], None], send_heartbeat: Callable[[], None],
                 now_s: Callable[[], float], target_system: int, target_component: int, rates_hz: dict[str, float],
                 heartbeat_timeout_s: float = 3.0, stream_check_s: float = 2.0,
                 on_handshake: Callable[[str], None] | None = None) -> None:
        self._send = send
        self._send_heartbeat = send_heartbeat
        self._now = now_s
        self.target = (target_system, target_component)
        self.rates_hz = {k: v for k, v in rates_hz.items() if v > 0}
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.stream_check_s = stream_check_s
        self.on_handshake = on_handshake
        self.last_heartbeat_sent_s: float | None = None
        self.last_autopilot_heartbeat_s: float | None = None
        self.last_seen_s: dict[str, float] = {}
        self.requested_at_s: dict[str, float] = {}
        self.requests_sent = 0
        self.link_up = False
        self.events: list[str] = []
        self._last_check_s: float | None = None
        self._boot_s: float | None = None
        self.reboots = 0

    def _event(self, text: str, level: int = logging.WARNING) -> None:
        """Kept in ``events``; logged at ``level`` (INFO for normal events, WARNING for faults)."""
        log.log(level, "autopilot link: %s", text)
        self.events.append(text)

    def request_streams(self, names=None) -> None:
        now = self._now()
        for name in (names or self.rates_hz):
            self._send("COMMAND_LONG", gc.set_message_interval_command(*self.target, MESSAGE_IDS[name],
                                                                       self.rates_hz[name]))
            self.requested_at_s[name] = now
            self.requests_sent += 1

    @property
    def reads(self) -> frozenset[str]:
        """The messages :meth:`dispatch` reads: HEARTBEAT and the streams it watches. (It also
        reads ``time_boot_ms`` from whatever else it is given, for reboots: the streams carry it.)"""
        return frozenset({"HEARTBEAT", *self.rates_hz})

    def handshake(self, reason: str) -> None:
        log.info("autopilot link: handshake (%s): asking %d streams", reason, len(self.rates_hz))
        self.last_seen_s.clear()
        self.request_streams()
        if self.on_handshake is not None:
            self.on_handshake(reason)

    def dispatch(self, msg) -> None:
        """Feed every message polled from the autopilot link."""
        if msg.get_srcSystem() != self.target[0]:
            return
        now = self._now()
        kind = msg.get_type()
        self.last_seen_s[kind] = now
        if kind == "HEARTBEAT" and msg.get_srcComponent() == self.target[1]:
            gap = None if self.last_autopilot_heartbeat_s is None else now - self.last_autopilot_heartbeat_s
            self.last_autopilot_heartbeat_s = now
            if not self.link_up:
                self.link_up = True
                first = gap is None
                self._event("autopilot heartbeat received" if first else
                            f"autopilot heartbeat back after {gap:.1f} s: redoing handshakes", logging.INFO)
                self.handshake("first heartbeat" if first else "link back")
        t_boot_ms = getattr(msg, "time_boot_ms", None)
        if t_boot_ms is not None and msg.get_srcComponent() == self.target[1]:
            t_boot = t_boot_ms * 1e-3
            if self._boot_s is not None and t_boot < self._boot_s - 1.0:
                self.reboots += 1
                self._boot_s = t_boot
                self._event(f"autopilot boot time went back to {t_boot:.1f} s: rebooted, redoing handshakes")
                self.handshake("reboot")
                return
            self._boot_s = t_boot if self._boot_s is None else max(self._boot_s, t_boot)

    def tick(self) -> None:
        now = self._now()
        if self.last_heartbeat_sent_s is None or now - self.last_heartbeat_sent_s >= 1.0:
            self._send_heartbeat()
            self.last_heartbeat_sent_s = now
        if self.link_up and self.last_autopilot_heartbeat_s is not None \
                and now - self.last_autopilot_heartbeat_s > self.heartbeat_timeout_s:
            self.link_up = False
            self._event(f"no autopilot heartbeat for {now - self.last_autopilot_heartbeat_s:.1f} s: link lost")
        if not self.link_up:
            return
        if self._last_check_s is not None and now - self._last_check_s < self.stream_check_s:
            return
        self._last_check_s = now
        missing = []
        retries = self.__dict__.setdefault("_retries", {})
        for name, hz in self.rates_hz.items():
            seen = self.last_seen_s.get(name)
            asked = self.requested_at_s.get(name, -1e9)
            if seen is not None and now - seen <= 3.0 / hz + 0.5:
                retries.pop(name, None)
                continue
            # a stream the autopilot accepts but never sends (no rangefinder fitted): ask again with
            # back-off (2, 4, 8 ... 60 s), not every check forever
            backoff = min(self.stream_check_s * 2 ** retries.get(name, 0), 60.0)
            if now - asked > backoff:
                missing.append(name)
        if missing:
            new = [n for n in missing if n not in retries]
            for n in missing:
                retries[n] = retries.get(n, 0) + 1
            (log.info if new else log.debug)("autopilot link: streams not arriving, asking again: %s",
                                             ", ".join(missing))
            self.request_streams(missing)
