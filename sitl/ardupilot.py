"""The real ArduPilot firmware in the loop: ArduRover 4.7 SITL fed by the real ground process.

``scenefix-sitl ardupilot --out RUN`` (see :func:`run_ardupilot`): the ground vehicle of a
``scenefix-sitl scenario`` on the real ArduRover binary (``../shared/tools/ardupilot-sitl/bin``, or
``--ardupilot-bin DIR`` / ``$SCENEFIX_ARDUPILOT_BIN``), *truth-driven*:

- SITL runs with ``--model JSON:127.0.0.1`` and ``--home`` at the scenario's origin: its physics is
  :class:`TruthPhysics`, which replays the scenario's ground trajectory (position, velocity,
  heading, body rates, specific force) in lock-step (SITL waits for each reply), so the firmware's
  IMU, compass and baro agree with the frames the ground process sees. Deterministic up to the
  firmware's own noise, and as fast as the ground process allows.
- The ground process (:class:`ground.app.GroundApp`, the same code as on the vehicle) talks to the
  firmware over TCP to SITL's serial 1, exactly as over the rover's telemetry port: GPS_INPUT in,
  HEARTBEAT both ways. Its camera is the scenario's D435i (frames, depth, IMU) on a simulated clock
  that is the firmware's physics clock (scenario time ``t`` = physics time).
- A monitor (serial 0, as a ground station) records what the firmware says about itself:
  EKF_STATUS_REPORT (acceptance: flags bit 16 POS_HORIZ_ABS set and bit 128 CONST_POS_MODE clear),
  GLOBAL_POSITION_INT (the autopilot's own position), GPS_RAW_INT, STATUSTEXT.

The run folder is a ``scenefix-sitl evaluate`` folder (:mod:`sitl.evaluate`) plus an ``ardupilot``
section in ``run.json``: ``ground_autopilot.tlog`` (what the ground process sent to the firmware),
``ground_ardupilot.tlog`` (what the firmware reported), ``ground_sitl.log`` (its console).

Also here: :func:`run_gps_input_probe` (the firmware standing still, fed a hand-made GPS_INPUT stream by
phases: the rules in :mod:`sitl.firmware_rules` were measured with it) and what both harnesses share
(:class:`ArduPilotSitl`, :class:`JsonPhysics`, :func:`connect_tcp`, :func:`close_run`, :func:`plot_run`);
the companion on ArduCopter, firmware-flown, is :mod:`sitl.ardupilot_copter` (``--vehicle copter``).

Each SITL instance gets its own temporary working directory and a free instance number (ports
5760 + 10 I ..., reserved by a lock file while it runs: :func:`reserve_instance`); :class:`ArduPilotSitl`
always ends its process group (context manager, atexit, and PR_SET_PDEATHSIG so that a killed test run
leaves no orphan).
"""

from __future__ import annotations

import atexit
import ctypes
import fcntl
import json
import logging
import math
import os
import shutil
import signal
import socket
import struct
import subprocess
import tempfile
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from shared.geometry.units import GRAVITY_MPS2  # noqa: E402
from shared.mavlink.link import MavLink  # noqa: E402

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_BIN = REPO_ROOT.parent / "shared" / "tools" / "ardupilot-sitl" / "bin"
ENV_BIN = "SCENEFIX_ARDUPILOT_BIN"
ROVER_SYSID = 2
MONITOR_SYSID = 255
EKF_POS_HORIZ_ABS = 16
EKF_CONST_POS_MODE = 128
FEED_PARAMS = {"GPS1_DELAY_MS": 1}
"""The README's wiring beyond ``params/gps-input.parm``, in every harness: scenefix stamps each GPS_INPUT
for the moment it sends it (its filters carry the estimate there), so the feed's delay is ~0; at the
default 0 ArduPilot takes a MAVLink GPS to be 0.2 s old and projects it 0.2 s forward. Measured
(2026-12-21): the truth-driven ArduCopter's own position 1.37-1.58 m median off the truth at the default,
0.51-0.59 m with 1 (leading the truth by 0.23-0.25 s before, 0.03 s behind after); the firmware-flown copter's
GUIDED leg 1.26 -> 0.59 m median; the firmware-flown rover's lead over our fix along the track +0.38 m ->
-0.01 m (one drive each; +0.29-0.46 m in seven earlier drives at the default, README.md)."""
ROVER_PARAMS = {
    **FEED_PARAMS,
    "SYSID_THISMAV": ROVER_SYSID,  # the ground config's autopilot.target_system
    "SIM_RATE_HZ": 200,  # physics steps/s (default 1200; the rover loop runs at 50 Hz): fewer lock-step round trips
    "SR0_POSITION": 10, "SR0_EXTRA3": 5, "SR0_RAW_SENS": 5, "SR0_EXTENDED_STATUS": 2,  # to the monitor
}


def ekf_accepts(flags: int) -> bool:
    """EKF3 uses an absolute horizontal position (our GPS): POS_HORIZ_ABS set, CONST_POS_MODE clear."""
    return bool(flags & EKF_POS_HORIZ_ABS) and not flags & EKF_CONST_POS_MODE


def find_ardupilot_bin(path: str | os.PathLike | None = None) -> Path | None:
    """The SITL binaries folder: ``path``, else ``$SCENEFIX_ARDUPILOT_BIN``, else
    ``../shared/tools/ardupilot-sitl/bin`` beside the repository; None when it has no ``ardurover``."""
    for cand in (path, os.environ.get(ENV_BIN), DEFAULT_BIN):
        if cand:
            p = Path(cand)
            if (p / "ardurover").is_file() and os.access(p / "ardurover", os.X_OK):
                return p
            if path is not None and cand == path:
                return None
    return None


