"""Replay of a recorded autopilot stream into a real scenefix process, over real UDP.

``scenefix-sitl replay LOG --to companion|ground --record OUT.tlog [--frames DIR] [--speed X | --fast]``

- **The log** (:func:`load_log`): a ``.tlog`` (:mod:`sitl.tlog_source`: the autopilot's boot-time
  timeline, reboot segments joined) or an ArduPilot DataFlash ``.bin`` (:mod:`sitl.dataflash`:
  ATT / GPS / POS / IMU as the MAVLink the autopilot would have streamed). Only the autopilot's
  own messages are played (its system id: every component); what other systems sent in the
  recording (a recorded companion's commands, a GCS) is not. Damaged bytes are skipped and
  counted, a file that ends mid-record ends the replay there, exact duplicates of a recent packet
  and messages older (own ``time_boot_ms`` / ``time_usec``) than the previous one of the same kind
  are dropped and counted. A file with no autopilot messages is refused with a clear message.
- **The stand-in autopilot** (:class:`LogAutopilot`): one UDP socket that sends the log's packets
  (their original bytes) to the process and answers what the process sends as the recorded
  autopilot would: COMMAND_ACK to SET_MESSAGE_INTERVAL (the recorded rates are what they are),
  REQUEST_MESSAGE and PARAM_REQUEST_READ from the log's own copies, TIMESYNC; gimbal commands through
  :class:`sitl.fake_autopilot.GimbalManager` (ArduPilot 4.7's measured ACK results). Where the log
  has its own gimbal (GIMBAL_DEVICE_ATTITUDE_STATUS), that recording is the truth of where the
  camera looked: commands are answered, the recorded attitude is played unchanged. Where it has
  none, the simulator's gimbal model is driven by the commands, against the log's vehicle yaw, and
  reported at 20 Hz (GIMBAL_DEVICE_ATTITUDE_STATUS flags 44 / 60, NaN rates) and 5 Hz
  (GIMBAL_MANAGER_STATUS), so the process's gimbal loop closes.
- **The process** (:class:`ReplayTarget`, one small adapter per process): built on a
  :class:`shared.mavlink.link.SimClock`, stepped once per tick (``tick_s``, default 10 ms of boot time)
  after the tick's log messages were sent, so a replay is deterministic whatever the pacing:
  ``speed`` X paces ticks on the wall clock at X times real time, ``speed=None`` (``--fast``) as
  fast as possible. Two delivery barriers keep it so on a loaded machine: a marker through the
  same loopback queue before each step (what was sent is there), and the process's own link
  counters after it (what it sent has arrived). ``start_s`` / ``duration_s`` replay a part.
- **The record**: every packet the process sends, byte for byte, in a ``.tlog`` whose timestamps
  are the log's timeline: the log's first host timestamp plus the replay time (boot-time paced).

``companion`` never imports ``sitl``: the process only sees MAVLink on its socket.
"""

from __future__ import annotations

import bisect
import csv
import logging
import math
import os
import select
import socket
import struct
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from shared.process.log_once import log_once  # noqa: E402
from sitl import telemetry  # noqa: E402
from sitl.fake_autopilot import GimbalManager, ReportedGimbal, _autopilot_version, command_params  # noqa: E402
from sitl.gimbal import GimbalModel  # noqa: E402

log = logging.getLogger(__name__)

DATAFLASH_MAGIC = b"\xa3\x95"
DUPLICATE_WINDOW = 128
"""A packet identical (bytes) to one of the last this many of its sender is a duplicate (the
sequence number wraps every 256 packets, so a longer memory would call honest repeats duplicates)."""
GIMBAL_STATUS_HZ = 20.0
GIMBAL_MANAGER_STATUS_HZ = 5.0


class ReplayError(Exception):
    """A replay that cannot start: bad log, missing process, bad arguments (clear message)."""


class FramesMismatch(ReplayError):
    """The frames folder has no frame inside the log's time: the telemetry is replayed without it."""


# ---------------------------------------------------------------------------------------------
# the log
# ---------------------------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------------------------
# the stand-in autopilot
# ---------------------------------------------------------------------------------------------
class TlogRecord:
    """``.tlog`` writer on the log's timeline: ``host_t0_us`` + replay time."""

    def __init__(self, path: str | Path, host_t0_us: int) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self.host_t0_us = host_t0_us
        self.count = 0

    def write(self, t_s: float, packet: bytes) -> None:
        self._f.write(struct.pack(">Q", self.host_t0_us + int(round(t_s * 1e6))))
        self._f.write(packet)
        self.count += 1

    def close(self) -> None:
        self._f.close()


