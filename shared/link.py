"""The MAVLink link adapter (pymavlink) shared by both processes, and the clock they run on.

- :class:`SystemClock` / :class:`SimClock`: every timestamp the processes produce comes from a
  clock object, so replay and closed-loop tests run on simulated time, deterministically.
- :class:`MavLink`: one connection string (``udp:127.0.0.1:14550``, ``udpout:HOST:PORT``,
  ``tcp:127.0.0.1:5760``, ``/dev/ttyACM0,921600``), MAVLink 2, our own sysid/compid, HEARTBEAT as
  an onboard controller, non-blocking polling (never ``blocking=True`` in a loop that must send
  setpoints on time), counters of what came in, what was corrupt, and per-sender liveness with
  reboot detection (heartbeat gap, boot time going backwards).
"""

from __future__ import annotations

import logging
import os
import time
from collections import Counter
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink picks its wire protocol: gimbal v2 ids > 255

from pymavlink import mavutil  # noqa: E402

from shared.mavlink_decode import BootClock  # noqa: E402

log = logging.getLogger(__name__)

MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_COMP_ID_ONBOARD_COMPUTER = 191


class SystemClock:
    """Wall clock: ``monotonic_s`` for intervals and ages, ``unix_s`` for UTC stamps."""

    def monotonic_s(self) -> float:
        return time.monotonic()

    def unix_s(self) -> float:
        return time.time()


class SimClock:
    """A clock that moves only when told to (replay, closed-loop simulation)."""

    def __init__(self, t0_unix_s: float = 1_797_000_000.0, t0_monotonic_s: float = 0.0) -> None:
        self._unix0 = t0_unix_s
        self._mono0 = t0_monotonic_s
        self._t = 0.0

    def advance(self, dt_s: float) -> None:
        if dt_s < 0:
            raise ValueError(f"SimClock cannot go backwards (dt_s = {dt_s})")
        self._t += dt_s

    def set(self, elapsed_s: float) -> None:
        if elapsed_s < self._t:
            raise ValueError(f"SimClock cannot go backwards ({elapsed_s} < {self._t})")
        self._t = elapsed_s

    def monotonic_s(self) -> float:
        return self._mono0 + self._t

    def unix_s(self) -> float:
        return self._unix0 + self._t


@dataclass
class Peer:
    """What we know about one (sysid, compid) that talks to us."""

    sysid: int
    compid: int
    last_heartbeat_s: float | None = None
    mav_type: int | None = None
    autopilot: int | None = None
    boot: BootClock = field(default_factory=BootClock)
    reboots: int = 0


class MavLink:
    """A MAVLink 2 connection with our identity. ``poll`` never blocks longer than asked."""

    def __init__(self, connection: str, source_system: int, source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER,
                 clock=None, dialect: str = "ardupilotmega", heartbeat_timeout_s: float = 3.0) -> None:
        if not 1 <= source_system <= 255 or not 0 <= source_component <= 255:
            raise ValueError(f"invalid sysid/compid {source_system}/{source_component}")
        self.connection = connection
        self.clock = clock or SystemClock()
        self.heartbeat_timeout_s = heartbeat_timeout_s
        try:
            self.conn = mavutil.mavlink_connection(connection, source_system=source_system,
                                                   source_component=source_component, dialect=dialect,
                                                   autoreconnect=True, udp_timeout=0)
        except Exception as exc:  # pymavlink raises plain Exceptions / OSError for bad devices
            raise ConnectionError(f"cannot open MAVLink connection {connection!r}: {exc}") from exc
        self.mav = self.conn.mav
        self.received: Counter = Counter()
        self.sent: Counter = Counter()
        self.peers: dict[tuple[int, int], Peer] = {}
        self.events: list[str] = []

    @property
    def sysid(self) -> int:
        return self.mav.srcSystem

    @property
    def compid(self) -> int:
        return self.mav.srcComponent

    def send(self, msg_name: str, **fields) -> None:
        """Encode and send one message by its MAVLink name (``"GPS_INPUT"``), fields as in the XML."""
        msg = getattr(self.mav, f"{msg_name.lower()}_encode")(**fields)
        self.conn.mav.send(msg)
        self.sent[msg_name.upper()] += 1

    def send_heartbeat(self) -> None:
        """HEARTBEAT as an onboard controller (MAV_TYPE_ONBOARD_CONTROLLER, no autopilot)."""
        self.send("HEARTBEAT", type=MAV_TYPE_ONBOARD_CONTROLLER, autopilot=MAV_AUTOPILOT_INVALID, base_mode=0,
                  custom_mode=0, system_status=MAV_STATE_ACTIVE)

    def poll(self, max_messages: int = 200) -> list:
        """Up to ``max_messages`` already-arrived messages; corrupt bytes are counted as
        BAD_DATA and dropped, never raised."""
        out = []
        for _ in range(max_messages):
            try:
                msg = self.conn.recv_msg()
            except (OSError, ValueError, IndexError, TypeError) as exc:
                self.received["BAD_DATA"] += 1
                log.debug("link %s: unreadable bytes: %s", self.connection, exc)
                continue
            if msg is None:
                break
            kind = msg.get_type()
            self.received[kind] += 1
            if kind == "BAD_DATA":
                continue
            self._track_peer(msg)
            out.append(msg)
        return out

    def _track_peer(self, msg) -> None:
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        peer = self.peers.get(key)
        if peer is None:
            peer = self.peers[key] = Peer(*key)
        now = self.clock.monotonic_s()
        if msg.get_type() == "HEARTBEAT":
            if peer.last_heartbeat_s is not None and now - peer.last_heartbeat_s > self.heartbeat_timeout_s:
                self._event(f"peer {key[0]}/{key[1]}: heartbeat back after {now - peer.last_heartbeat_s:.1f} s")
            peer.last_heartbeat_s = now
            peer.mav_type, peer.autopilot = msg.type, msg.autopilot
        t_boot_ms = getattr(msg, "time_boot_ms", None)
        if t_boot_ms is not None and peer.boot.observe(t_boot_ms * 1e-3):
            peer.reboots += 1
            self._event(f"peer {key[0]}/{key[1]}: boot time went back to {t_boot_ms / 1000:.1f} s: rebooted")

    def _event(self, text: str) -> None:
        log.warning(text)
        self.events.append(text)

    def heartbeat_age_s(self, sysid: int, compid: int) -> float | None:
        """Seconds since the peer's last HEARTBEAT, None if never heard."""
        peer = self.peers.get((sysid, compid))
        if peer is None or peer.last_heartbeat_s is None:
            return None
        return self.clock.monotonic_s() - peer.last_heartbeat_s

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass
