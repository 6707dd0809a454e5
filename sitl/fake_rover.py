"""A fake ArduRover autopilot behind a real UDP socket, for the ground process: it streams HEARTBEAT
(MAV_TYPE_GROUND_ROVER, ArduPilot) and SYSTEM_TIME at 1 Hz on its own boot clock (``time_unix_usec``
its RTC as ArduPilot: 0 until a GPS time set it; ``rtc_set_at_s`` = when its own receiver did,
None = it has none, and then the first GPS_INPUT with fix_type >= 3 and time_week > 0 sets it,
with the time that says), and records
every GPS_INPUT, VISION_POSITION_ESTIMATE, ODOMETRY, SET_GPS_GLOBAL_ORIGIN and HEARTBEAT it
receives (``received``, each with the simulated time ``t_s`` it arrived and the decoded fields).

``down`` windows emulate the link going away (nothing sent, everything received dropped);
:meth:`reboot` restarts its boot clock (the ground process must announce the origin again).
Deterministic on a simulated clock: :meth:`step` ``(t_s)``.
"""

from __future__ import annotations

import logging
import socket

from shared.autopilot_feed import GPS_EPOCH_UNIX_S, GPS_LEAP_SECONDS
from sitl import telemetry
from sitl.telemetry import BOOT_OFFSET_S, mavlink

log = logging.getLogger(__name__)

RECORDED = ("GPS_INPUT", "VISION_POSITION_ESTIMATE", "ODOMETRY", "SET_GPS_GLOBAL_ORIGIN", "HEARTBEAT",
            "NAMED_VALUE_FLOAT", "STATUSTEXT", "COMMAND_LONG")


class FakeRover:
    """Fake ArduRover on UDP ``bind`` (port 0 = any free port), sysid ``sysid`` / compid 1."""

    def __init__(self, bind=("127.0.0.1", 0), sysid: int = 2, down_windows_s=(), rtc_set_at_s: float | None = 0.0
                 ) -> None:
        self.sysid = sysid
        self.rtc_set_at_s = rtc_set_at_s
        self.rtc_offset_us: int | None = None
        """UTC (µs) minus the simulated time (µs) once the RTC is set; None = unset (SYSTEM_TIME 0)."""
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.mav = telemetry.new_encoder(sysid, 1)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.peers: list = []
        self.received: dict[str, list] = {k: [] for k in RECORDED}
        self.down_windows_s = [tuple(w) for w in down_windows_s]
        self.t_s = 0.0
        self.boot_t0_s = -BOOT_OFFSET_S
        self._next_hb_s = 0.0
        self.dropped = 0
        self.bad_packets = 0
        self._seq = 0

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def is_down(self, t_s: float | None = None) -> bool:
        t = self.t_s if t_s is None else t_s
        return any(a <= t < b for a, b in self.down_windows_s)

    def reboot(self) -> None:
        self.boot_t0_s = self.t_s
        log.info("fake rover rebooted at t=%.2f s", self.t_s)

    def boot_ms(self) -> int:
        return int(round((self.t_s - self.boot_t0_s) * 1000.0))

    def _send(self, msg) -> None:
        buf = telemetry.encode(self.mav, msg)
        for peer in self.peers:
            try:
                self.sock.sendto(buf, peer)
            except OSError as exc:
                log.debug("send to %s failed: %s", peer, exc)

    def _poll(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError, OSError):
                return
            if self.is_down():
                self.dropped += 1
                continue
            if addr not in self.peers:
                self.peers.append(addr)
            try:
                msgs = self.parser.parse_buffer(data) or []
            except mavlink.MAVError:
                self.bad_packets += 1
                continue
            for m in msgs:
                kind = m.get_type()
                if kind == "GPS_INPUT" and self.rtc_offset_us is None and m.fix_type >= 3 and m.time_week > 0:
                    utc_s = GPS_EPOCH_UNIX_S + m.time_week * 604_800 + m.time_week_ms * 1e-3 - GPS_LEAP_SECONDS
                    self.rtc_offset_us = int(round(utc_s * 1e6)) - int(round(self.t_s * 1e6))
                if kind in self.received:
                    self._seq += 1
                    self.received[kind].append({"t_s": self.t_s, "seq": self._seq,
                                                "src": (m.get_srcSystem(), m.get_srcComponent()), **m.to_dict()})

    def step(self, t_s: float) -> None:
        self.t_s = t_s
        self._poll()
        if self.is_down() or t_s + 1e-9 < self._next_hb_s:
            return
        self._next_hb_s += 1.0
        self._send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                     mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0,
                                                     mavlink.MAV_STATE_ACTIVE, 3))
        if self.rtc_offset_us is None and self.rtc_set_at_s is not None and t_s >= self.rtc_set_at_s:
            self.rtc_offset_us = telemetry.EPOCH_UNIX_US
        unix_us = 0 if self.rtc_offset_us is None else self.rtc_offset_us + int(round(t_s * 1e6))
        self._send(mavlink.MAVLink_system_time_message(unix_us, self.boot_ms()))

    def stream(self, kinds=("GPS_INPUT", "VISION_POSITION_ESTIMATE", "ODOMETRY", "SET_GPS_GLOBAL_ORIGIN")) -> list:
        """What it received as ``(t_s, kind, fields)`` in arrival order (for the conformance checker)."""
        out = [(m["t_s"], k, m) for k in kinds for m in self.received[k]]
        return sorted(out, key=lambda r: r[2]["seq"])

    def close(self) -> None:
        self.sock.close()