def _param_name(msg) -> str:
    pid = msg.param_id
    return (pid.decode("ascii", "replace") if isinstance(pid, bytes) else str(pid)).rstrip("\x00")


class _Attitude:
    def __init__(self, roll_rad: float, pitch_rad: float, yaw_rad: float) -> None:
        self.roll_rad, self.pitch_rad, self.yaw_rad = roll_rad, pitch_rad, yaw_rad


class LogAutopilot:
    """The recorded autopilot on a real UDP socket (see the module docstring).

    ``sim_gimbal``: None = simulate a gimbal only when the log has none; ``gimbal_report``: how
    the simulated gimbal reports (``stabilised`` | ``servo_joints``)."""

    def __init__(self, replay_log: ReplayLog, record: TlogRecord | None = None, sim_gimbal: bool | None = None,
                 gimbal_report: str = "stabilised", bind=("127.0.0.1", 0)) -> None:
        self.log = replay_log
        self.record = record
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        # delivery barrier: a marker sent after a tick's packets, through the same loopback queue
        self._marker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._marker.bind(("127.0.0.1", 0))
        self._marker.settimeout(1.0)
        self._unfenced = False
        self.received_packets = 0
        self.late = 0
        self.peers: list = []
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        sysid = replay_log.autopilot_sysid
        self.mav = telemetry.new_encoder(sysid, 1)
        self.sim_gimbal = (not replay_log.has_gimbal) if sim_gimbal is None else sim_gimbal
        self.manager = GimbalManager(GimbalModel(rate_timeout_s=None), gimbal_report)
        self.gimbal_report = gimbal_report
        self.received: Counter = Counter()
        self.answered: Counter = Counter()
        self.sent_log = 0
        self.pending: list[bytes] = []
        self.latest: dict[str, object] = {}  # the log's latest message of each kind (as played)
        self.t_s = 0.0
        self.t_boot_s = replay_log.items[0].t_boot_s if replay_log.items else 0.0
        self._boot_ref = (0.0, self.t_boot_s)  # (replay time, boot time) of the last played packet
        self._next_gimbal_s = 0.0
        self._next_manager_s = 0.0
        self._logged: set[str] = set()
        self._first_of = {}
        self._params: dict[str, object] = {}  # the log's PARAM_VALUEs by name (first of each)
        self._params_played: dict[str, object] = {}
        for it in replay_log.items:  # one-shot replies the log holds (sent once on request)
            self._first_of.setdefault(it.msg.get_type(), it.msg)
            if it.msg.get_type() == "PARAM_VALUE":
                self._params.setdefault(_param_name(it.msg), it.msg)

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def _once(self, key: str, text: str) -> None:
        log_once(log, self._logged, key, logging.INFO, "replay: %s", text)

    # --- output ------------------------------------------------------------------------------
    def _sendto_peers(self, buf: bytes) -> None:
        if not self.peers:
            self.pending.append(buf)
            return
        for peer in self.peers:
            try:
                self.sock.sendto(buf, peer)
            except OSError as exc:
                log.debug("replay: send to %s failed: %s", peer, exc)
        self._unfenced = True

    def _send_new(self, msg, to=None) -> None:
        buf = telemetry.encode(self.mav, msg)
        if to is not None:
            try:
                self.sock.sendto(buf, to)
            except OSError as exc:
                log.debug("replay: send to %s failed: %s", to, exc)
            self._unfenced = True
        else:
            self._sendto_peers(buf)

    def fence(self) -> None:
        """Return once what was sent so far is in the process's socket. Loopback UDP is normally
        delivered inside ``sendto``; under load the kernel may defer it (ksoftirqd), which would
        move a packet by a tick and break determinism. A marker sent from the same socket after
        them goes through the same queue: once it is here, they are there."""
        if not self._unfenced:
            return
        self._unfenced = False
        self.sock.sendto(b"fence", self._marker.getsockname())
        try:
            self._marker.recv(64)
        except TimeoutError:
            self.late += 1
            log.warning("replay: loopback delivery took > 1 s (a busy machine): determinism not guaranteed")

    def play(self, item: ReplayItem) -> None:
        """Send one log packet (its recorded bytes) to the process."""
        self.t_boot_s = item.t_boot_s
        self._boot_ref = (item.t_s, item.t_boot_s)
        self.latest[item.msg.get_type()] = item.msg
        if item.msg.get_type() == "PARAM_VALUE":
            self._params_played[_param_name(item.msg)] = item.msg
        self._sendto_peers(item.buf)
        self.sent_log += 1

    # --- simulated gimbal (logs without one) -----------------------------------------------------
    def step(self, t_s: float) -> None:
        """Advance to replay time ``t_s``: the simulated gimbal (if any) and its reports."""
        dt = t_s - self.t_s
        self.t_boot_s = self._boot_ref[1] + (t_s - self._boot_ref[0])
        self.t_s = t_s
        if not self.sim_gimbal or dt <= 0:
            return
        att = self.latest.get("ATTITUDE")
        yaw = float(att.yaw) if att is not None else 0.0
        yaw_rate = float(att.yawspeed) if att is not None else 0.0
        gp = self.latest.get("GLOBAL_POSITION_INT")
        if self.manager.roi is not None and gp is not None and not (gp.lat == 0 and gp.lon == 0):
            self.manager.steer_to_roi(gp.lat * 1e-7, gp.lon * 1e-7, gp.alt * 1e-3, (gp.alt - gp.relative_alt) * 1e-3)
        self.manager.gimbal.step(t_s, dt, yaw, yaw_rate)
        boot_ms = int(round(self.t_boot_s * 1000.0)) & 0xFFFFFFFF
        if t_s + 1e-9 >= self._next_gimbal_s:
            self._next_gimbal_s = max(self._next_gimbal_s + 1.0 / GIMBAL_STATUS_HZ, t_s)
            a = _Attitude(float(att.roll), float(att.pitch), yaw) if att is not None else _Attitude(0.0, 0.0, 0.0)
            q = [float(c) for c in ReportedGimbal(self.manager, a).quaternion()]
            nan = float("nan")
            self._send_new(mavlink.MAVLink_gimbal_device_attitude_status_message(
                0, 0, boot_ms, self.manager.device_flags, q, nan, nan, nan, 0, nan, nan, self.manager.device_id))
        if t_s + 1e-9 >= self._next_manager_s:
            self._next_manager_s = max(self._next_manager_s + 1.0 / GIMBAL_MANAGER_STATUS_HZ, t_s)
            pc, sc = self.manager.primary_control, self.manager.secondary_control
            self._send_new(mavlink.MAVLink_gimbal_manager_status_message(boot_ms, 12, self.manager.device_id, pc[0],
                                                                         pc[1], sc[0], sc[1]))

    # --- input -------------------------------------------------------------------------------
    def poll(self, expect_total: int | None = None) -> int:
        """Read what the process sent: record it, answer it. ``expect_total``: the number of
        packets the process says it has sent in all (its link counters): wait (up to 1 s) until
        that many arrived, so a deferred loopback delivery cannot move one to a later tick.
        Returns the number of packets read."""
        n = 0
        deadline = None
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                if expect_total is None or self.received_packets >= expect_total:
                    break
                now = time.monotonic()
                deadline = deadline or now + 1.0
                if now > deadline:
                    self.late += 1
                    log.warning("replay: %d packet(s) of the process not here after 1 s",
                                expect_total - self.received_packets)
                    break
                select.select([self.sock], [], [], 0.01)
                continue
            except OSError:
                break
            n += 1
            self.received_packets += 1
            if addr not in self.peers:
                self.peers.append(addr)
                if self.pending:
                    for buf in self.pending:
                        self.sock.sendto(buf, addr)
                    self.pending.clear()
            if self.record is not None:
                self.record.write(self.t_s, data)
            try:
                msgs = self.parser.parse_buffer(data) or []
            except mavlink.MAVError as exc:
                self.received["BAD_DATA"] += 1
                log.debug("replay: bad packet from the process: %s", exc)
                continue
            for m in msgs:
                self.received[m.get_type()] += 1
                self._answer(m, addr)
        return n

    def _ack(self, m, result: int, addr) -> None:
        self.answered[(m.command, result)] += 1
        self._send_new(mavlink.MAVLink_command_ack_message(m.command, result, 0, 0, m.get_srcSystem(),
                                                           m.get_srcComponent()), to=addr)

    def _answer(self, m, addr) -> None:
        mtype = m.get_type()
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            if getattr(m, "target_system", 0) not in (0, self.log.autopilot_sysid):
                return
            self._command(m, command_params(m), addr)
        elif mtype in ("GIMBAL_MANAGER_SET_ATTITUDE", "GIMBAL_MANAGER_SET_PITCHYAW"):
            if self.sim_gimbal:
                self.manager.message(m, self.t_s)
            else:
                self._once("setpoints", "gimbal setpoints from the process are received but the log's own gimbal "
                                        "attitude is played unchanged (a recording cannot be steered)")
        elif mtype == "PARAM_REQUEST_READ" and getattr(m, "target_system", 0) in (0, self.log.autopilot_sysid):
            self._param(m, addr)
        elif mtype == "TIMESYNC" and m.tc1 == 0:
            self._send_new(mavlink.MAVLink_timesync_message(int(round(self.t_boot_s * 1e9)), m.ts1,
                                                            m.get_srcSystem(), m.get_srcComponent()), to=addr)

    def _param(self, m, addr) -> None:
        """PARAM_REQUEST_READ by name: the log's recorded PARAM_VALUE of that parameter (the
        latest played, else the first in the log); ArduPilot sends nothing for a parameter it does
        not have, and neither does the replay."""
        pid = m.param_id.decode("ascii", "replace") if isinstance(m.param_id, bytes) else str(m.param_id)
        pid = pid.rstrip("\x00")
        msg = self._params_played.get(pid) or self._params.get(pid)
        if msg is None and self.sim_gimbal and pid in ("MNT1_TYPE", "MNT_TYPE"):
            # the simulated gimbal's mount type, as ArduPilot would report it: 1 = servo mount (its
            # reports are servo demands), 6 = a MAVLink Gimbal Protocol v2 device (it stabilises itself)
            self.answered[("PARAM_VALUE", pid)] += 1
            self._send_new(mavlink.MAVLink_param_value_message(
                pid.encode(), 1.0 if self.gimbal_report == "servo_joints" else 6.0, mavlink.MAV_PARAM_TYPE_INT8, 1, 0),
                to=addr)
            return
        if msg is None:
            self._once(f"param:{pid}", f"PARAM_REQUEST_READ {pid}: not in the log, not answered")
            return
        self.answered[("PARAM_VALUE", pid)] += 1
        try:
            self.sock.sendto(bytes(msg.get_msgbuf()), addr)
        except OSError:
            pass
        self._unfenced = True

    def _reply_from_log(self, name: str, addr) -> bool:
        msg = self.latest.get(name) or self._first_of.get(name)
        if msg is None:
            return False
        try:
            self.sock.sendto(bytes(msg.get_msgbuf()), addr)
        except OSError:
            pass
        return True

    def _command(self, m, p, addr) -> None:
        ACC, FAIL, UNSUP = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_FAILED, mavlink.MAV_RESULT_UNSUPPORTED
        cmd = m.command
        frame = m.frame if m.get_type() == "COMMAND_INT" else None
        answer = self.manager.command(cmd, p, (m.get_srcSystem(), m.get_srcComponent()), self.t_s, frame)
        if answer is not None:
            result, texts = answer
            self._ack(m, result, addr)
            for text in texts:
                self._send_new(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_ERROR, text.encode()[:50]),
                               to=addr)
            if not self.sim_gimbal:
                self._once("gimbal_cmd", "gimbal commands are answered as ArduPilot 4.7 does; the log's recorded "
                                         "gimbal attitude is the truth of where the camera looked")
            return
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            self._once("interval", "SET_MESSAGE_INTERVAL is acknowledged; a replay plays the log's recorded rates")
            self._ack(m, ACC if msg_id in mavlink.mavlink_map else UNSUP, addr)
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            cls = mavlink.mavlink_map.get(msg_id)
            name = cls.msgname if cls is not None else None
            if name is None:
                self._ack(m, UNSUP, addr)
            elif name == "GIMBAL_MANAGER_INFORMATION" and self.sim_gimbal:
                self._ack(m, ACC, addr)
                info = telemetry.VehicleTelemetry.gimbal_manager_information(
                    0.0, self.manager.gimbal.limits, self.manager.device_id)
                info.time_boot_ms = int(round(self.t_boot_s * 1000.0)) & 0xFFFFFFFF  # the log's clock
                self._send_new(info, to=addr)
            elif name == "AUTOPILOT_VERSION" and name not in self._first_of:
                self._ack(m, ACC, addr)
                self._send_new(_autopilot_version(), to=addr)
            elif name in self._first_of and self._first_of[name] is not None:
                self._ack(m, ACC, addr)
                self._reply_from_log(name, addr)
            else:
                self._ack(m, FAIL, addr)  # as ArduPilot for what it cannot send (e.g. a servo gimbal's 283)
        else:
            self._ack(m, UNSUP, addr)

    def close(self) -> None:
        self.sock.close()
        self._marker.close()