def _port_free(port: int, kind=socket.SOCK_STREAM) -> bool:
    s = socket.socket(socket.AF_INET, kind)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def _ports_free(i: int) -> bool:
    tcp = [5760 + 10 * i + k for k in (0, 2, 3)]
    udp = [9002 + 10 * i, 9003 + 10 * i]
    return all(_port_free(p) for p in tcp) and all(_port_free(p, socket.SOCK_DGRAM) for p in udp)


def reserve_instance(first: int = 0, last: int = 40) -> tuple[int, int]:
    """(instance, lock fd): a SITL instance number whose ports (TCP 5760-5763 + 10 I, UDP 9002/9003 + 10 I)
    are free, held by an exclusive lock on ``$TMPDIR/scenefix-sitl-I<n>.lock`` until the fd is closed.
    Without it two harnesses started at once (two test workers, two ``scenefix-sitl ardupilot`` runs)
    both find the same ports free before either SITL binds them. A lock file another user owns counts
    as taken."""
    for i in range(first, last):
        try:
            fd = os.open(Path(tempfile.gettempdir()) / f"scenefix-sitl-I{i}.lock", os.O_CREAT | os.O_RDWR, 0o666)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        if _ports_free(i):
            return i, fd
        os.close(fd)
    raise RuntimeError(f"no free SITL instance among {first}..{last - 1}")


_LIVE: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_all() -> None:  # pragma: no cover - the safety net
    for s in list(_LIVE):
        s.close()


def _die_with_parent() -> None:  # runs in the child before exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


class ArduPilotSitl:
    """One SITL process: ``binary`` (``ardurover`` / ``arducopter``) in its own temporary working
    directory, ``home`` = (lat, lon, alt AMSL m, heading deg), ``defaults`` parameter files plus
    ``params`` (written to ``extra.parm``), ``model`` (``rover``, ``JSON:127.0.0.1`` ...).
    :meth:`close` ends the process group (SIGTERM, then SIGKILL) and removes the directory after
    copying the console log to ``keep_log``."""

    def __init__(self, binary: str | os.PathLike, home: tuple, defaults=(), params: dict | None = None,
                 model: str = "rover", speedup: float = 1.0, instance: int | None = None,
                 keep_log: str | os.PathLike | None = None, start_time_unix_s: float | None = None) -> None:
        self.binary = Path(binary)
        self.start_time_unix_s = start_time_unix_s
        """SITL's ``--start-time``: the UTC of its boot (its RTC, SYSTEM_TIME and the simulated GPS time
        then run on the simulation's clock from there); None: the host's wall clock at launch."""
        if not self.binary.is_file():
            raise FileNotFoundError(f"{self.binary}: no SITL binary")
        self.home = tuple(float(v) for v in home)
        self.defaults = [Path(d) for d in defaults]
        self.params = dict(params or {})
        self.model = model
        self.speedup = float(speedup)
        self._lock_fd: int | None = None
        if instance is None:
            self.instance, self._lock_fd = reserve_instance()
        else:
            self.instance = int(instance)
        self.keep_log = Path(keep_log) if keep_log else None
        self.workdir: Path | None = None
        self.proc: subprocess.Popen | None = None
        self._log_fh = None

    def port(self, serial: int) -> int:
        """TCP port of SITL serial ``serial`` (0, 1, 2)."""
        return 5760 + 10 * self.instance + {0: 0, 1: 2, 2: 3}[serial]

    @property
    def json_port(self) -> int:
        return 9002 + 10 * self.instance

    def start(self) -> ArduPilotSitl:
        self.workdir = Path(tempfile.mkdtemp(prefix=f"scenefix-sitl-{self.binary.name}-I{self.instance}-"))
        extra = self.workdir / "extra.parm"
        extra.write_text("".join(f"{k} {v}\n" for k, v in self.params.items()))
        lat, lon, alt, hdg = self.home
        cmd = [str(self.binary), "--model", self.model, "--speedup", f"{self.speedup:g}", "-w",
               f"-I{self.instance}", "--home", f"{lat:.9f},{lon:.9f},{alt:.3f},{hdg:.1f}",
               "--defaults", ",".join([*(str(d) for d in self.defaults), str(extra)])]
        if self.start_time_unix_s is not None:
            cmd += ["--start-time", f"{self.start_time_unix_s:.0f}"]
        self._log_fh = open(self.workdir / "sitl.log", "wb")  # noqa: SIM115 - closed in close()
        log.info("SITL: %s (in %s)", " ".join(cmd), self.workdir)
        self.proc = subprocess.Popen(cmd, cwd=self.workdir, stdout=self._log_fh, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=_die_with_parent)
        _LIVE.add(self)
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def console(self) -> str:
        """SITL's console output so far."""
        try:
            return (self.workdir / "sitl.log").read_text(errors="replace") if self.workdir else ""
        except OSError:
            return ""

    def close(self) -> None:
        proc, self.proc = self.proc, None
        if proc is not None:
            if proc.poll() is None:
                for sig, wait_s in ((signal.SIGTERM, 1.0), (signal.SIGKILL, 5.0)):  # SITL may ignore SIGTERM
                    try:
                        os.killpg(proc.pid, sig)
                    except ProcessLookupError:
                        break
                    try:
                        proc.wait(timeout=wait_s)
                        break
                    except subprocess.TimeoutExpired:
                        continue
            proc.wait(timeout=5.0)
        if self._log_fh is not None:
            self._log_fh.close()
            self._log_fh = None
        if self.workdir is not None:
            if self.keep_log is not None and (self.workdir / "sitl.log").is_file():
                self.keep_log.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(self.workdir / "sitl.log", self.keep_log)
            shutil.rmtree(self.workdir, ignore_errors=True)
            self.workdir = None
        if self._lock_fd is not None:  # the instance number is free for the next harness
            os.close(self._lock_fd)
            self._lock_fd = None
        _LIVE.discard(self)

    def __enter__(self) -> ArduPilotSitl:
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.close()


