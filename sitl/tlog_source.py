"""A recorded ``.tlog`` as a timeline on the autopilot's own clock, for replay.

The host timestamps of a tlog say when the *recorder* saw each packet; a sped-up SITL run or a
slow link makes them useless for pacing (the public boat autotest log spans 12 s of host time for
302 s of boot time). So each message gets the autopilot's boot time: its own ``time_boot_ms``
when it has one, otherwise (HEARTBEAT, the companion's commands, ...) the boot time of the last
autopilot message before it in the file. Boot time going back by more than a second starts a new
segment (an autopilot reboot). Corrupt bytes are counted and skipped; a file that ends mid-packet
ends the timeline cleanly.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

REBOOT_BACKSTEP_S = 1.0


@dataclass(frozen=True)
class TimedMessage:
    """One recorded message: ``t_boot_s`` on the autopilot's timeline (non-decreasing within a
    segment), ``t_host_s`` as recorded, ``segment`` (0, then +1 per autopilot reboot)."""

    t_boot_s: float
    t_host_s: float
    segment: int
    msg: object


@dataclass
class Timeline:
    messages: list[TimedMessage] = field(default_factory=list)
    bad_data: int = 0
    reboots: int = 0
    truncated: bool = False
    """The file ends in the middle of a record."""

    @property
    def boot_span_s(self) -> float:
        """Seconds of autopilot time covered (segments added up)."""
        total = 0.0
        for seg in range(self.reboots + 1):
            ts = [m.t_boot_s for m in self.messages if m.segment == seg]
            if ts:
                total += ts[-1] - ts[0]
        return total

    @property
    def host_span_s(self) -> float:
        if not self.messages:
            return 0.0
        return self.messages[-1].t_host_s - self.messages[0].t_host_s

    def schedule_s(self, speed: float = 1.0) -> list[float]:
        """Send times (s from the start) that reproduce the autopilot's timeline at ``speed``;
        segments follow each other with no gap."""
        if speed <= 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        out, offset, seg, seg_start = [], 0.0, None, 0.0
        for m in self.messages:
            if m.segment != seg:
                if seg is not None:
                    offset = out[-1] if out else 0.0
                seg, seg_start = m.segment, m.t_boot_s
            out.append(offset + (m.t_boot_s - seg_start) / speed)
        return out


class _FastTlog:
    """A tlog (8-byte time + one MAVLink 1/2 packet, back to back) decoded record by record
    without pymavlink's byte-by-byte parser (2-3x faster). Damaged bytes: the reader counts one
    bad record (``bad_data``) and resynchronises on the next start byte whose packet passes its
    CRC and is followed by another record's start byte, taking the 8 bytes before it as its time.
    A last record cut short ends the file."""

    def __init__(self, path: Path, dialect: str) -> None:
        mod = mavutil.mavlink if dialect == "ardupilotmega" else __import__(
            f"pymavlink.dialects.v20.{dialect}", fromlist=["MAVLink"])
        self.mav = mod.MAVLink(None)
        self.error = mod.MAVError
        self.data = path.read_bytes()
        self.i = 0
        self.bad_data = 0
        self.truncated = False

    def _packet_at(self, j: int):
        """(msg, packet size) of a packet starting at ``j``, None if none decodes there; raises
        EOFError when it would run past the end."""
        data, n = self.data, len(self.data)
        if j + 2 > n:
            raise EOFError
        magic, length = data[j], data[j + 1]
        if magic == 0xFD:
            size = 12 + length + (13 if j + 2 < n and data[j + 2] & 1 else 0)
        elif magic == 0xFE:
            size = 8 + length
        else:
            return None
        if j + size > n:
            raise EOFError
        try:
            return self.mav.decode(bytearray(data[j:j + size])), size
        except (self.error, struct.error, KeyError, ValueError, IndexError, TypeError, AttributeError):
            return None

    def recv_msg(self):
        data, n = self.data, len(self.data)
        i = self.i
        if i + 10 > n:
            self.truncated = i < n
            return None
        try:
            got = self._packet_at(i + 8)
        except EOFError:
            self.truncated = True
            return None
        if got is None:  # damaged: find the next packet that decodes
            self.bad_data += 1
            j = i + 9
            got = None
            while j < n:
                j_fd, j_fe = data.find(b"\xfd", j), data.find(b"\xfe", j)
                cands = [c for c in (j_fd, j_fe) if c >= 0]
                if not cands:
                    break
                j = min(cands)
                try:
                    got = self._packet_at(j)
                except EOFError:
                    got = None
                nxt = j + (got[1] if got is not None else 0) + 8  # where the next record's packet starts
                if got is not None and j - 8 >= i and (nxt >= n or data[nxt] in (0xFD, 0xFE)):
                    i = j - 8
                    break
                got = None
                j += 1
            if got is None:
                self.i = n
                return None
        msg, size = got
        msg._timestamp = struct.unpack_from(">Q", data, i)[0] * 1e-6
        self.i = i + 8 + size
        return msg

    def close(self) -> None:
        self.data = b""


def read_tlog_timeline(path: str | Path, autopilot_sysid: int = 1, dialect: str = "ardupilotmega") -> Timeline:
    """Read ``path`` into a :class:`Timeline` keyed on ``autopilot_sysid``'s boot time."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"tlog not found: {p}")
    reader = _FastTlog(p, dialect)
    tl = _read_timeline(reader, autopilot_sysid)
    tl.bad_data += reader.bad_data
    tl.truncated = reader.truncated
    return tl


def _read_timeline(log, autopilot_sysid: int) -> Timeline:
    tl = Timeline()
    pending: list = []  # messages before the first autopilot time
    boot_now: float | None = None
    last_raw: float | None = None
    segment = 0
    while True:
        try:
            msg = log.recv_msg()
        except (OSError, ValueError, IndexError, TypeError):
            tl.bad_data += 1
            continue
        if msg is None:
            break
        if msg.get_type() == "BAD_DATA":
            tl.bad_data += 1
            continue
        t_boot_ms = getattr(msg, "time_boot_ms", None)
        if msg.get_srcSystem() == autopilot_sysid and t_boot_ms is not None:
            raw = t_boot_ms * 1e-3
            if last_raw is not None and raw < last_raw - REBOOT_BACKSTEP_S:
                segment += 1
                tl.reboots += 1
                boot_now = raw
            else:
                boot_now = raw if boot_now is None else max(boot_now, raw)
            last_raw = raw
            for m in pending:
                tl.messages.append(TimedMessage(boot_now, m._timestamp, segment, m))
            pending.clear()
        if boot_now is None:
            pending.append(msg)
            continue
        tl.messages.append(TimedMessage(boot_now, float(msg._timestamp), segment, msg))
    log.close()
    return tl