# ---------------------------------------------------------------------------------------------
# frames
# ---------------------------------------------------------------------------------------------
class FramesCamera:
    """A camera port that plays a frames folder (``index.csv`` with ``frame`` and ``time_usec`` =
    autopilot boot time, plus the images, as ``scenefix-sitl scenario`` writes ``frames/uav/``):
    each frame is delivered once the replay clock reaches its boot time."""

    def __init__(self, folder: str | Path, clock, replay_log: ReplayLog, image_glob: str = "uav_{frame:06d}.jpg"):
        d = Path(folder)
        for cand in (d, d / "frames" / "uav", d / "uav"):
            if (cand / "index.csv").is_file():
                d = cand
                break
        else:
            raise ReplayError(f"--frames {folder}: no index.csv there (nor in frames/uav/): not a frames folder")
        self.folder = d
        self.clock = clock
        self.frames: list[tuple[float, Path]] = []
        self.outside = self.missing = 0
        with open(d / "index.csv", newline="") as fh:
            reader = csv.DictReader(fh)
            cols = set(reader.fieldnames or ())
            if not {"frame", "time_usec"} <= cols:
                raise ReplayError(f"--frames {d}: index.csv needs columns frame, time_usec (has {sorted(cols)})")
            for row in reader:
                try:
                    k, t_boot = int(row["frame"]), int(row["time_usec"]) * 1e-6
                except (TypeError, ValueError):
                    self.missing += 1
                    continue
                img = d / image_glob.format(frame=k)
                if not img.is_file():
                    self.missing += 1
                    continue
                t = replay_log.replay_time_of_boot(t_boot)
                if t is None:
                    self.outside += 1
                    continue
                self.frames.append((t, img))
        self.frames.sort(key=lambda f: f[0])
        self._i = 0
        self.delivered = 0
        self.unreadable = 0
        if not self.frames:
            raise FramesMismatch(f"--frames {d}: none of its frames falls inside the log's boot time "
                                 f"({self.outside} outside, {self.missing} missing or unreadable rows): the folder "
                                 "does not match this log")
        if self.outside or self.missing:
            log.warning("replay: --frames %s: %d frame(s) outside the log's boot time, %d missing; %d will be played",
                        d, self.outside, self.missing, len(self.frames))

    def image_size(self) -> tuple[int, int] | None:
        import cv2

        img = cv2.imread(str(self.frames[0][1]))
        return None if img is None else (img.shape[1], img.shape[0])

    def read(self, timeout_s: float):
        from companion.ports import Frame

        now = self.clock.monotonic_s()
        if self._i >= len(self.frames) or self.frames[self._i][0] > now + 1e-9:
            return None
        # the latest frame due (a camera delivers the newest; older ones are skipped)
        while self._i + 1 < len(self.frames) and self.frames[self._i + 1][0] <= now + 1e-9:
            self._i += 1
        t, path = self.frames[self._i]
        self._i += 1
        import cv2

        img = cv2.imread(str(path))
        if img is None:
            self.unreadable += 1
            return None
        self.delivered += 1
        return Frame(t, img)

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------------------------------
# process adapters
# ---------------------------------------------------------------------------------------------
class ReplayTarget:
    """One process under replay: built on the stand-in's port and a SimClock; ``step()`` is one
    tick of the process; ``summary()`` says what it did (lines)."""

    name = "?"

    def step(self) -> None:
        raise NotImplementedError

    def packets_sent(self) -> int | None:
        """Datagrams the process has sent to the stand-in so far (None: unknown, no barrier)."""
        return None

    def summary(self) -> list[str]:
        return []

    def close(self) -> None:
        pass