class JsonPhysics:
    """SITL's JSON physics backend (``--model JSON:127.0.0.1``, lock-step: SITL sends its servo
    outputs on UDP ``port`` and waits for the state): :meth:`step` answers one servo packet with
    :meth:`state` at the new physics time. ``t0_ground_s``: the physics time at which ``state``'s
    time 0 starts (the firmware's boot before it)."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.port = port
        self.frame_count: int | None = None
        self.frame_rate_hz: float = 0.0
        self.t_s = 0.0
        self.steps = 0
        self.t0_ground_s = 0.0
        self.pwm: tuple[int, ...] = ()
        """The last servo outputs SITL sent (PWM µs, 16 or 32 channels)."""

    def state(self, t_s: float) -> dict:
        raise NotImplementedError

    def step(self, timeout_s: float = 10.0) -> float:
        """Wait for SITL's servo packet, advance one physics step when it is a new frame, reply
        with the state at the new time; returns the physics time (s). A SITL restart (frame count
        going back) restarts the clock. SITL's parser wants the reply compact (no spaces)."""
        self.sock.settimeout(timeout_s)
        while True:
            try:
                data, addr = self.sock.recvfrom(256)
            except TimeoutError:
                raise TimeoutError(f"SITL sent no servo packet for {timeout_s:.0f} s") from None
            if len(data) < 8:
                continue
            magic, rate, count = struct.unpack("<HHI", data[:8])
            if magic not in (18458, 29569) or rate <= 0:
                continue
            n = 16 if magic == 18458 else 32
            if len(data) >= 8 + 2 * n:
                self.pwm = struct.unpack(f"<{n}H", data[8:8 + 2 * n])
            break
        if self.frame_count is None or count < self.frame_count:
            self.t_s = 0.0
        elif count > self.frame_count:
            self.t_s += (count - self.frame_count) / rate
            self.steps += 1
        self.frame_count, self.frame_rate_hz = count, float(rate)
        st = self.state(self.t_s - self.t0_ground_s)
        st["timestamp"] = round(self.t_s, 9)
        pkt = json.dumps(st, separators=(",", ":"))
        self.sock.sendto(("\n" + pkt + "\n").encode(), addr)
        return self.t_s

    def close(self) -> None:
        self.sock.close()


class StillPhysics(JsonPhysics):
    """A vehicle standing level at home, facing ``heading_deg``: the firmware's IMU reads gravity only."""

    def __init__(self, port: int, heading_deg: float = 0.0) -> None:
        super().__init__(port)
        self.yaw_rad = math.remainder(math.radians(heading_deg), 2 * math.pi)

    def state(self, t_s: float) -> dict:
        return {"imu": {"gyro": [0.0, 0.0, 0.0], "accel_body": [0.0, 0.0, -GRAVITY_MPS2]},
                "position": [0.0, 0.0, 0.0], "attitude": [0.0, 0.0, self.yaw_rad], "velocity": [0.0, 0.0, 0.0]}


class TruthPhysics(JsonPhysics):
    """SITL's JSON physics backend replaying the ground vehicle's truth (``truth.csv`` at 100 Hz):
    NED position relative to home = the scenario origin, NED velocity, attitude (level, the vehicle's
    heading), body rates and specific force (finite differences of the truth). Before ``t = 0`` and
    after the end the vehicle stands where the truth starts / ends."""

    def __init__(self, scenario_dir: str | os.PathLike, port: int) -> None:
        import csv

        with (Path(scenario_dir) / "truth.csv").open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        self.t = np.array([float(r["t_s"]) for r in rows])
        self.n = np.array([float(r["ground_n_m"]) for r in rows])
        self.e = np.array([float(r["ground_e_m"]) for r in rows])
        self.vn = np.array([float(r["ground_vn_mps"]) for r in rows])
        self.ve = np.array([float(r["ground_ve_mps"]) for r in rows])
        self.yaw = np.unwrap(np.array([float(r["ground_yaw_rad"]) for r in rows]))
        self.an = np.gradient(self.vn, self.t)
        self.ae = np.gradient(self.ve, self.t)
        self.yaw_rate = np.gradient(self.yaw, self.t)
        super().__init__(port)
        self.t0_ground_s = math.inf
        """Physics time at which scenario time 0 starts (SITL's boot before it: the vehicle stands)."""

    def state(self, t_s: float) -> dict:
        moving = self.t[0] <= t_s <= self.t[-1]

        def at(a):
            return float(np.interp(t_s, self.t, a))

        yaw = at(self.yaw)
        an, ae = (at(self.an), at(self.ae)) if moving else (0.0, 0.0)
        c, s = math.cos(yaw), math.sin(yaw)
        f_body = [c * an + s * ae, -s * an + c * ae, -GRAVITY_MPS2]  # level: specific force = a - g
        return {"timestamp": t_s,
                "imu": {"gyro": [0.0, 0.0, at(self.yaw_rate) if moving else 0.0], "accel_body": f_body},
                "position": [at(self.n), at(self.e), 0.0],
                "attitude": [0.0, 0.0, math.remainder(yaw, 2 * math.pi)],
                "velocity": [at(self.vn) if moving else 0.0, at(self.ve) if moving else 0.0, 0.0]}


