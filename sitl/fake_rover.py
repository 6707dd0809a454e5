"""A fake ArduRover autopilot behind a real UDP socket, for the ground process: it streams HEARTBEAT
(MAV_TYPE_GROUND_ROVER, ArduPilot), SYSTEM_TIME, EKF_STATUS_REPORT and GPS_RAW_INT at 1 Hz on its own
boot clock, as the real ArduRover 4.7 streams them unasked on the serial port the ground process is
wired to (SITL serial 1: about 30 message types at 0.95-1.0 Hz each, measured), and records every
GPS_INPUT, VISION_POSITION_ESTIMATE, ODOMETRY, SET_GPS_GLOBAL_ORIGIN and HEARTBEAT it receives
(``received``, each with the simulated time ``t_s`` it arrived and the decoded fields).

What the real firmware does with the feed, as measured on ArduRover 4.7 SITL (:mod:`sitl.firmware_rules`):

- GPS_INPUT goes to the GPS instance its ``gps_id`` names, dropped unless that instance is of type 14
  (``gps_types``: GPS1_TYPE, GPS2_TYPE; default 14, 0 as ``params/gps-input.parm``); GPS_RAW_INT
  echoes what GPS1 took (NO_FIX before the first and 4 s after the last);
- EKF3 uses it (:class:`sitl.firmware_rules.RoverEkfSources`, EKF_STATUS_REPORT 167 -> 831 and "EKF3 IMU0
  is using GPS") once the alignment checks passed for ``gps_accept_delay_s`` (10 s) and the gyro
  biases are learned (43 s after boot standing), keeps it through any 3-D fix and drops it 7.17 s
  after the last one (flags 37); VISION_POSITION_ESTIMATE is used after 0.2 s whatever its covariance;
  which of the two: ``ek3_src1_posxy`` (3 = GPS, as params/gps-input.parm; 6 = external navigation,
  as params/vision.parm: a GPS_INPUT then sets the origin and is never used, measured);
- STATUSTEXT as the firmware words it: "GPS 1: detected MAV", "EKF3 IMU0 origin set", "EKF3 IMU0 is
  using GPS" with "AHRS: EKF3 active", "AHRS: DCM active" (use lost), "AHRS: EKF3 active" (used again).

SYSTEM_TIME's ``time_unix_usec`` is its RTC as ArduPilot: 0 until a GPS time set it;
``rtc_set_at_s`` = when its own receiver did, None = it has none, and then the first GPS_INPUT with
fix_type >= 3 and time_week > 0 sets it, with the time that says.

``down`` windows emulate the link going away (nothing sent, everything received dropped);
:meth:`reboot` restarts its boot clock (the ground process must announce the origin again).
Deterministic on a simulated clock: :meth:`step` ``(t_s)``.
"""

from __future__ import annotations

import logging
import socket

from shared.mavlink.autopilot_feed import GPS_EPOCH_UNIX_S, GPS_LEAP_SECONDS
from sitl import telemetry
from sitl.firmware_rules import EK3_SRC_GPS, GPS_TYPE_MAV, MavlinkGps, RoverEkfSources
from sitl.telemetry import BOOT_OFFSET_S, mavlink

log = logging.getLogger(__name__)

RECORDED = ("GPS_INPUT", "VISION_POSITION_ESTIMATE", "ODOMETRY", "SET_GPS_GLOBAL_ORIGIN", "HEARTBEAT",
            "NAMED_VALUE_FLOAT", "STATUSTEXT", "COMMAND_LONG")


class FakeRover:
    """Fake ArduRover on UDP ``bind`` (port 0 = any free port), sysid ``sysid`` / compid 1, booted at
    ``booted_at_s`` on the simulated clock (default a minute before 0: aligned, biases learned)."""

    def __init__(self, bind=("127.0.0.1", 0), sysid: int = 2, down_windows_s=(), rtc_set_at_s: float | None = 0.0,
                 gps_types=(GPS_TYPE_MAV, 0), gps_accept_delay_s: float = 10.0,
                 booted_at_s: float = -BOOT_OFFSET_S, ek3_src1_posxy: int = EK3_SRC_GPS) -> None:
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
        self.boot_t0_s = booted_at_s
        self.gps = MavlinkGps(gps_types, booted_at_s)
        self.ekf = RoverEkfSources(gps_accept_delay_s, booted_at_s=booted_at_s, ek3_src1_posxy=ek3_src1_posxy)
        self._events_sent = 0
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
        self.gps = MavlinkGps(self.gps.types, self.t_s)
        self.ekf = RoverEkfSources(self.ekf.gps_accept_delay_s, booted_at_s=self.t_s,
                                   ek3_src1_posxy=self.ekf.ek3_src1_posxy)
        self._events_sent = 0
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
                    fields = m.to_dict()
                    self.received[kind].append({"t_s": self.t_s, "seq": self._seq,
                                                "src": (m.get_srcSystem(), m.get_srcComponent()), **fields})
                    if kind == "GPS_INPUT" and self.gps.take(self.t_s, fields):
                        self.ekf.on_gps_input(self.t_s, fields)
                    elif kind == "VISION_POSITION_ESTIMATE":
                        self.ekf.on_vision(self.t_s, fields)

    def step(self, t_s: float) -> None:
        self.t_s = t_s
        self._poll()
        self.ekf.step(t_s)
        if self.is_down() or t_s < self.boot_t0_s:  # down, or not yet booted: silent
            return
        for i in self.gps.detected:
            self._statustext(f"GPS {i + 1}: detected MAV")
        self.gps.detected.clear()
        for _, text in self.ekf.events[self._events_sent:]:
            self._statustext(text)
        self._events_sent = len(self.ekf.events)
        if t_s + 1e-9 < self._next_hb_s:
            return
        self._next_hb_s += 1.0
        self._send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                     mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0,
                                                     mavlink.MAV_STATE_ACTIVE, 3))
        if self.rtc_offset_us is None and self.rtc_set_at_s is not None and t_s >= self.rtc_set_at_s:
            self.rtc_offset_us = telemetry.EPOCH_UNIX_US
        unix_us = 0 if self.rtc_offset_us is None else self.rtc_offset_us + int(round(t_s * 1e6))
        self._send(mavlink.MAVLink_system_time_message(unix_us, self.boot_ms()))
        self._send(mavlink.MAVLink_ekf_status_report_message(self.ekf_flags(), 0.01, 0.01, 0.01, 0.01, 0.0, 0.0))
        self._send(self.gps.gps_raw_int(t_s, self.boot_ms() * 1000))

    def ekf_flags(self, t_s: float | None = None) -> int:
        """EKF_STATUS_REPORT.flags: 831 while EKF3 uses our feed (:class:`EkfSources`)."""
        return self.ekf.flags(self.t_s if t_s is None else t_s)

    def _statustext(self, text: str) -> None:
        self._send(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_INFO, text.encode()))

    def stream(self, kinds=("GPS_INPUT", "VISION_POSITION_ESTIMATE", "ODOMETRY", "SET_GPS_GLOBAL_ORIGIN")) -> list:
        """What it received as ``(t_s, kind, fields)`` in arrival order (for the conformance checker)."""
        out = [(m["t_s"], k, m) for k in kinds for m in self.received[k]]
        return sorted(out, key=lambda r: r[2]["seq"])

    def close(self) -> None:
        self.sock.close()
