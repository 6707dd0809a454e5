"""The log to replay (:func:`load_log`): a ``.tlog`` (:mod:`sitl.tlog_source`: the autopilot's
boot-time timeline, reboot segments joined) or an ArduPilot DataFlash ``.bin`` (:mod:`sitl.dataflash`:
ATT / GPS / POS / IMU as the MAVLink the autopilot would have streamed), sniffed by suffix or magic.

Only the autopilot's own messages are kept (its system id: every component); what other systems
sent in the recording (a recorded companion's commands, a GCS) is counted, not played. Damaged bytes
are skipped and counted, a file that ends mid-record ends the replay there, exact duplicates of a
recent packet and messages older (own ``time_boot_ms`` / ``time_usec``) than the previous one of the
same kind are dropped and counted. A file with no autopilot messages is refused with a clear
message (:class:`ReplayError`). Used by :mod:`sitl.replay`.
"""

from __future__ import annotations

import os
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from sitl import telemetry  # noqa: E402

DATAFLASH_MAGIC = b"\xa3\x95"
DUPLICATE_WINDOW = 128
"""A packet identical (bytes) to one of the last this many of its sender is a duplicate (the
sequence number wraps every 256 packets, so a longer memory would call honest repeats duplicates)."""


class ReplayError(Exception):
    """A replay that cannot start: bad log, missing process, bad arguments (clear message)."""



@dataclass
class ReplayItem:
    """One packet to play: ``t_s`` replay time (s from the start, boot-time paced, segments
    joined), the autopilot's ``t_boot_s`` and ``segment``, the decoded ``msg`` and its bytes."""

    t_s: float
    t_boot_s: float
    segment: int
    msg: object
    buf: bytes


@dataclass
class ReplayLog:
    path: Path
    kind: str  # "tlog" | "dataflash"
    autopilot_sysid: int
    items: list[ReplayItem] = field(default_factory=list)
    host_t0_us: int = telemetry.EPOCH_UNIX_US
    bad_data: int = 0
    reboots: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    truncated: bool = False
    other_sources: Counter = field(default_factory=Counter)
    counts: Counter = field(default_factory=Counter)
    segments: list[tuple[int, float, float, float]] = field(default_factory=list)  # seg, boot0, boot1, t0

    @property
    def span_s(self) -> float:
        return self.items[-1].t_s if self.items else 0.0

    @property
    def has_gimbal(self) -> bool:
        return self.counts["GIMBAL_DEVICE_ATTITUDE_STATUS"] > 0

    def replay_time_of_boot(self, t_boot_s: float) -> float | None:
        """Replay time of an autopilot boot time (first segment that covers it), None if none."""
        for _seg, b0, b1, t0 in self.segments:
            if b0 - 1e-6 <= t_boot_s <= b1 + 1e-6:
                return t0 + (t_boot_s - b0)
        return None

    def describe(self) -> str:
        parts = [f"{self.path.name}: {self.kind}, {len(self.items)} autopilot messages (sysid "
                 f"{self.autopilot_sysid}) over {self.span_s:.1f} s of boot time"]
        if self.reboots:
            parts.append(f"{self.reboots} autopilot reboot(s), segments joined")
        if self.bad_data:
            parts.append(f"{self.bad_data} unreadable record(s) skipped")
        if self.truncated:
            parts.append("the file ends in the middle of a record (truncated): replayed up to there")
        if self.duplicates:
            parts.append(f"{self.duplicates} duplicate packet(s) dropped")
        if self.out_of_order:
            parts.append(f"{self.out_of_order} out-of-order message(s) dropped")
        if self.other_sources:
            others = ", ".join(f"{s}/{c}: {n}" for (s, c), n in sorted(self.other_sources.items()))
            parts.append(f"not played (other systems in the recording): {others}")
        return "; ".join(parts)


def _own_time_s(msg) -> float | None:
    t = getattr(msg, "time_boot_ms", None)
    if t is not None:
        return t * 1e-3
    if msg.get_type() in ("HIGHRES_IMU", "SCALED_IMU", "RAW_IMU"):
        t = getattr(msg, "time_usec", None)
        return None if t is None else t * 1e-6
    return None