def companion_gps_wiring(rlog: ReplayLog) -> list[str]:
    """Companion overrides matching the logged vehicle's GPS: a log without GPS2_RAW had its
    receiver as GPS1 (GPS_RAW_INT) and a recorded autopilot takes no GPS_INPUT from us, so the
    companion reads its own fix from GPS_RAW_INT and would feed external navigation (``vision``)
    instead; the start check refuses GPS_RAW_INT with ``gps_input`` (issue #20). A log with
    GPS2_RAW keeps the defaults."""
    if rlog.counts["GPS2_RAW"] > 0 or rlog.counts["GPS_RAW_INT"] == 0:
        return []
    log.info("replay: the log has GPS_RAW_INT and no GPS2_RAW: the companion reads its own fix from GPS_RAW_INT "
             "and would feed VISION_POSITION_ESTIMATE (output.mode = 'vision')")
    return ['fallback.own_fix_message="GPS_RAW_INT"', "streams.gps_raw_int_hz=5.0", 'output.mode="vision"']


class CompanionTarget(ReplayTarget):
    """The UAV companion (:class:`companion.app.CompanionApp`) on the stand-in's socket: its
    ``autopilot.connection`` becomes ``udpout:127.0.0.1:PORT``, the partner shares that link, the
    camera is the frames folder (or none)."""

    name = "companion"

    def __init__(self, port: int, clock, config_path=None, overrides=(), camera=None,
                 autopilot_sysid: int = 1) -> None:
        from companion.app import CompanionApp
        from companion.config import CompanionConfig
        from shared.process.config import load_config

        forced = [f'autopilot.connection="udpout:127.0.0.1:{port}"', 'partner.connection=""',
                  f"autopilot.target_system={autopilot_sysid}"]
        if camera is None:
            forced.append('camera.source="none"')
        else:
            forced.append('camera.source="external"')
            size = camera.image_size()
            if size is not None:
                forced += [f"camera.width_px={size[0]}", f"camera.height_px={size[1]}"]
        try:
            cfg = load_config(CompanionConfig, config_path, list(overrides) + forced)
        except (ValueError, OSError) as exc:
            raise ReplayError(f"companion config: {exc}") from exc
        if cfg.partner.sysid == autopilot_sysid:
            raise ReplayError(f"companion config: partner.sysid {cfg.partner.sysid} is the log's autopilot sysid")
        self.cfg = cfg
        self.app = CompanionApp(cfg, clock, camera)

    def step(self) -> None:
        self.app.step()

    def packets_sent(self) -> int | None:
        return sum(self.app.autopilot_link.sent.values())

    def summary(self) -> list[str]:
        app = self.app
        out = [f"companion: gimbal {app.gimbal.mode.value}, role {app.roles.role}, "
               f"link {'up' if app.link_task.link_up else 'down'}"]
        origin = app.solver.origin
        out.append("companion: local origin " + (f"{origin.lat_deg:.7f}, {origin.lon_deg:.7f}" if origin else
                                                 "not set (no position from the autopilot)"))
        out.append(f"companion: autopilot feed sent {app.feed.sent}, CAMERA_TRACKING_GEO_STATUS {app.loop.published}, "
                   f"CAMERA_FOV_STATUS {app.fov.sent if app.fov else 0}"
                   + (f" ({app.fov.no_ground} without ground intersection)" if app.fov and app.fov.no_ground else ""))
        if app.fov is not None and app.fov.skipped:
            out.append("companion: CAMERA_FOV_STATUS not sent: " + ", ".join(
                f"{k} x{v}" for k, v in sorted(app.fov.skipped.items())))
        if app.inputs.rejected:
            out.append("companion: inputs refused: " + ", ".join(f"{k} x{v}" for k, v in
                                                                 sorted(app.inputs.rejected.items())))
        return out

    def close(self) -> None:
        self.app.close()