class TlogWriter:
    """A .tlog (8-byte big-endian µs timestamp + the MAVLink frame) on the scenario's clock."""

    def __init__(self, path: str | os.PathLike, epoch_us: float) -> None:
        self.fh = open(path, "wb")  # noqa: SIM115 - closed in close()
        self.epoch_us = epoch_us

    def write(self, t_s: float, msg) -> None:
        buf = msg.get_msgbuf()
        if buf:
            self.fh.write(struct.pack(">Q", int(round(self.epoch_us + t_s * 1e6))) + bytes(buf))

    def close(self) -> None:
        self.fh.close()


class RecordingMavLink(MavLink):
    """The ground process's autopilot link, recording every message it sends (``tlog``, on
    ``time_fn``'s scenario time): what the firmware received from us."""

    def __init__(self, *args, tlog: TlogWriter, time_fn, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.tlog, self.time_fn = tlog, time_fn

    def send(self, msg_name: str, **fields) -> None:
        msg = getattr(self.mav, f"{msg_name.lower()}_encode")(**fields)
        self.conn.mav.send(msg)
        self.sent[msg_name.upper()] += 1
        self.sent_total += 1
        self.tlog.write(self.time_fn(), msg)


def close_run(sitl: ArduPilotSitl, *parts) -> None:
    """End a run: every part (a process, a link, a tlog; None skipped) closed, whatever one of them
    raises, and the SITL process group always ended."""
    try:
        for part in parts:
            if part is not None:
                try:
                    part.close()
                except Exception:  # noqa: BLE001 - the SITL process must still go
                    log.exception("closing %r", part)
    finally:
        sitl.close()


def connect_tcp(port: int, source_system: int, timeout_s: float = 20.0, proc_alive=lambda: True):
    """A pymavlink TCP connection to SITL, retried until it listens (it binds at start-up). pymavlink
    prints its "Connection refused sleeping" to stdout: sent to stderr (``--json`` prints one object)."""
    import contextlib
    import sys

    t_end = time.monotonic() + timeout_s
    while True:
        try:
            with contextlib.redirect_stdout(sys.stderr):
                return mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=source_system,
                                                  source_component=190, autoreconnect=False)
        except OSError:
            if time.monotonic() > t_end or not proc_alive():
                raise
            time.sleep(0.1)


MONITOR_TYPES = ("EKF_STATUS_REPORT", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "STATUSTEXT", "HEARTBEAT")


@dataclass
class FirmwareMonitor:
    """What the firmware reports on serial 0, with the scenario time it arrived at."""

    conn: object
    tlog: TlogWriter
    ekf: list = field(default_factory=list)  # (t_s, flags)
    positions: list = field(default_factory=list)  # (t_s, lat_deg, lon_deg)
    texts: list = field(default_factory=list)  # (t_s, text)

    def poll(self, t_s: float) -> None:
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                return
            kind = m.get_type()
            if kind not in MONITOR_TYPES or m.get_srcSystem() != ROVER_SYSID:
                continue
            self.tlog.write(t_s, m)
            if kind == "EKF_STATUS_REPORT":
                self.ekf.append((t_s, int(m.flags)))
            elif kind == "GLOBAL_POSITION_INT":
                self.positions.append((t_s, m.lat * 1e-7, m.lon * 1e-7))
            elif kind == "STATUSTEXT":
                self.texts.append((t_s, m.text))
                log.info("ArduRover @%.1f s: %s", t_s, m.text)

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def first_accept_s(self) -> float | None:
        return next((t for t, f in self.ekf if ekf_accepts(f)), None)


def rover_defaults(bin_dir: Path) -> list[Path]:
    """ArduRover's parameter files beside the binaries: rover.parm and gps-input.parm (GPS1_TYPE 14,
    EK3_SRC1_POSXY/VELXY = GPS, compass yaw)."""
    params = bin_dir.parent / "params"
    return [params / "rover.parm", params / "gps-input.parm"]


@dataclass(frozen=True)
class FeedPhase:
    """One stretch of a hand-made GPS_INPUT stream for :func:`run_gps_input_probe`, in the
    firmware's physics time since boot (s). ``rate_hz`` 0: nothing is sent."""

    t0_s: float
    t1_s: float
    name: str
    rate_hz: float = 10.0
    fix_type: int = 3
    gps_id: int = 0
    horiz_accuracy_m: float = 0.7
    hdop: float = 0.7
    satellites: int = 10


