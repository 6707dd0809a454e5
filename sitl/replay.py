"""Replay of a recorded autopilot stream into a real scenefix process, over real UDP.

``scenefix-sitl replay LOG --to companion|ground --record OUT.tlog [--frames DIR] [--speed X | --fast]``

The replay is cut by job into four modules; this one composes them and is the one to import
(its names, those of the three below included, are what tests, benchmarks and the CLI use):

- **The log** (:mod:`sitl.replay_log`, :func:`load_log`): a ``.tlog`` or a DataFlash ``.bin`` read
  into the autopilot's own packets on one replay timeline (reboot segments joined; damaged bytes,
  duplicates, out-of-order messages and other systems' messages counted and dropped).
- **The stand-in autopilot** (:mod:`sitl.replay_autopilot`, :class:`LogAutopilot`): one UDP socket
  that plays the log's packets (their original bytes) and answers what the process sends as the
  recorded autopilot would (COMMAND_ACK, the log's own copies for REQUEST_MESSAGE and
  PARAM_REQUEST_READ, TIMESYNC, gimbal commands; a simulated gimbal where the log has none).
- **The frames** (:mod:`sitl.replay_frames`, :class:`FramesCamera`): a frames folder played on the
  log's boot time (``--frames``); :class:`NoCamera` for a telemetry-only replay.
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
import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from sitl.replay_autopilot import LogAutopilot, TlogRecord
from sitl.replay_frames import FramesCamera, FramesMismatch, NoCamera
from sitl.replay_log import ReplayError, ReplayItem, ReplayLog, load_log

__all__ = ["TARGETS", "CompanionTarget", "FramesCamera", "FramesMismatch", "GroundTarget", "LogAutopilot",
           "NoCamera", "ReplayError", "ReplayItem", "ReplayLog", "ReplaySummary", "ReplayTarget", "TlogRecord",
           "companion_gps_wiring", "load_log", "run_replay"]

log = logging.getLogger(__name__)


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
        return self.app.autopilot_link.sent_total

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