class NoCamera:
    """A camera port that never delivers a frame (a telemetry-only replay of the ground process)."""

    connected = True

    def read(self, timeout_s: float):
        return None

    def close(self) -> None:
        pass


class GroundTarget(ReplayTarget):
    """The ground process (:class:`ground.app.GroundApp`, same ``step()`` / SimClock pattern) on the
    stand-in's socket: ``autopilot.connection`` = ``udpout:127.0.0.1:PORT``, our and the autopilot's
    system id = the log's autopilot, no UAV link, and no camera (a rover log has none: the process
    must run, find no scene fix and send nothing it is not sure of). ``--frames`` is refused for
    now: ground frames carry the D435i's IMU, which a MAVLink log does not."""

    name = "ground"

    def __init__(self, port: int, clock, config_path=None, overrides=(), camera=None,
                 autopilot_sysid: int = 1) -> None:
        app_file = Path(__file__).resolve().parents[1] / "ground" / "app.py"
        if not app_file.is_file():
            raise ReplayError("--to ground: not yet: the ground process (ground/app.py, GroundApp) is not written "
                              "yet; replay into the companion with --to companion")
        if camera is not None:
            raise ReplayError("--to ground with --frames: not supported yet (ground frames need the D435i IMU, "
                              "which a MAVLink log does not hold)")
        try:
            from ground.app import GroundApp
            from ground.config import GroundConfig
        except ImportError as exc:
            raise ReplayError(f"--to ground: the ground process cannot be imported: {exc}") from exc
        from shared.process.config import load_config

        uav = 2 if autopilot_sysid != 2 else 3  # a UAV sysid that is not ours (there is no UAV link anyway)
        forced = [f'autopilot.connection="udpout:127.0.0.1:{port}"', f"autopilot.target_system={autopilot_sysid}",
                  f"autopilot.source_system={autopilot_sysid}", 'partner.connection=""', 'camera.source="external"',
                  f"partner.uav_sysid={uav}"]
        try:
            cfg = load_config(GroundConfig, config_path, list(overrides) + forced)
        except (ValueError, OSError) as exc:
            raise ReplayError(f"ground config: {exc}") from exc
        self.cfg = cfg
        self.app = GroundApp(cfg, clock, camera=NoCamera())

    def step(self) -> None:
        self.app.step()

    def packets_sent(self) -> int | None:
        sent = getattr(self.app.autopilot_link, "sent", None)
        return None if sent is None else sum(sent.values())

    def summary(self) -> list[str]:
        app = self.app
        c = app.estimator.counts
        out = [f"ground: scene fixes {c.get('scene_accepted', 0)} (refused {c.get('scene_rejected', 0)}), "
               f"UAV fixes {c.get('uav_accepted', 0)}, frames {app.counts.get('frames', 0)}, "
               f"estimates published {app.published_count}"]
        if not app.published:
            out.append("ground: no scene fixes and no UAV fixes: nothing sent to the autopilot but HEARTBEAT")
        return out

    def close(self) -> None:
        self.app.close()


