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
- Decode only what is read (:meth:`MavLink.read_only`, issue #25): the owner names the messages it
  reads; every other message id is seen in its frame header and skipped before pymavlink's CRC
  check, signature check, unpacking and bookkeeping (counted in ``skipped`` by id, never
  delivered). pymavlink still frames the byte stream (a skipped frame is consumed exactly as a
  decoded one would be); the ids that are read are decoded as pymavlink decodes them: on a
  signed link by pymavlink itself (CRC, signature), on an unsigned one by :func:`fast_decoder`
  (the same CRC check and the same message object, without pymavlink's generic per-field code;
  any frame it is not sure of goes to pymavlink). :meth:`MavLink.skip_when` skips one read id
  while a condition holds (checked at arrival). A skipped message that carries ``time_boot_ms``
  still feeds the sender's reboot detection (``peers``) when its CRC is good, unless the owner
  says it does not use it (on an unsigned link: on a signed one an unverified skipped message
  feeds nothing). On an unsigned link with ``read_only`` pymavlink's own per-message bookkeeping
  (``mavfile.post_message``: its ``messages`` dict with a copy of each instance message,
  packet-loss counters) is not done for the messages read either: nothing reads it, ``poll`` is
  the only way in. On a signed link it is
  (it adopts the partner's signing link id).
- Sending (:meth:`MavLink.send`) on an unsigned link: the generated ``pack`` builds the payload,
  :func:`fast_packer` the frame around it (pymavlink's bytes, without its per-frame objects).
"""

from __future__ import annotations

import logging
import os
import re
import struct
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import partial

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink picks its wire protocol: gimbal v2 ids > 255

from pymavlink import mavutil  # noqa: E402

from shared.mavlink.mavlink_decode import BootClock  # noqa: E402
from shared.mavlink.signing import KEY_BYTES, key_id, signing_timestamp  # noqa: E402
from shared.process.log_once import log_once  # noqa: E402

log = logging.getLogger(__name__)

MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAGIC_V2 = 0xFD
IFLAG_SIGNED = 0x01
ALWAYS_READ = frozenset({"HEARTBEAT"})
"""Read whatever the owner names: the link's own peer liveness (``heartbeat_age_s``) needs it."""
SKIPPED_READS_PER_POLL = 8
"""A poll reads at most this many skipped frames per message it may return (a flood of unread
kinds cannot hold the loop; the rest waits for the next poll)."""


class _Skipped:
    """What the decode hook hands pymavlink for a skipped frame. ``_posted`` in its instance dict
    makes ``mavfile.post_message`` return at once (no bookkeeping for a message nobody reads)."""

    def __init__(self) -> None:
        self._posted = True

    def get_type(self) -> str:
        return "SKIPPED"


SKIPPED = _Skipped()


def boot_ms_offsets(dialect_module) -> dict[int, tuple[int, int]]:
    """``{msgid: (byte offset of time_boot_ms in the payload, crc_extra)}`` for the dialect's
    messages that carry one (wire order: pymavlink's ``ordered_fieldnames`` / ``unpacker``)."""
    out = {}
    for msgid, cls in dialect_module.mavlink_map.items():
        if "time_boot_ms" not in cls.fieldnames:
            continue
        tokens = re.findall(r"(\d*)([a-zA-Z?])", cls.unpacker.format.lstrip("<"))
        offset = 0
        for name, (count, code) in zip(cls.ordered_fieldnames, tokens, strict=True):
            if name == "time_boot_ms":
                out[msgid] = (offset, cls.crc_extra)
                break
            offset += struct.calcsize("<" + code) * int(count or 1)
    return out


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


def fast_decoder(cls, dialect_module) -> Callable | None:
    """pymavlink's ``MAVLink.decode`` for the unsigned frames of one message class, without its
    generic per-field Python: the same CRC (with the class's CRC_EXTRA), zero padding of a trimmed
    payload, field order, array and string handling, message object and its ``_header``,
    ``_msgbuf``, ``_payload``, ``_crc``. Returns None for any frame it does not decode the same way
    for certain (signed, a length or CRC mismatch, an unpacking error): pymavlink's own decode then
    answers it (and raises what it raises). None when the dialect has no C CRC (fastcrc) or
    ignores CRCs."""
    mcrf = getattr(dialect_module, "mcrf4xx", None)
    if mcrf is None or getattr(dialect_module, "MAVLINK_IGNORE_CRC", 0):
        return None
    unpacker, crc_extra = cls.unpacker, bytes((cls.crc_extra,))
    csize, orders, lengths = unpacker.size, list(cls.orders), list(cls.lengths)
    spans = None if sum(lengths) == len(lengths) else [(sum(lengths[:o]), lengths[o]) for o in orders]
    has_bytes = "s" in unpacker.format
    header = dialect_module.MAVLink_header

    def decode(msgbuf):
        n = len(msgbuf)
        if msgbuf[0] == MAGIC_V2:
            hl, incompat, compat, seq, src, comp = 10, msgbuf[2], msgbuf[3], msgbuf[4], msgbuf[5], msgbuf[6]
            msgid = msgbuf[7] | (msgbuf[8] << 8) | (msgbuf[9] << 16)
        else:
            hl, incompat, compat, seq, src, comp, msgid = 6, 0, 0, msgbuf[2], msgbuf[3], msgbuf[4], msgbuf[5]
        mlen = msgbuf[1]
        if incompat or mlen != n - hl - 2:
            return None
        crc = msgbuf[n - 2] | (msgbuf[n - 1] << 8)
        if mcrf(bytes(msgbuf[1:n - 2]) + crc_extra, 0xFFFF) != crc:
            return None
        payload = bytes(msgbuf[hl:n - 2])
        if len(payload) < csize:
            payload += bytes(csize - len(payload))
        try:
            t = unpacker.unpack(payload[:csize])
        except struct.error:
            return None
        if spans is None:
            fields = [t[o] for o in orders]
        else:
            fields = [t[tip] if length == 1 or isinstance(t[tip], bytes) else list(t[tip:tip + length])
                      for tip, length in spans]
        if has_bytes:
            fields = [f.rstrip(b"\0") if isinstance(f, bytes) else f for f in fields]
        try:
            m = cls(*fields)
        except Exception:  # noqa: BLE001 - as pymavlink: its decode raises MAVError for this frame
            return None
        m._signed = False
        m._msgbuf = msgbuf if type(msgbuf) is bytearray else bytearray(msgbuf)
        m._payload = m._msgbuf[6:n - 2]  # pymavlink's own slice (from 6, in MAVLink 2 too)
        m._crc = crc
        m._header = header(msgid, incompat, compat, mlen, seq, src, comp)
        return m

    return decode


def fast_packer(dialect_module) -> Callable | None:
    """pymavlink's ``MAVLink_message._pack`` (header, MAVLink 2 trailing-zero trim, CRC with
    CRC_EXTRA) for an unsigned MAVLink 2 frame, without its header object's packing, its two CRC
    objects and its bytearray copies: ``pack(msg, mav, crc_extra, payload, force_mavlink1=False)``
    returns the same bytes and leaves the same ``_payload``, ``_header``, ``_msgbuf`` and ``_crc``
    on ``msg``; a signed or MAVLink 1 frame is pymavlink's own. None when the dialect is not
    MAVLink 2 or has no C CRC (fastcrc). The payload itself stays the generated ``pack``'s."""
    mcrf = getattr(dialect_module, "mcrf4xx", None)
    if mcrf is None or float(getattr(dialect_module, "WIRE_PROTOCOL_VERSION", "1.0")) != 2.0:
        return None
    header_v2, crc_le = struct.Struct("<BBBBBBBHB"), struct.Struct("<H")
    header = dialect_module.MAVLink_header
    pymavlink_pack = dialect_module.MAVLink_message._pack

    def pack(msg, mav, crc_extra: int, payload: bytes, force_mavlink1: bool = False) -> bytes:
        if force_mavlink1 or mav.signing.sign_outgoing:
            return pymavlink_pack(msg, mav, crc_extra, payload, force_mavlink1)
        plen = len(payload)
        while plen > 1 and payload[plen - 1] == 0:
            plen -= 1
        body = payload[:plen]
        msgid, seq, src, comp = msg._header.msgId, mav.seq, mav.srcSystem, mav.srcComponent
        head = header_v2.pack(MAGIC_V2, plen, 0, 0, seq, src, comp, msgid & 0xFFFF, msgid >> 16)
        crc = mcrf(head[1:] + body + bytes((crc_extra,)), 0xFFFF)
        buf = head + body + crc_le.pack(crc)
        msg._payload = body
        msg._header = header(msgid, incompat_flags=0, compat_flags=0, mlen=plen, seq=seq, srcSystem=src,
                             srcComponent=comp)
        msg._msgbuf = bytearray(buf)
        msg._crc = crc
        return buf

    return pack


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
        self.sent_total = 0
        """Every message :meth:`send` sent (the sum of ``sent``, kept as it goes)."""
        self.rejected: Counter = Counter()
        """Messages dropped by policy: ``unsigned``, ``bad_signature``, ``replayed``, ``foreign_sysid``."""
        self.peers: dict[tuple[int, int], Peer] = {}
        self.events: list[str] = []
        self.allowed_sysids = None if allowed_sysids is None else frozenset(int(s) for s in allowed_sysids)
        self.signing = signing_key is not None
        if signing_key is not None:
            self._setup_signing(bytes(signing_key), signing_link_id)
        self.skipped: Counter = Counter()
        """Frames not decoded (:meth:`read_only`, :meth:`skip_when`), by message id."""
        self._read_ids: frozenset[int] | None = None
        self._skip_when: dict[int, Callable[[int, float], bool]] = {}
        self._dialect = sys.modules[type(self.mav).__module__]
        self._boot_offsets: dict[int, tuple[int, int]] = {}
        self._fast: dict[int, Callable] = {}
        self._recv = self.conn.recv_msg
        self._fast_pack = fast_packer(self._dialect)

    # --- decode only what is read -----------------------------------------------------------------
    def read_only(self, names: Iterable[str] | None, skipped_boot_times: bool = True) -> None:
        """Deliver only these messages (by MAVLink name; HEARTBEAT always): every other id is
        skipped in its frame header, before any decoding (see the module docstring).
        ``skipped_boot_times`` False: the owner does not use ``peers``' reboot detection, skipped
        frames do not feed it. ``None``: decode and deliver everything again (no :meth:`skip_when`
        either), as a link that was never told."""
        if names is None:
            self._read_ids = None
            self._skip_when.clear()
            self.mav.__dict__.pop("decode", None)
            self._recv = self.conn.recv_msg
            return
        ids = set()
        for name in set(names) | ALWAYS_READ:
            cls = getattr(self._dialect, f"MAVLink_{name.lower()}_message", None)
            if cls is None:
                raise ValueError(f"read_only: {name!r} is not a message of this link's dialect")
            ids.add(cls.id)
        self._read_ids = frozenset(ids)
        self._boot_offsets = boot_ms_offsets(self._dialect) if skipped_boot_times else {}
        self._fast = {i: f for i in ids if (f := fast_decoder(self._dialect.mavlink_map[i], self._dialect))}
        if self.mav.__dict__.get("decode") is None:
            self._install_decode_hook()
        self._recv = self._recv_udp if isinstance(self.conn, mavutil.mavudp) else self.conn.recv_msg

    def skip_when(self, name: str, condition: Callable[[int, float], bool] | None) -> None:
        """Skip ``name`` (a message :meth:`read_only` reads) whenever ``condition(src_system,
        now_s)`` is true at its arrival (``now_s`` on this link's clock); None removes it."""
        msgid = getattr(self._dialect, f"MAVLink_{name.lower()}_message").id
        if condition is None:
            self._skip_when.pop(msgid, None)
        else:
            self._skip_when[msgid] = condition

    def skipped_by_name(self) -> dict[str, int]:
        names = self._dialect.mavlink_map
        return {(names[i].msgname if i in names else f"UNKNOWN_{i}"): n for i, n in self.skipped.items()}

    def _install_decode_hook(self) -> None:
        self._decode_all = self.mav.decode
        self.mav.decode = self._decode_frame  # pymavlink's framing calls self.decode(frame): an instance attribute wins

    def _decode_frame(self, msgbuf):
        """One whole frame (pymavlink's framing, or :meth:`_recv_udp`): SKIPPED, or pymavlink's decode."""
        if msgbuf[0] == MAGIC_V2:
            msgid, src = msgbuf[7] | (msgbuf[8] << 8) | (msgbuf[9] << 16), msgbuf[5]
        else:
            msgid, src = msgbuf[5], msgbuf[3]
        if msgid in self._read_ids:
            condition = self._skip_when.get(msgid) if self._skip_when else None
            if condition is None or not condition(src, self.clock.monotonic_s()):
                fast = None if self.signing else self._fast.get(msgid)
                msg = fast(msgbuf) if fast is not None else None
                if msg is None:
                    if type(msgbuf) is not bytearray:
                        msgbuf = bytearray(msgbuf)
                    msg = self._decode_all(msgbuf)  # CRC, signature, payload: pymavlink's own
                if not self.signing:
                    msg._posted = True  # mavfile.post_message's bookkeeping: nobody reads it
                return msg
        self.skipped[msgid] += 1
        if msgid in self._boot_offsets and not self.signing:
            self._skipped_boot_time(msgbuf, msgid, src)
        return SKIPPED

    def _recv_udp(self):
        """``mavudp.recv_msg`` for a datagram that is exactly one frame, the usual case (the same
        decode, counters and BAD_DATA as pymavlink's parser, without its byte buffer); anything
        else (a datagram of several frames, a partial one, garbage, bytes already buffered) goes
        through pymavlink's own ``recv_msg`` unchanged."""
        conn, mav = self.conn, self.mav
        if mav.buf_index < len(mav.buf):
            return conn.recv_msg()
        s = conn.recv()
        n = len(s)
        if n == 0:
            return None
        if conn.first_byte:
            conn.auto_mavlink_version(s)
        magic = s[0]
        if magic == MAGIC_V2 and n >= 12 and not s[2] & ~IFLAG_SIGNED:
            expected = s[1] + 12 + (13 if s[2] & IFLAG_SIGNED else 0)
        elif magic == 0xFE and n >= 8:
            expected = s[1] + 8
        else:
            expected = -1
        if expected != n:
            m = mav.parse_char(s)
            if m is not None:
                conn.post_message(m)
            return m
        mav.total_bytes_received += n
        try:
            m = self._decode_frame(s)
        except self._dialect.MAVError as reason:  # as pymavlink's robust parser: a BAD_DATA message
            m = self._dialect.MAVLink_bad_data(bytearray(s), reason.message)
            mav.total_receive_errors += 1
        mav.total_packets_received += 1
        if m is not SKIPPED:
            conn.post_message(m)
        return m

    def _skipped_boot_time(self, msgbuf, msgid: int, src: int) -> None:
        """A skipped frame's ``time_boot_ms`` into its sender's reboot detection, if its CRC is good."""
        if self.allowed_sysids is not None and src not in self.allowed_sysids:
            return
        v2 = msgbuf[0] == MAGIC_V2
        header_len, mlen = (10 if v2 else 6), msgbuf[1]
        if v2 and msgbuf[2] & IFLAG_SIGNED:
            return  # only possible unverified: signed frames on an unsigned link feed nothing
        end = header_len + mlen
        if len(msgbuf) != end + 2:
            return
        offset, crc_extra = self._boot_offsets[msgid]
        crc = self._dialect.x25crc(bytes(msgbuf[1:end]) + bytes((crc_extra,))).crc
        if crc != msgbuf[end] | (msgbuf[end + 1] << 8):
            return
        start = header_len + offset
        t_boot_ms = int.from_bytes(bytes(msgbuf[start:min(start + 4, end)]).ljust(4, b"\0"), "little")
        compid = msgbuf[6] if v2 else msgbuf[4]
        self._observe_boot(self._peer((src, compid)), t_boot_ms)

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
        fast = self._fast_pack
        if fast is None or self.signing:
            self.conn.mav.send(msg)
        else:  # the generated pack() builds the payload and calls self._pack: the fast one, this once
            msg._pack = partial(fast, msg)
            try:
                self.conn.mav.send(msg)
            finally:
                del msg._pack  # no msg -> partial -> msg cycle left for the garbage collector
        self.sent[msg_name.upper()] += 1
        self.sent_total += 1

    def send_heartbeat(self) -> None:
        """HEARTBEAT as an onboard controller (MAV_TYPE_ONBOARD_CONTROLLER, no autopilot)."""
        self.send("HEARTBEAT", type=MAV_TYPE_ONBOARD_CONTROLLER, autopilot=MAV_AUTOPILOT_INVALID, base_mode=0,
                  custom_mode=0, system_status=MAV_STATE_ACTIVE)

    def poll(self, max_messages: int = 200) -> list:
        """Up to ``max_messages`` already-arrived messages; corrupt bytes are counted as
        BAD_DATA and dropped, never raised (on a :meth:`read_only` link a corrupt frame whose id
        reads as one not read is skipped unchecked and counted in ``skipped`` instead); so are
        messages refused by the signing policy or the sysid whitelist (counted in ``rejected``).
        Messages skipped by :meth:`read_only` are counted in ``skipped`` and do not count towards
        ``max_messages`` (at most ``SKIPPED_READS_PER_POLL`` times as many of them are read in one
        poll)."""
        out = []
        left = max_messages
        skipped_left = SKIPPED_READS_PER_POLL * max_messages
        signing = self.signing
        while left > 0:
            before = self._signing_counts() if signing else (0, 0)
            try:
                msg = self._recv()
            except (OSError, ValueError, IndexError, TypeError) as exc:
                left -= 1
                self.received["BAD_DATA"] += 1
                log.debug("link %s: unreadable bytes: %s", self.connection, exc)
                continue
            if msg is None:
                break
            if msg is SKIPPED:  # not read by the owner (read_only): counted in skipped
                skipped_left -= 1
                if skipped_left <= 0:
                    break
                continue
            left -= 1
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

    def _peer(self, key: tuple[int, int]) -> Peer:
        peer = self.peers.get(key)
        if peer is None:
            peer = self.peers[key] = Peer(*key)
        return peer

    def _observe_boot(self, peer: Peer, t_boot_ms: int) -> None:
        if peer.boot.observe(t_boot_ms * 1e-3):
            peer.reboots += 1
            self._event(f"peer {peer.sysid}/{peer.compid}: boot time went back to {t_boot_ms / 1000:.1f} s: rebooted")

    def _track_peer(self, msg) -> None:
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        peer = self._peer(key)
        now = self.clock.monotonic_s()
        if msg.get_type() == "HEARTBEAT":
            if peer.last_heartbeat_s is not None and now - peer.last_heartbeat_s > self.heartbeat_timeout_s:
                self._event(f"peer {key[0]}/{key[1]}: heartbeat back after {now - peer.last_heartbeat_s:.1f} s",
                            logging.INFO)
            peer.last_heartbeat_s = now
            peer.mav_type, peer.autopilot = msg.type, msg.autopilot
        t_boot_ms = msg.__dict__.get("time_boot_ms")  # a pymavlink field: an instance attribute
        if t_boot_ms is not None:
            self._observe_boot(peer, t_boot_ms)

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