RULES_PROBE = (
    FeedPhase(0.0, 30.0, "nothing: boot, standing", rate_hz=0.0),
    FeedPhase(30.0, 42.0, "gps_id 1 (GPS2 is not type 14)", gps_id=1),
    FeedPhase(42.0, 56.0, "2-D fix", fix_type=2),
    FeedPhase(56.0, 70.0, "horiz_accuracy 20 m", horiz_accuracy_m=20.0),
    FeedPhase(70.0, 84.0, "hdop 3.0", hdop=3.0),
    FeedPhase(84.0, 98.0, "4 satellites", satellites=4),
    FeedPhase(98.0, 115.0, "good, at 4 Hz", rate_hz=4.0),
    FeedPhase(115.0, 120.0, "good"),
    FeedPhase(120.0, 125.0, "2-D fix for 5 s", fix_type=2),
    FeedPhase(125.0, 135.0, "good"),
    FeedPhase(135.0, 145.0, "2-D fix for 10 s", fix_type=2),
    FeedPhase(145.0, 155.0, "good"),
    FeedPhase(155.0, 165.0, "horiz_accuracy 20 m, once used", horiz_accuracy_m=20.0),
    FeedPhase(165.0, 175.0, "good"),
    FeedPhase(175.0, 185.0, "nothing for 10 s", rate_hz=0.0),
    FeedPhase(185.0, 195.0, "good"),
)
"""The rules probe: each refused kind of stream for 12-14 s (longer than the 10 s the EKF's
alignment checks must pass) before the first good one, then what stops and restarts the use."""
COLD_BOOT_PROBE = (FeedPhase(0.0, 60.0, "good from boot"),)
"""A good 10 Hz stream from the firmware's boot: when is it first used (the gyro biases)?"""
PROBE_HOME = (-35.363261, 149.165230, 584.0, 0.0)
COPTER_SYSID = 1


def probe_gps_input_fields(phase: FeedPhase, t_s: float, home=PROBE_HOME) -> dict:
    """The GPS_INPUT of ``phase`` at physics time ``t_s``: the vehicle standing at ``home``, still
    (velocity 0 m/s with 0.3 m/s accuracy), UTC = the scenario epoch + ``t_s`` (so week > 0)."""
    from shared.mavlink.autopilot_feed import gps_time_fields
    from sitl.telemetry import EPOCH_UNIX_US

    return {**gps_time_fields(EPOCH_UNIX_US * 1e-6 + t_s, int(round(t_s * 1e6))), "gps_id": phase.gps_id,
            "ignore_flags": 0, "fix_type": phase.fix_type, "lat": int(round(home[0] * 1e7)),
            "lon": int(round(home[1] * 1e7)), "alt": float(home[2]), "hdop": phase.hdop, "vdop": 1.0,
            "vn": 0.0, "ve": 0.0, "vd": 0.0, "speed_accuracy": 0.3, "horiz_accuracy": phase.horiz_accuracy_m,
            "vert_accuracy": 1.0, "satellites_visible": phase.satellites, "yaw": 0}


PROBE_PARAMS = {"SR0_EXTRA3": 10, "SR0_EXTENDED_STATUS": 5, "SR0_POSITION": 2, "SR0_RAW_SENS": 0,
                "SR0_EXTRA1": 0, "SR0_EXTRA2": 0, "SR0_RC_CHAN": 0}
"""The monitor's streams: EKF_STATUS_REPORT at 10 Hz (the acceptance to 0.1 s), GPS_RAW_INT 5 Hz."""


