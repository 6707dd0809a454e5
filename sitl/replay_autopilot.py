"""The stand-in autopilot of a replay (:class:`LogAutopilot`): one UDP socket that sends the log's
packets (their original bytes) to the process and answers what the process sends as the recorded
autopilot would: COMMAND_ACK to SET_MESSAGE_INTERVAL (the recorded rates are what they are),
REQUEST_MESSAGE and PARAM_REQUEST_READ from the log's own copies, TIMESYNC; gimbal commands through
:class:`sitl.fake_autopilot.GimbalManager` (ArduPilot 4.7's measured ACK results). Where the log
has its own gimbal (GIMBAL_DEVICE_ATTITUDE_STATUS), that recording is the truth of where the
camera looked: commands are answered, the recorded attitude is played unchanged. Where it has
none, the simulator's gimbal model is driven by the commands, against the log's vehicle yaw, and
reported at 20 Hz (GIMBAL_DEVICE_ATTITUDE_STATUS flags 44 / 60, NaN rates) and 5 Hz
(GIMBAL_MANAGER_STATUS), so the process's gimbal loop closes.

Two delivery barriers keep a replay deterministic on a loaded machine: :meth:`LogAutopilot.fence`
(a marker through the same loopback queue: what was sent is there) and :meth:`LogAutopilot.poll`
with the process's own link counters (what it sent has arrived). What the process sends is
recorded byte for byte (:class:`TlogRecord`, on the log's timeline). Driven by :func:`sitl.replay.run_replay`.
"""

from __future__ import annotations

import logging
import math
import os
import select
import socket
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from shared.mavlink.mavlink_decode import decode_param_id  # noqa: E402
from shared.process.log_once import log_once  # noqa: E402
from sitl import telemetry  # noqa: E402
from sitl.fake_autopilot import (  # noqa: E402
    GimbalManager,
    ReportedGimbal,
    _autopilot_version,
    command_params,
)
from sitl.gimbal import GimbalModel  # noqa: E402
from sitl.replay_log import ReplayItem, ReplayLog  # noqa: E402

log = logging.getLogger(__name__)

GIMBAL_STATUS_HZ = 20.0
GIMBAL_MANAGER_STATUS_HZ = 5.0
ANSWERED = frozenset({"COMMAND_LONG", "COMMAND_INT", "PARAM_REQUEST_READ", "TIMESYNC"})
"""What :meth:`LogAutopilot.poll` decodes to answer (the gimbal setpoints too when it simulates the gimbal)."""
SETPOINTS = frozenset({"GIMBAL_MANAGER_SET_ATTITUDE", "GIMBAL_MANAGER_SET_PITCHYAW"})
_MCRF4XX = getattr(mavlink, "mcrf4xx", None) if not getattr(mavlink, "MAVLINK_IGNORE_CRC", 0) else None


def frame_kind(data: bytes) -> str | None:
    """The message name of ``data`` when it is exactly one unsigned MAVLink 2 frame of a known id
    with a good CRC (CRC_EXTRA included): the name pymavlink's robust parser would give the
    message it decodes from it; None for anything else (pymavlink's parser then reads it)."""
    n = len(data)
    if _MCRF4XX is None or n < 12 or data[0] != 0xFD or data[2] or data[1] != n - 12:
        return None
    cls = mavlink.mavlink_map.get(data[7] | (data[8] << 8) | (data[9] << 16))
    if cls is None:
        return None
    if _MCRF4XX(bytes(data[1:n - 2]) + bytes((cls.crc_extra,)), 0xFFFF) != data[n - 2] | (data[n - 1] << 8):
        return None
    return cls.msgname


class TlogRecord(telemetry.TlogWriter):
    """``.tlog`` writer on the log's timeline: ``host_t0_us`` + replay time (its folder made)."""

    def __init__(self, path: str | Path, host_t0_us: int) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        super().__init__(self.path, host_t0_us)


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
        self._marker_addr = self._marker.getsockname()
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
                self._params.setdefault(decode_param_id(it.msg), it.msg)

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
        self.sock.sendto(b"fence", self._marker_addr)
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
            self._params_played[decode_param_id(item.msg)] = item.msg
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
        Returns the number of packets read. When that many are already here the socket is not read
        (the usual tick: the process sent nothing new; its counters count every datagram it sends)."""
        if expect_total is not None and self.received_packets >= expect_total:
            return 0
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
            parser = self.parser
            kind = frame_kind(data) if parser.buf_index >= len(parser.buf) else None
            if kind is not None and kind not in ANSWERED and not (self.sim_gimbal and kind in SETPOINTS):
                self.received[kind] += 1  # counted as pymavlink would name it; nothing to answer: not decoded
                if kind in SETPOINTS:
                    self._unsteered()
                continue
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
                self._unsteered()
        elif mtype == "PARAM_REQUEST_READ" and getattr(m, "target_system", 0) in (0, self.log.autopilot_sysid):
            self._param(m, addr)
        elif mtype == "TIMESYNC" and m.tc1 == 0:  # a request: ArduPilot answers tc1 = its time (ns), ts1 echoed
            fields = [int(round(self.t_boot_s * 1e9)), m.ts1]
            if "target_system" in mavlink.MAVLink_timesync_message.fieldnames:  # MAVLink's later extension
                fields += [m.get_srcSystem(), m.get_srcComponent()]
            self._send_new(mavlink.MAVLink_timesync_message(*fields), to=addr)

    def _unsteered(self) -> None:
        self._once("setpoints", "gimbal setpoints from the process are received but the log's own gimbal "
                                "attitude is played unchanged (a recording cannot be steered)")

    def _param(self, m, addr) -> None:
        """PARAM_REQUEST_READ by name: the log's recorded PARAM_VALUE of that parameter (the
        latest played, else the first in the log); ArduPilot sends nothing for a parameter it does
        not have, and neither does the replay."""
        pid = decode_param_id(m)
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
        answer = self.manager.command_from(m, p, self.t_s)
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