TARGETS: dict[str, type[ReplayTarget]] = {"companion": CompanionTarget, "ground": GroundTarget}


# ---------------------------------------------------------------------------------------------
# the run
# ---------------------------------------------------------------------------------------------
@dataclass
class ReplaySummary:
    log: ReplayLog
    target: str
    ticks: int
    replay_span_s: float
    wall_s: float
    load_s: float
    played: int
    recorded: int
    process_sent: Counter
    answered: Counter
    target_lines: list[str]
    frames_delivered: int = 0
    process: ReplayTarget | None = None
    """The (closed) process adapter, for inspection by tests (e.g. ``process.app.inputs``)."""
    stand_in: LogAutopilot | None = None
    warnings: list[str] = field(default_factory=list)
    cpu_s: float = 0.0
    """CPU time of the replay loop's thread (the process's steps run in it): robust to other load."""

    @property
    def x_real_time(self) -> float:
        return self.replay_span_s / self.wall_s if self.wall_s > 0 else math.inf

    @property
    def messages_per_s(self) -> float:
        return self.played / self.wall_s if self.wall_s > 0 else math.inf

    def format(self) -> str:
        lines = [self.log.describe(),
                 f"replayed {self.played} messages into the {self.target} in {self.wall_s:.2f} s "
                 f"({self.messages_per_s:,.0f} messages/s, {self.x_real_time:.1f}x real time; loading "
                 f"{self.load_s:.2f} s)",
                 f"recorded {self.recorded} packets from the {self.target}: " + ", ".join(
                     f"{k} {v}" for k, v in sorted(self.process_sent.items()))]
        if self.frames_delivered:
            lines.append(f"frames delivered: {self.frames_delivered}")
        return "\n".join(lines + self.target_lines + [f"warning: {w}" for w in self.warnings])