def run_gps_input_probe(out_tlog: str | os.PathLike, phases=RULES_PROBE, bin_dir: str | os.PathLike | None = None,
                        vehicle: str = "rover", speedup: float = 20.0, t_end_s: float | None = None,
                        params: dict | None = None) -> dict:
    """The real firmware standing still (:class:`StillPhysics`, lock-step) fed a hand-made GPS_INPUT
    stream (``phases``) on serial 1, as a companion would; records into ``out_tlog`` (on
    :data:`sitl.telemetry.EPOCH_UNIX_US` + physics time) every GPS_INPUT sent and what the firmware
    reports on serial 0 (EKF_STATUS_REPORT, GPS_RAW_INT, GLOBAL_POSITION_INT, STATUSTEXT,
    HEARTBEAT). ``vehicle``: ``rover`` (ArduRover, rover.parm + gps-input.parm) or ``copter``
    (ArduCopter, copter.parm + gps-input.parm). Returns a summary: the phases, the wall time,
    ``serial1_rates_hz`` (what the firmware streams unasked on the link we feed) and the STATUSTEXTs.
    ``params``: more parameters (over the defaults, e.g. ``{"EK3_SRC1_POSXY": 6}``).
    Deterministic up to the firmware's own noise; about 10 s of wall time for the rules probe."""
    from sitl.telemetry import EPOCH_UNIX_US

    bins = find_ardupilot_bin(bin_dir)
    if bins is None:
        raise FileNotFoundError(f"no ArduPilot SITL binaries in {bin_dir or os.environ.get(ENV_BIN) or DEFAULT_BIN}")
    if vehicle == "rover":
        binary, sysid, defaults, rate = bins / "ardurover", ROVER_SYSID, rover_defaults(bins), 200
    elif vehicle == "copter":
        binary, sysid, rate = bins / "arducopter", COPTER_SYSID, 400
        defaults = [bins.parent / "params" / "copter.parm", bins.parent / "params" / "gps-input.parm"]
    else:
        raise ValueError(f"vehicle must be rover or copter, got {vehicle!r}")
    t_end = float(t_end_s if t_end_s is not None else max(p.t1_s for p in phases))
    params = {"SYSID_THISMAV": sysid, "SIM_RATE_HZ": rate, **PROBE_PARAMS, **(params or {})}
    sitl = ArduPilotSitl(binary, PROBE_HOME, defaults, params, model="JSON:127.0.0.1", speedup=speedup)
    tlog = TlogWriter(out_tlog, EPOCH_UNIX_US)
    physics = monitor = feed = None
    serial1: dict[str, int] = {}
    texts: list = []
    wall0 = time.monotonic()
    try:
        physics = StillPhysics(sitl.json_port, PROBE_HOME[3])
        sitl.start()
        monitor = connect_tcp(sitl.port(0), MONITOR_SYSID, proc_alive=sitl.alive)
        next_send, next_hb, t_feed0 = 0.0, 0.0, None
        while True:
            t = physics.step()
            if feed is None and f"SERIAL1 on TCP port {sitl.port(1)}" in sitl.console():
                feed = connect_tcp(sitl.port(1), sysid, proc_alive=sitl.alive)
                feed.mav.srcComponent = 191  # MAV_COMP_ID_ONBOARD_COMPUTER, as the companion / ground process
                t_feed0 = t
            while (m := monitor.recv_match(blocking=False)) is not None:
                if m.get_srcSystem() == sysid and m.get_type() in MONITOR_TYPES:
                    tlog.write(t, m)
                    if m.get_type() == "STATUSTEXT":
                        texts.append([round(t, 2), m.text])
            while feed is not None and (m := feed.recv_match(blocking=False)) is not None:
                if m.get_srcSystem() == sysid:
                    serial1[m.get_type()] = serial1.get(m.get_type(), 0) + 1
            if t >= next_hb:
                next_hb += 1.0
                monitor.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                if next_hb in (4.0, 10.0):  # ArduCopter streams no GPS_RAW_INT on its SR0 rates: ask for both
                    for msg_id, hz in ((24, 5.0), (193, 10.0)):
                        monitor.mav.command_long_send(sysid, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                      msg_id, 1e6 / hz, 0, 0, 0, 0, 0)
            phase = next((p for p in phases if p.t0_s <= t < p.t1_s), None)
            if feed is not None and t + 1e-9 >= next_send:
                if phase is not None and phase.rate_hz > 0:
                    msg = feed.mav.gps_input_encode(**probe_gps_input_fields(phase, t))
                    feed.mav.send(msg)
                    tlog.write(t, msg)
                    next_send = max(round(next_send + 1.0 / phase.rate_hz, 6), t)
                else:
                    next_send = t + 0.01
            if t >= t_end:
                break
            if not sitl.alive():
                raise RuntimeError(f"SITL exited: {sitl.console()[-2000:]}")
    finally:
        for part in (feed, monitor, physics):
            if part is not None:
                part.close()
        sitl.close()
        tlog.close()
    span = t_end - (t_feed0 or 0.0)
    return {"vehicle": vehicle, "binary": str(binary), "speedup": speedup, "sim_rate_hz": rate, "t_end_s": t_end,
            "wall_s": round(time.monotonic() - wall0, 2),
            "phases": [dict(p.__dict__) for p in phases],
            "serial1_rates_hz": {k: round(v / span, 2) for k, v in sorted(serial1.items())} if span > 0 else {},
            "statustext": texts}