def _sniff_kind(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return "dataflash"
    if suffix == ".tlog":
        return "tlog"
    with open(path, "rb") as fh:
        head = fh.read(16)
    if head[:2] == DATAFLASH_MAGIC:
        return "dataflash"
    return "tlog"


def _pick_autopilot_sysid(msgs) -> int | None:
    """The system whose HEARTBEAT says it is an autopilot (not MAV_AUTOPILOT_INVALID, not a GCS)."""
    for m in msgs:
        if m.get_type() == "HEARTBEAT" and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID \
                and m.type != mavlink.MAV_TYPE_GCS:
            return m.get_srcSystem()
    return None


def load_log(path: str | Path, autopilot_sysid: int | None = None) -> ReplayLog:
    """Read ``path`` (.tlog or DataFlash .bin) into the packets to play. ``autopilot_sysid``
    None = the system whose HEARTBEAT says it is an autopilot. Raises :class:`ReplayError`."""
    p = Path(path)
    if not p.is_file():
        raise ReplayError(f"log not found: {p}")
    if p.stat().st_size == 0:
        raise ReplayError(f"{p}: empty file")
    kind = _sniff_kind(p)
    raw: list[tuple[float, int, object]] = []  # (t_boot_s, segment, msg)
    host_t0_us = None
    bad = reboots = 0
    truncated = False
    if kind == "dataflash":
        from sitl.dataflash import DataflashToMavlink

        try:
            conv = DataflashToMavlink(p, sysid=autopilot_sysid or 1)
            for t_us, m in conv:
                raw.append((t_us * 1e-6, 0, m))
                if host_t0_us is None and m.get_type() == "SYSTEM_TIME" and m.time_unix_usec > 0:
                    host_t0_us = int(m.time_unix_usec - t_us + (raw[0][0] * 1e6))
        except ValueError as exc:
            raise ReplayError(str(exc)) from exc
        autopilot_sysid = autopilot_sysid or 1
    else:
        from sitl.tlog_source import read_tlog_timeline

        sysid = autopilot_sysid
        if sysid is None:
            from sitl.tlog_source import _FastTlog

            probe = _FastTlog(p, "ardupilotmega")
            for _ in range(20000):  # up to the first autopilot HEARTBEAT
                m = probe.recv_msg()
                if m is None:
                    break
                if m.get_type() == "HEARTBEAT" and (sysid := _pick_autopilot_sysid([m])) is not None:
                    break
            probe.close()
            sysid = sysid or 1
        tl = read_tlog_timeline(p, autopilot_sysid=sysid)
        bad, reboots = tl.bad_data, tl.reboots
        if tl.messages:
            host_t0_us = int(round(tl.messages[0].t_host_s * 1e6))
        raw = [(m.t_boot_s, m.segment, m.msg) for m in tl.messages]
        autopilot_sysid = sysid
        truncated = tl.truncated
    out = ReplayLog(p, kind, autopilot_sysid, bad_data=bad, reboots=reboots, truncated=truncated)
    if host_t0_us is not None and host_t0_us > 0:
        out.host_t0_us = host_t0_us
    recent: dict[tuple[int, int], tuple[deque, Counter]] = {}
    last_own: dict[tuple[int, int, str], float] = {}
    seg, seg_boot0, offset, t_prev = None, 0.0, 0.0, 0.0
    for t_boot, segment, m in raw:
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src[0] != autopilot_sysid:
            out.other_sources[src] += 1
            continue
        buf = bytes(m.get_msgbuf())
        if src not in recent:
            recent[src] = (deque(), Counter())
        window, in_window = recent[src]
        if in_window[buf]:
            out.duplicates += 1
            continue
        window.append(buf)
        in_window[buf] += 1
        if len(window) > DUPLICATE_WINDOW:
            old = window.popleft()
            in_window[old] -= 1
            if not in_window[old]:
                del in_window[old]
        if segment != seg:  # first message, or the autopilot rebooted: a new segment follows on
            if seg is not None:
                offset = t_prev
            seg, seg_boot0 = segment, t_boot
            out.segments.append((segment, t_boot, t_boot, offset))
            last_own.clear()
        kind_key = (*src, m.get_type())
        own = _own_time_s(m)
        if own is not None:
            prev = last_own.get(kind_key)
            if prev is not None and own < prev:
                out.out_of_order += 1
                continue
            last_own[kind_key] = own
        t_s = offset + (t_boot - seg_boot0)
        t_s = max(t_s, t_prev)
        t_prev = t_s
        s0 = out.segments[-1]
        out.segments[-1] = (s0[0], s0[1], max(s0[2], t_boot), s0[3])
        out.items.append(ReplayItem(t_s, t_boot, segment, m, buf))
        out.counts[m.get_type()] += 1
    if not out.items:
        if raw:
            srcs = sorted({(m.get_srcSystem(), m.get_srcComponent()) for _, _, m in raw})
            raise ReplayError(f"{p}: {len(raw)} MAVLink messages but none from an autopilot with sysid "
                              f"{autopilot_sysid} (senders: {srcs}); pass --autopilot-sysid")
        raise ReplayError(f"{p}: no MAVLink messages found ({bad} unreadable record(s)): not a .tlog or "
                          "DataFlash .bin log?")
    return out
