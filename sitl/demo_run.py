"""The end-to-end demo: both real processes, both fake autopilots, real MAVLink over UDP on
loopback, one simulated clock; then the run folder, ``scenefix-sitl evaluate`` and the report.

Wiring (every arrow a UDP socket on 127.0.0.1)::

    FakeRover (sysid 2, ArduRover-like)  <--GPS_INPUT/HEARTBEAT--  GroundApp (sysid 2, compid 191)
                                                                      |  FOLLOW_TARGET  ^
                                                                      v  CAMERA_TRACKING_GEO_STATUS
    FakeAutopilot (sysid 1, ArduCopter + gimbal)  <--------------->  CompanionApp (sysid 1, compid 191)

The ground process reads the scenario's RealSense-like frames, depth and IMU (``frames/ground``,
``imu_ground.csv``) and recognises scenes in a database built from the scenario's survey; the
companion gets live renders of what the fake gimbal looks at (:class:`sitl.closed_loop.SimCamera`).
``faults`` (a :class:`sitl.faults.FaultConfig`) puts a fault-injecting proxy on both the
vehicle-to-vehicle link and the ground's autopilot link.

The run folder (:mod:`sitl.evaluate` reads it): ``run.json``, ``scenario/`` (the generated
scenario), ``scenes.sqlite``, ``ground_autopilot.tlog`` / ``uav_autopilot.tlog`` (what each
autopilot received), ``timeline.csv`` (who positioned whom, gimbal pixel error), ``report.html`` and
its PNGs.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from companion.app import CompanionApp  # noqa: E402
from companion.config import CompanionConfig  # noqa: E402
from companion.positions import GROUND_POSITIONS_UAV  # noqa: E402
from ground.app import GroundApp  # noqa: E402
from ground.config import load_ground_config  # noqa: E402
from ground.sources import ScenarioCamera  # noqa: E402
from shared.mavlink.link import SimClock  # noqa: E402
from shared.process.config import load_config  # noqa: E402
from sitl.closed_loop import SimCamera, free_udp_port, gps_wiring  # noqa: E402
from sitl.evaluate import RUN_VERSION, evaluate_run, format_table  # noqa: E402
from sitl.fake_autopilot import FakeAutopilot  # noqa: E402
from sitl.fake_rover import FakeRover  # noqa: E402
from sitl.faults import FaultConfig, FaultyUdpProxy  # noqa: E402
from sitl.ground_loop import ensure_database  # noqa: E402
from sitl.progress import Progress, duration_text  # noqa: E402
from sitl.render import uav_intrinsics  # noqa: E402
from sitl.report import write_report  # noqa: E402
from sitl.scenario import ScenarioConfig, generate_scenario, gps_denied_windows, validate_config  # noqa: E402
from sitl.telemetry import EPOCH_UNIX_US, TlogWriter  # noqa: E402
from sitl.trajectory import simulate_truth  # noqa: E402

log = logging.getLogger(__name__)

DEFAULT_THRESHOLDS = {
    "street": {"ground": {"median_error_m": 1.0, "p95_error_m": 3.0}, "uav": {"median_error_m": 2.0},
               "conformance": True},
    "occluded": {"ground": {"median_error_m": 3.0}, "uav": {"median_error_m": 3.0}, "conformance": True},
    "dark": {"ground": {"median_error_m": 3.0}, "uav": {"median_error_m": 3.0}, "conformance": True},
}
SOURCE_RECENT_S = 2.0
QUIET_FIXED_S, QUIET_WALL_S_PER_SIM_S = 15.0, 1.1
"""The demo's wall time on 2 quiet cores, about ``QUIET_FIXED_S`` (start, geometry tables, the
database) plus this per simulated second (render and closed loop): 120 s simulated took about
2.5 min; on 2 loaded cores 40 s took 79 s and 120 s 184 s. A busy machine takes several times
longer (README, "What make demo shows"). Only said to the user, before the run."""
BUSY_FACTOR = 6


@dataclass
class DemoConfig:
    out: Path
    seed: int = 0
    duration_s: float = 120.0
    preset: str = "street"
    altitude_m: float = 50.0
    ground_fps: float = 5.0
    uav_fps: float = 5.0
    uav_width_px: int = 640
    uav_height_px: int = 360
    dt_s: float = 0.01
    companion_overrides: tuple = ()
    ground_overrides: tuple = ()
    faults: FaultConfig | None = None
    fault_seed: int = 0
    thresholds: dict | None = None
    reuse_scenario: bool = True
    """Reuse ``out/scenario`` when it was generated with the same parameters."""
    notes: list = field(default_factory=list)


def _encode(kind: str, fields: dict, src: tuple[int, int]) -> bytes:
    cls = mavlink.mavlink_map[getattr(mavlink, f"MAVLINK_MSG_ID_{kind}")]
    kw = {}
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        v = fields[name]
        kw[name] = v.encode() if ftype == "char" and isinstance(v, str) else v
    return cls(**kw).pack(mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1]))


def write_received_tlog(path: Path, records) -> int:
    """``records``: (t_s, kind, fields with ``src``) in arrival order -> a tlog on the scenario epoch."""
    with TlogWriter(path) as w:
        for t_s, kind, f in records:
            w.write(t_s, _encode(kind, f, tuple(f.get("src", (0, 0)))))
        return w.count


def _scenario_params(cfg: DemoConfig) -> dict:
    return {"seed": cfg.seed, "duration_s": cfg.duration_s, "preset": cfg.preset, "altitude_m": cfg.altitude_m,
            "ground_fps": cfg.ground_fps}


def prepare_scenario(cfg: DemoConfig, progress: bool) -> Path:
    scen = cfg.out / "scenario"
    stamp = scen / "demo_params.json"
    params = _scenario_params(cfg)
    if cfg.reuse_scenario and stamp.is_file() and json.loads(stamp.read_text()) == params:
        if progress:
            print(f"scenario render: reusing {scen} (same parameters; --no-reuse renders it again)", file=sys.stderr)
        return scen
    generate_scenario(ScenarioConfig(out=scen, seed=cfg.seed, duration_s=cfg.duration_s, altitude_m=cfg.altitude_m,
                                     preset=cfg.preset, ground_fps=cfg.ground_fps, uav_fps=0.5, uav_width_px=320,
                                     uav_height_px=180, label_every=10**6), progress=progress)
    db = scen.parent / "scenes.sqlite"
    if db.exists():
        db.unlink()
    stamp.write_text(json.dumps(params))
    return scen


class DemoRun:
    """Everything wired, ready to :meth:`run`."""

    def __init__(self, cfg: DemoConfig, scenario_dir: Path, database: Path) -> None:
        self.cfg = cfg
        sc = ScenarioConfig(out=scenario_dir, seed=cfg.seed, duration_s=cfg.duration_s, altitude_m=cfg.altitude_m,
                            preset=cfg.preset)
        world = validate_config(sc)
        truth = simulate_truth(world, cfg.duration_s, cfg.altitude_m, cfg.seed)
        from sitl.assets import WorldAssets

        assets = WorldAssets(world)
        origin = world.origin
        self.windows = gps_denied_windows(cfg.duration_s)
        intr = uav_intrinsics(cfg.uav_width_px, cfg.uav_height_px)
        self.clock = SimClock(t0_unix_s=EPOCH_UNIX_US * 1e-6, t0_monotonic_s=0.0)
        self.ap = FakeAutopilot(truth, origin, assets=assets, uav_intrinsics=intr, gps_denied_windows_s=self.windows,
                                seed=cfg.seed,
                                **gps_wiring(load_config(CompanionConfig, None, list(cfg.companion_overrides))))
        self.ap.received.setdefault("SET_GPS_GLOBAL_ORIGIN", [])
        self.rover = FakeRover()
        self.proxies: list[FaultyUdpProxy] = []
        # vehicle-to-vehicle: the companion listens, the ground sends to it (through a proxy with faults)
        partner_port = free_udp_port()
        ground_partner_port = self._via_proxy(partner_port)
        ground_ap_port = self._via_proxy(self.rover.port)
        hfov = math.degrees(2 * math.atan(intr.cx_px / intr.fx_px))
        ccfg = load_config(CompanionConfig, None, [
            f'autopilot.connection="udpout:127.0.0.1:{self.ap.port}"',
            f'partner.connection="udpin:127.0.0.1:{partner_port}"', 'camera.source="external"',
            f"camera.width_px={cfg.uav_width_px}", f"camera.height_px={cfg.uav_height_px}", f"camera.hfov_deg={hfov!r}",
            *cfg.companion_overrides])
        self.camera = SimCamera(self.ap, self.clock, cfg.uav_fps)
        self.companion_cfg = ccfg
        self.companion = CompanionApp(ccfg, self.clock, self.camera)
        manifest = scenario_dir / "survey" / "manifest.csv"
        gcfg = load_ground_config(None, [
            f'autopilot.connection="udpout:127.0.0.1:{ground_ap_port}"', 'camera.source="external"',
            f"vehicle.ground_alt_amsl_m={float(origin.alt_m)!r}",
            f'partner.connection="udpout:127.0.0.1:{ground_partner_port}"',
            f'scene.database="{database.as_posix()}"', f'scene.reference_poses="{manifest.as_posix()}"',
            *cfg.ground_overrides])
        self.ground_camera = ScenarioCamera(scenario_dir, self.clock, t0_s=0.0)
        self.ground = GroundApp(gcfg, self.clock, self.ground_camera)
        self.t_s = 0.0
        self.timeline: list[tuple] = []
        self._next_sample_s = 0.0
        self.hooks: list = []
        """Callables ``hook(run)`` called every tick before the processes step (scripted faults)."""
        self.companion_down = False

    def kill_companion(self) -> None:
        """The companion process dies (its sockets close); :meth:`start_companion` brings a new one."""
        if not self.companion_down:
            self.companion.close()
            self.companion_down = True

    def start_companion(self) -> None:
        if self.companion_down:
            self.companion = CompanionApp(self.companion_cfg, self.clock, self.camera)
            self.companion_down = False

    def _via_proxy(self, port: int) -> int:
        if self.cfg.faults is None:
            return port
        proxy = FaultyUdpProxy(("127.0.0.1", port), self.cfg.faults, seed=self.cfg.fault_seed + len(self.proxies))
        self.proxies.append(proxy)
        return proxy.port

    # --- who positions whom -----------------------------------------------------------------
    def ground_source(self, now_s: float) -> str:
        est = self.ground.estimator
        if not est.initialised:
            return "none"
        scene, any_fix = est.last_scene_fix_s, est.last_fix_s  # process time of the last fused fix of each
        if scene is not None and now_s - scene <= SOURCE_RECENT_S:
            return "own_fix"
        if any_fix is not None and now_s - any_fix <= SOURCE_RECENT_S:
            return "other_vehicle"  # fused recently, and not a scene fix: the UAV's
        return "coasting"

    def uav_source(self, now_s: float) -> str:
        if self.companion_down:
            return "none"
        role = self.companion.roles.role
        if role == GROUND_POSITIONS_UAV:
            return "other_vehicle"
        return "own_fix"

    def gimbal_px_error(self) -> float:
        if not self.camera.captured:
            return math.nan
        t, uv = self.camera.captured[-1]
        intr = self.ap.uav_intrinsics
        return math.hypot(uv[0] - intr.cx_px, uv[1] - intr.cy_px)

    def run(self, t_end_s: float, progress: bool = True) -> None:
        """Step everything to ``t_end_s`` (simulated). ``progress``: the simulated time done, the
        total and an ETA on stderr (:class:`sitl.progress.Progress`; the run does not depend on it)."""
        dt = self.cfg.dt_s
        bar = Progress("closed loop", t_end_s, "sim s", enabled=progress)
        shown = 0
        while self.t_s < t_end_s - 1e-9:
            self.t_s = round(self.t_s + dt, 6)
            self.ap.step(self.t_s)
            self.rover.step(self.t_s)
            self.clock.set(self.t_s)
            for hook in self.hooks:
                hook(self)
            for p in self.proxies:
                p.step(self.t_s)
            self.ground.step()
            for p in self.proxies:
                p.step(self.t_s)
            if not self.companion_down:
                self.companion.step()
            if self.t_s + 1e-9 >= self._next_sample_s:
                self._next_sample_s += 0.1
                self.timeline.append((self.t_s, self.ground_source(self.t_s), self.uav_source(self.t_s),
                                      self.gimbal_px_error()))
            if int(self.t_s) > shown:
                shown = int(self.t_s)
                bar.update(shown)
        bar.close()

    def close(self) -> None:
        live = [] if self.companion_down else [self.companion]
        for obj in [*live, self.ground, self.ap, self.rover, *self.proxies]:
            try:
                obj.close()
            except Exception as exc:  # closing must not hide the run's results
                log.warning("closing %s: %s", type(obj).__name__, exc)

    # --- the run folder ------------------------------------------------------------------------
    def write(self, out: Path) -> None:
        uav_records = sorted(((m["t_s"], k, m) for k, ms in self.ap.received.items() for m in ms),
                             key=lambda r: r[0])
        n_uav = write_received_tlog(out / "uav_autopilot.tlog", uav_records)
        n_ground = write_received_tlog(out / "ground_autopilot.tlog", self.rover.stream())
        with open(out / "timeline.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t_s", "ground_source", "uav_source", "gimbal_px_err"])
            for t, g, u, px in self.timeline:
                w.writerow([f"{t:.2f}", g, u, "" if not math.isfinite(px) else f"{px:.1f}"])
        thresholds = self.cfg.thresholds or DEFAULT_THRESHOLDS.get(self.cfg.preset, {})
        run = {"version": RUN_VERSION, "scenario_dir": "scenario", "scenario": _scenario_params(self.cfg),
               "t_start_s": 0.0, "t_end_s": self.t_s,
               "vehicles": {"ground": {"autopilot_tlog": "ground_autopilot.tlog", "messages": n_ground},
                            "uav": {"autopilot_tlog": "uav_autopilot.tlog", "messages": n_uav}},
               "gps_denied_windows_s": [list(w) for w in self.windows],
               "thresholds": thresholds,
               "faults": None if self.cfg.faults is None else {
                   "drop": self.cfg.faults.drop, "delay_s": self.cfg.faults.delay_s,
                   "jitter_s": self.cfg.faults.jitter_s, "duplicate": self.cfg.faults.duplicate,
                   "reorder": self.cfg.faults.reorder, "cuts_s": [list(c) for c in self.cfg.faults.cuts_s]},
               "counters": {"ground": {k: int(v) for k, v in self.ground.counts.items()},
                            "ground_estimator": {k: int(v) for k, v in self.ground.estimator.counts.items()}},
               "notes": list(self.cfg.notes)}
        (out / "run.json").write_text(json.dumps(run, indent=1))


def run_demo(cfg: DemoConfig, progress: bool = True, report: bool = True) -> dict:
    """Generate (or reuse) the scenario, build its database, run the closed loop, write the run
    folder, evaluate it and (``report``) write the report. Returns the evaluate record plus
    ``elapsed_s``."""
    t0 = time.perf_counter()
    cfg.out.mkdir(parents=True, exist_ok=True)
    scen = prepare_scenario(cfg, progress)
    t_scen = time.perf_counter() - t0
    if progress and not (cfg.out / "scenes.sqlite").is_file():
        print("scene database: building it from the scenario's survey ...", file=sys.stderr, flush=True)
    db = ensure_database(scen, cfg.out / "scenes.sqlite", progress=progress and sys.stderr.isatty())
    t_db = time.perf_counter() - t0 - t_scen
    run = DemoRun(cfg, scen, db)
    try:
        run.run(cfg.duration_s, progress=progress)
        run.write(cfg.out)
    finally:
        run.close()
    t_loop = time.perf_counter() - t0 - t_scen - t_db
    result = evaluate_run(cfg.out)
    if report:
        write_report(cfg.out, result)
    result["elapsed_s"] = {"scenario": t_scen, "database": t_db, "closed_loop": t_loop,
                           "total": time.perf_counter() - t0}
    return result


def print_result(result: dict, out) -> None:
    print(format_table(result), file=out)
    if result["thresholds_broken"]:
        print("thresholds broken: " + "; ".join(result["thresholds_broken"]), file=out)
    else:
        print("all thresholds met", file=out)
    e = result.get("elapsed_s")
    if e:
        print(f"elapsed: scenario {e['scenario']:.0f} s, database {e['database']:.0f} s, closed loop "
              f"{e['closed_loop']:.0f} s, total {e['total']:.0f} s", file=out)


def _np_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o))


# --- command line (wired into ``scenefix-sitl`` by sitl.cli) ----------------------------------------
def _fault_config(args) -> FaultConfig | None:
    if not (args.loss or args.jitter_ms or args.duplicate or args.corrupt):
        return None
    return FaultConfig(drop=args.loss, jitter_s=args.jitter_ms / 1000.0, duplicate=args.duplicate,
                       corrupt=args.corrupt)


def cmd_demo(args, out) -> int:
    """The closed-loop part of ``scenefix-sitl demo``: exit 0 when the scenario's thresholds
    hold, 1 when one is broken (the report says which)."""
    for name in ("duration_s", "ground_fps", "uav_fps"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {v!r}")
    cfg = DemoConfig(out=Path(args.out), seed=args.seed, duration_s=args.duration_s, preset=args.preset,
                     ground_fps=args.ground_fps, uav_fps=args.uav_fps, faults=_fault_config(args),
                     reuse_scenario=not args.no_reuse)
    quiet = bool(getattr(args, "quiet_log", 0))
    quiet_s = QUIET_FIXED_S + QUIET_WALL_S_PER_SIM_S * cfg.duration_s
    print(f"\nclosed loop: {cfg.duration_s:g} s '{cfg.preset}' scenario (seed {cfg.seed}), both processes and "
          f"both fake autopilots over UDP, into {cfg.out}/ ...\n"
          f"cost: about {duration_text(quiet_s)} on 2 quiet cores (the scenario render about a quarter of it, "
          f"reused by a second run with the same parameters), up to {BUSY_FACTOR}x that on a busy machine; "
          f"progress on stderr{' (off: -q)' if quiet else ''}", file=out, flush=True)
    result = run_demo(cfg, progress=not quiet)
    print_result(result, out)
    print(f"report: {cfg.out / 'report.html'}", file=out)
    return 1 if result["thresholds_broken"] else 0


def cmd_evaluate(args, out) -> int:
    """``scenefix-sitl evaluate RUN_DIR [--json]``: exit 1 when a threshold is broken."""
    from sitl.evaluate import json_record

    result = evaluate_run(args.run_dir)
    if args.json:
        print(json.dumps(json_record(result), default=_np_default), file=out)
    else:
        print(format_table(result), file=out)
        for b in result["thresholds_broken"]:
            print(f"threshold broken: {b}", file=out)
    return 1 if result["thresholds_broken"] else 0