def run_ardupilot(out: str | os.PathLike, bin_dir: str | os.PathLike | None = None,
                  scenario_dir: str | os.PathLike | None = None, duration_s: float = 60.0, seed: int = 0,
                  ground_fps: float = 5.0, speedup: float = 10.0, overrides=(), uav_fixes: bool = True,
                  preroll_s: float = 30.0, progress: bool = False) -> dict:
    """The truth-driven ArduRover run into folder ``out``; returns the evaluate record with the
    ``autopilot_*`` keys (:func:`sitl.evaluate.evaluate_run`). ``scenario_dir``: an existing
    scenario (else one is generated into ``out/scenario`` with ``duration_s``, ``seed``,
    ``ground_fps``); ``speedup``: SITL's pacing limit (the lock-step means it never runs ahead of
    the ground process); ``overrides``: ground config ``section.key=value``; ``uav_fixes``: the UAV
    companion's CAMERA_TRACKING_GEO_STATUS (:class:`sitl.ground_loop.UavEmulator`, the scheme's
    partner: truth + a ~1-2 m slowly varying error) on the partner link, as in the demo;
    ``preroll_s``: the firmware runs this long (physics time, the vehicle standing where the scenario
    starts) before the ground process starts, as a rover powered up before it drives: EKF3 learns its
    gyro biases meanwhile (it uses a GPS only then; from a cold boot that took ~50 s here)."""
    from ground.app import GroundApp
    from ground.config import load_ground_config
    from ground.sources import ScenarioCamera
    from shared.geometry.geodesy import GeodeticOrigin
    from shared.mavlink.link import SimClock
    from sitl.closed_loop import free_udp_port
    from sitl.evaluate import RUN_VERSION
    from sitl.ground_loop import ScenarioTruth, UavEmulator, ensure_database
    from sitl.telemetry import EPOCH_UNIX_US

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bins = find_ardupilot_bin(bin_dir)
    if bins is None:
        where = bin_dir or os.environ.get(ENV_BIN) or DEFAULT_BIN
        raise FileNotFoundError(f"no ArduPilot SITL binaries (ardurover) in {where}")
    if scenario_dir is None:
        from sitl.scenario import ScenarioConfig, generate_scenario

        scenario_dir = out / "scenario"
        if not (scenario_dir / "truth.csv").is_file():
            generate_scenario(ScenarioConfig(out=scenario_dir, seed=seed, duration_s=duration_s, ground_fps=ground_fps,
                                             uav_fps=1.0, uav_width_px=320, uav_height_px=180),
                              progress=progress)
    scenario_dir = Path(scenario_dir)
    world = json.loads((scenario_dir / "world.json").read_text())
    o = world["origin"]
    epoch_us = float(world["scenario"]["epoch_unix_us"])
    db = ensure_database(scenario_dir)
    import csv

    with (scenario_dir / "truth.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    t_end_truth = float(rows[-1]["t_s"])
    duration = min(duration_s, t_end_truth)
    first = rows[0]
    home = (float(o["lat_deg"]), float(o["lon_deg"]), float(o["alt_m"]),
            math.degrees(float(first["ground_yaw_rad"])) % 360)
    sitl = ArduPilotSitl(bins / "ardurover", home, rover_defaults(bins), ROVER_PARAMS, model="JSON:127.0.0.1",
                         speedup=speedup, keep_log=out / "ground_sitl.log")
    physics = monitor = app = uav = None
    tlog_sent = TlogWriter(out / "ground_autopilot.tlog", epoch_us)
    tlog_fw = TlogWriter(out / "ground_ardupilot.tlog", epoch_us)
    clock = SimClock(t0_unix_s=EPOCH_UNIX_US * 1e-6, t0_monotonic_s=0.0)
    wall0 = time.monotonic()
    try:
        physics = TruthPhysics(scenario_dir, sitl.json_port)
        sitl.start()
        monitor = FirmwareMonitor(connect_tcp(sitl.port(0), MONITOR_SYSID, proc_alive=sitl.alive), tlog_fw)
        base = ['camera.source="external"', f"vehicle.ground_alt_amsl_m={float(o['alt_m'])!r}",
                f'scene.database="{db.as_posix()}"', f"autopilot.target_system={ROVER_SYSID}",
                'autopilot.mode="gps_input"']
        if uav_fixes:
            partner_port = free_udp_port()
            base.append(f'partner.connection="udpin:127.0.0.1:{partner_port}"')
            uav = UavEmulator(ScenarioTruth(scenario_dir), GeodeticOrigin(float(o["lat_deg"]), float(o["lon_deg"]),
                                                                          float(o["alt_m"])), partner_port, seed=seed)
        else:
            base.append('partner.connection=""')
        manifest = scenario_dir / "survey" / "manifest.csv"
        if manifest.is_file():
            base.append(f'scene.reference_poses="{manifest.as_posix()}"')
        base.append(f'autopilot.connection="tcp:127.0.0.1:{sitl.port(1)}"')
        cfg = load_ground_config(None, base + list(overrides))
        ap = cfg.autopilot

        def start_ground():  # SITL opens serial 1 once its physics runs
            link = RecordingMavLink(ap.connection, ap.source_system, ap.source_component, clock,
                                    heartbeat_timeout_s=ap.heartbeat_timeout_s, tlog=tlog_sent,
                                    time_fn=clock.monotonic_s)
            return GroundApp(cfg, clock, ScenarioCamera(scenario_dir, clock, t0_s=0.0), autopilot_link=link)

        next_ground = 0.0
        next_hb = 0.0
        last_report = 0.0
        while True:
            t = physics.step()
            if app is None:
                if not sitl.alive():
                    raise RuntimeError(f"SITL exited: {sitl.console()[-2000:]}")
                if t < next_ground:
                    continue
                next_ground = t + 0.05
                monitor.poll(t - preroll_s)  # before the scenario: negative scenario time
                if t >= next_hb:
                    next_hb += 1.0
                    monitor.heartbeat()
                if t < preroll_s or f"SERIAL1 on TCP port {sitl.port(1)}" not in sitl.console():
                    continue
                physics.t0_ground_s = t
                app = start_ground()
                next_ground = next_hb = 0.0
            t = t - physics.t0_ground_s
            if t + 1e-9 >= next_ground:
                next_ground = round(next_ground + 0.01, 6)
                clock.set(t)
                if uav is not None:
                    uav.step(t)
                app.step()
                monitor.poll(t)
                if t >= next_hb:
                    next_hb += 1.0
                    monitor.heartbeat()
                if progress and t - last_report >= 10.0:
                    last_report = t
                    acc = monitor.first_accept_s()
                    print(f"  t {t:5.1f} s  wall {time.monotonic() - wall0:5.1f} s  EKF flags "
                          f"{monitor.ekf[-1][1] if monitor.ekf else '-'}  accepted at "
                          f"{'-' if acc is None else f'{acc:.1f} s'}", flush=True)
            if t >= duration:
                break
            if not sitl.alive():
                raise RuntimeError(f"SITL exited: {sitl.console()[-2000:]}")
        wall_s = time.monotonic() - wall0
        summary = {"duration_s": duration, "wall_s": wall_s, "frames": app.counts["frames"],
                   "physics_steps": physics.steps, "sitl_rate_hz": physics.frame_rate_hz,
                   "scene_outcomes": dict(app.fixer.counts) if app.fixer else {},
                   "estimator": {k: int(v) for k, v in app.estimator.counts.items()},
                   "statustext": [[round(t, 2), s] for t, s in monitor.texts]}
    finally:
        close_run(sitl, app, uav, monitor and monitor.conn, physics, tlog_sent, tlog_fw)
    try:
        rel = os.path.relpath(scenario_dir, out)
    except ValueError:
        rel = str(scenario_dir.resolve())
    run = {"version": RUN_VERSION, "scenario_dir": rel, "t_start_s": 0.0, "t_end_s": duration,
           "vehicles": {"ground": {"autopilot_tlog": "ground_autopilot.tlog"}},
           "ardupilot": {"ground": {"tlog": "ground_ardupilot.tlog", "binary": str(bins / "ardurover"),
                                    "mode": "truth-driven (JSON physics)", "speedup": speedup,
                                    "preroll_s": preroll_s,
                                    "params": [str(p) for p in rover_defaults(bins)], "extra_params": ROVER_PARAMS}},
           "uav_fixes": uav_fixes, "thresholds": {}, "summary": summary}
    return finish_run(out, run, "ground", attach=False)


def finish_run(out: Path, run: dict, vehicle: str, attach: bool = True) -> dict:
    """What every harness ends with: ``run.json``, the evaluate record (:func:`sitl.evaluate.evaluate_run`),
    ``ardupilot.png`` (:func:`plot_run`, when matplotlib is there). ``attach``: the record also carries
    the run's ``ardupilot`` section of ``vehicle`` and its ``summary``."""
    from sitl.evaluate import evaluate_run

    (out / "run.json").write_text(json.dumps(run, indent=1))
    result = evaluate_run(out)
    if attach:
        result["ardupilot"] = run["ardupilot"][vehicle]
        result["summary"] = run["summary"]
    try:
        plot_run(out, vehicle)
    except ImportError:  # matplotlib is the report extra
        log.info("matplotlib not installed: no ardupilot.png")
    return result


def plot_run(run_dir: str | os.PathLike, vehicle: str = "ground", name: str = "ardupilot.png") -> Path:
    """``RUN_DIR/<name>``: the truth, what we sent (GPS_INPUT, by fix type) and the autopilot's
    own track (GLOBAL_POSITION_INT) on the map, and both errors over time with the EKF's acceptance;
    ``vehicle``: ``ground`` (ArduRover) or ``uav`` (ArduCopter), over its own window when the run gives one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shared.geometry.geodesy import ned_from_geodetic
    from sitl.evaluate import FIRMWARE_TYPES, load_run, read_tlog, read_truth

    run_dir = Path(run_dir)
    run = load_run(run_dir)
    origin, epoch_us, truth = read_truth(run_dir / run["scenario_dir"])
    spec = run["vehicles"][vehicle]
    t0, t1 = float(spec.get("t_start_s", run["t_start_s"])), float(spec.get("t_end_s", run["t_end_s"]))
    sent = [(t, f) for t, k, f in read_tlog(run_dir / run["vehicles"][vehicle]["autopilot_tlog"], epoch_us,
                                            ("GPS_INPUT",)) if t0 <= t <= t1]
    fw = read_tlog(run_dir / run["ardupilot"][vehicle]["tlog"], epoch_us, FIRMWARE_TYPES)

    def ne(f):
        return ned_from_geodetic(f["lat"] * 1e-7, f["lon"] * 1e-7, origin.alt_m, origin)[:2]

    ours = np.array([[t, *ne(f), f["fix_type"]] for t, f in sent]).reshape(-1, 4)
    # lat = lon = 0 until the firmware has a position at all
    ap = np.array([[t, *ne(f)] for t, k, f in fw if k == "GLOBAL_POSITION_INT" and t0 <= t <= t1
                   and (f["lat"] or f["lon"])]).reshape(-1, 3)
    acc = [(t, ekf_accepts(int(f["flags"]))) for t, k, f in fw if k == "EKF_STATUS_REPORT" and t0 <= t <= t1]
    sel = (truth.t_s >= t0) & (truth.t_s <= t1)
    track = truth.ground_ne_m if vehicle == "ground" else truth.uav_ne_m
    firmware = "ArduRover" if vehicle == "ground" else "ArduCopter"
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 5.5))
    ax1.plot(track[sel, 1], track[sel, 0], "k-", lw=2, label="truth")
    for ft, colour in ((3, "tab:green"), (2, "tab:orange"), (1, "tab:red")):
        m = ours[:, 3] == ft
        if m.any():
            ax1.plot(ours[m, 2], ours[m, 1], ".", ms=2, color=colour, label=f"scenefix GPS_INPUT fix_type {ft}")
    if len(ap):
        ax1.plot(ap[:, 2], ap[:, 1], "-", color="tab:blue", lw=1, label=f"{firmware} GLOBAL_POSITION_INT")
    ax1.set_xlabel("East (m)")
    ax1.set_ylabel("North (m)")
    ax1.axis("equal")
    ax1.legend(loc="best", fontsize=8)
    ax1.set_title("truth, our feed and the autopilot's own track")
    for arr, label, colour in ((ours[:, :3], "scenefix GPS_INPUT", "tab:green"), (ap, firmware, "tab:blue")):
        if len(arr):
            err = [float(np.hypot(*(arr[i, 1:3] - truth.at(vehicle, arr[i, 0])))) for i in range(len(arr))]
            ax2.plot(arr[:, 0], err, "-", lw=1, color=colour, label=label)
    first = next((t for t, ok in acc if ok), None)
    if vehicle == "uav":  # its EKF had a position from its own GPS before: the cut is the moment that counts
        ax2.axvline(t0, color="k", ls="--", lw=1, label=f"the UAV's own GPS cut ({t0:.1f} s)")
        ax2.axvline(t0 + 7.1, color="k", ls=":", lw=1, label="from here EKF3's position can only be ours")
    elif first is not None:
        ax2.axvline(first, color="k", ls="--", lw=1, label=f"EKF3 uses our position ({first:.1f} s)")
    ax2.set_ylim(0, 10)
    ax2.set_xlabel("scenario time (s)")
    ax2.set_ylabel("horizontal error vs truth (m)")
    ax2.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path = run_dir / name
    fig.savefig(path, dpi=100, metadata={"Software": None})
    plt.close(fig)
    return path
