"""The MAVLink link adapter (pymavlink) shared by both processes, and the clock they run on.

- :class:`SystemClock` / :class:`SimClock`: every timestamp the processes produce comes from a
  clock object, so replay and closed-loop tests run on simulated time, deterministically.
- :class:`MavLink`: one connection string (``udp:127.0.0.1:14550``, ``udpout:HOST:PORT``,
  ``tcp:127.0.0.1:5760``, ``/dev/ttyACM0,921600``), MAVLink 2, our own sysid/compid, HEARTBEAT as
  an onboard controller, non-blocking polling (never ``blocking=True`` in a loop that must send
  setpoints on time), counters of what came in, what was corrupt, and per-sender liveness with
  reboot detection (heartbeat gap, boot time going backwards).
- Optional MAVLink 2 signing (``signing_key``): every outgoing message signed; incoming unsigned,
  wrongly signed or replayed (old timestamp) messages dropped and counted in ``rejected``; and an
  optional ``allowed_sysids`` whitelist (messages from any other system dropped and counted).
"""

from __future__ import annotations

import logging
import os
import time
from collections import Counter
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink picks its wire protocol: gimbal v2 ids > 255

from pymavlink import mavutil  # noqa: E402

from shared.log_once import log_once  # noqa: E402
from shared.mavlink_decode import BootClock  # noqa: E402
from shared.signing import KEY_BYTES, key_id, signing_timestamp  # noqa: E402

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
                 clock=None, dialect: str = "ardupilotmega", heartbeat_timeout_s: float = 3.0,
                 signing_key: bytes | None = None, signing_link_id: int = 0,
                 allowed_sysids: frozenset[int] | set[int] | None = None) -> None:
        if not 1 <= source_system <= 255 or not 0 <= source_component <= 255:
            raise ValueError(f"invalid sysid/compid {source_system}/{source_component}")
        if signing_key is not None and len(signing_key) != KEY_BYTES:
            raise ValueError(f"signing_key must be {KEY_BYTES} bytes, got {len(signing_key)}")
        if not 0 <= signing_link_id <= 255:
            raise ValueError(f"signing_link_id must be 0..255, got {signing_link_id}")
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
        self.rejected: Counter = Counter()
        """Messages dropped by policy: ``unsigned``, ``bad_signature``, ``replayed``, ``foreign_sysid``."""
        self.peers: dict[tuple[int, int], Peer] = {}
        self.events: list[str] = []
        self.allowed_sysids = None if allowed_sysids is None else frozenset(int(s) for s in allowed_sysids)
        self.signing = signing_key is not None
        if signing_key is not None:
            self._setup_signing(bytes(signing_key), signing_link_id)

    def _setup_signing(self, key: bytes, link_id: int) -> None:
        self.conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda _mav, _msg_id: False,
                                initial_timestamp=signing_timestamp(self.clock.unix_s()), link_id=link_id)
        original = self.mav.check_signature
        rejected = self.rejected

        def check_signature(msgbuf, src_system, src_component):
            ok = original(msgbuf, src_system, src_component)
            if not ok:
                import hashlib

                h = hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6]
                rejected["replayed" if h == bytes(msgbuf[-6:]) else "bad_signature"] += 1
            return ok

        self.mav.check_signature = check_signature
        log.info("link %s: MAVLink 2 signing on (key %s, link id %d)", self.connection, key_id(key), link_id)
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
        BAD_DATA and dropped, never raised; so are messages refused by the signing policy or the
        sysid whitelist (counted in ``rejected``)."""
        out = []
        for _ in range(max_messages):
            before = self._signing_counts()
            try:
                msg = self.conn.recv_msg()
            except (OSError, ValueError, IndexError, TypeError) as exc:
                self.received["BAD_DATA"] += 1
                log.debug("link %s: unreadable bytes: %s", self.connection, exc)
                continue
            if msg is None:
                break
            kind = msg.get_type()
            if kind == "BAD_DATA" and self.signing:
                after = self._signing_counts()
                if after[0] > before[0]:  # refused by the signing policy, not corrupt
                    self.rejected["unsigned"] += (after[0] - before[0]) - (after[1] - before[1])
                    self._once_per_kind("signing", f"link {self.connection}: dropping messages that are not "
                                        "correctly signed (counted in rejected)")
                    continue
            self.received[kind] += 1
            if kind == "BAD_DATA":
                continue
            if self.allowed_sysids is not None and msg.get_srcSystem() not in self.allowed_sysids:
                self.rejected["foreign_sysid"] += 1
                self._once_per_kind(f"sysid{msg.get_srcSystem()}", f"link {self.connection}: dropping messages "
                                    f"from sysid {msg.get_srcSystem()} (not in {sorted(self.allowed_sysids)})")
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
                self._event(f"peer {key[0]}/{key[1]}: heartbeat back after {now - peer.last_heartbeat_s:.1f} s",
                            logging.INFO)
            peer.last_heartbeat_s = now
            peer.mav_type, peer.autopilot = msg.type, msg.autopilot
        t_boot_ms = getattr(msg, "time_boot_ms", None)
        if t_boot_ms is not None and peer.boot.observe(t_boot_ms * 1e-3):
            peer.reboots += 1
            self._event(f"peer {key[0]}/{key[1]}: boot time went back to {t_boot_ms / 1000:.1f} s: rebooted")

    def _signing_counts(self) -> tuple[int, int]:
        """pymavlink's (rejected, bad signature) counters; unsigned rejects = the difference."""
        if not self.signing:
            return (0, 0)
        sg = self.mav.signing
        return int(getattr(sg, "reject_count", 0)), int(sg.badsig_count)

    def _once_per_kind(self, kind: str, text: str) -> None:
        log_once(log, self.__dict__.setdefault("_logged_kinds", set()), kind, logging.WARNING, text)

    def _event(self, text: str, level: int = logging.WARNING) -> None:
        log.log(level, text)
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