def run_replay(log_path, target: str | type[ReplayTarget] = "companion", record_path=None, speed: float | None = None,
               frames=None, config_path=None, overrides=(), tick_s: float = 0.01, tail_s: float = 1.0,
               autopilot_sysid: int | None = None, sim_gimbal: bool | None = None, gimbal_report: str = "stabilised",
               replay_log: ReplayLog | None = None, progress: Callable[[float], None] | None = None,
               start_s: float = 0.0, duration_s: float | None = None) -> ReplaySummary:
    """Replay ``log_path`` into ``target`` (see the module docstring). ``speed`` None = as fast as
    possible; ``start_s`` / ``duration_s``: only that part of the replay timeline (s from the log's
    start). Raises :class:`ReplayError` for what cannot be replayed at all."""
    from shared.mavlink.link import SimClock

    if isinstance(target, str):
        if target not in TARGETS:
            raise ReplayError(f"unknown target {target!r} (one of {', '.join(TARGETS)})")
        target_cls = TARGETS[target]
    else:
        target_cls = target
    if speed is not None and not (speed > 0 and math.isfinite(speed)):
        raise ReplayError(f"speed must be > 0, got {speed}")
    if not tick_s > 0:
        raise ReplayError(f"tick_s must be > 0, got {tick_s}")
    t0 = time.perf_counter()
    rlog = replay_log or load_log(log_path, autopilot_sysid)
    load_s = time.perf_counter() - t0
    log.info("replay: %s", rlog.describe())
    clock = SimClock()
    warnings: list[str] = []
    camera = None
    if frames is not None:
        try:
            camera = FramesCamera(frames, clock, rlog)
        except FramesMismatch as exc:
            log.warning("replay: %s; replaying the telemetry without frames", exc)
            warnings.append(f"{exc}; replayed without frames")
    record = TlogRecord(record_path, rlog.host_t0_us) if record_path is not None else None
    stand_in = LogAutopilot(rlog, record, sim_gimbal, gimbal_report)
    proc = None
    try:
        if issubclass(target_cls, CompanionTarget) and config_path is None:
            overrides = [*companion_gps_wiring(rlog), *overrides]
        proc = target_cls(stand_in.port, clock, config_path, overrides, camera, rlog.autopilot_sysid)
        items, n = rlog.items, len(rlog.items)
        if start_s < 0 or (duration_s is not None and not duration_s > 0):
            raise ReplayError(f"bad window: start_s {start_s}, duration_s {duration_s}")
        last_s = rlog.span_s if duration_s is None else min(rlog.span_s, start_s + duration_s)
        if start_s > rlog.span_s:
            raise ReplayError(f"start_s {start_s} s is after the log's end ({rlog.span_s:.1f} s)")
        end_s = last_s + tail_s
        i = bisect.bisect_left([it.t_s for it in items], start_s - 1e-9)
        n = bisect.bisect_right([it.t_s for it in items], last_s + 1e-9)
        k0 = int(math.floor(start_s / tick_s))
        k = k0
        wall0, cpu0 = time.perf_counter(), time.thread_time()
        proc.step()  # the process's first packets tell the stand-in where it is
        stand_in.poll(proc.packets_sent())
        next_progress = start_s
        played_to = start_s
        while True:
            t = round(k * tick_s, 9)
            if t > end_s + 1e-9:
                break
            played_to = t
            while i < n and items[i].t_s <= t + 1e-9:
                stand_in.play(items[i])
                i += 1
            stand_in.step(t)
            stand_in.fence()
            clock.set(max(t, clock.monotonic_s()))
            proc.step()
            stand_in.poll(proc.packets_sent())
            k += 1
            if speed is not None:
                lag = wall0 + (t - k0 * tick_s) / speed - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
            if progress is not None and t >= next_progress:
                progress((t - start_s) / max(end_s - start_s, 1e-9))
                next_progress = t + (end_s - start_s) / 100.0
        wall_s, cpu_s = time.perf_counter() - wall0, time.thread_time() - cpu0
        lines = proc.summary()
    finally:
        if proc is not None:
            proc.close()
        stand_in.close()
        if record is not None:
            record.close()
    if stand_in.late:
        warnings.append(f"{stand_in.late} loopback deliveries took > 1 s (a busy machine): this run may not be "
                        "byte-identical to another")
    sent = Counter({k: v for k, v in stand_in.received.items()})
    return ReplaySummary(rlog, target_cls.name, k - k0, max(min(played_to, last_s) - start_s, 0.0), wall_s, load_s,
                         stand_in.sent_log, record.count if record else sum(sent.values()), sent, stand_in.answered,
                         lines, camera.delivered if camera else 0, proc, stand_in, warnings, cpu_s)
