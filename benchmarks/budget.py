"""Cost budget per stage (issue #25): CPU ms per MAVLink message type, per camera frame, per gimbal
setpoint, for both processes, with resident memory, and what a Raspberry Pi 4 has left.

- **Per MAVLink message type**: the real replay harness (:func:`sitl.replay.run_replay`, ``--fast``)
  plays the shared real logs into the real process (companion: the ArduPilot gimbal flight; ground:
  the ArduPilot rover drive). The process's link is instrumented in this benchmark only:
  ``decode`` = CPU time of pymavlink's ``recv_msg`` that returned a message of that type (bytes to
  object), ``work`` = CPU time of the process's handling of it (companion: ``CompanionLoop._on_message``:
  inputs, EKF / relative-filter predict on IMU, gimbal bookkeeping; ground: its link poll's own work,
  spread over the messages of that poll). ``time.thread_time`` around each call (the replay and the
  process run in this thread; the stand-in autopilot's own cost is not counted).
- **Per tick / per setpoint**: the companion's ``_send_setpoint`` (tracker command + encode + send)
  and the rest of a control tick.
- **Per camera frame**: the ground process stepped on a simulator street scenario
  (:func:`sitl.ground_loop.start_ground_loop`, simulated clock, one thread) with each stage's time
  taken with ``time.process_time`` (this process's CPU, BLAS / ONNX helper threads included):
  IMU + EKF predict, depth odometry, detector, recogniser, ranging, EKF update, output.
- **Memory**: resident set (``/proc/self/statm``) after each process was built and after its run,
  and the peak (``ru_maxrss``). Both processes run inside this one Python process, so the numbers
  include the interpreter and the replay harness (a lower bound for what a Pi needs is the larger one).
- **The Pi budget** (an estimate, not a measurement): a Raspberry Pi 4 (4 x Cortex-A72, 1.5 GHz) runs
  single-threaded CPython at roughly a third of one core of this x86 machine (published pyperformance
  and single-thread Geekbench ratios put it at 0.25-0.4x); so every CPU ms here is taken as 3 ms on
  the Pi (``PI_SLOWDOWN``). One core of the 4 goes to the OS, the autopilot link's other users and
  the other process's share; the Python control loop of a process can use one core (the GIL).

``python -m benchmarks budget [--quick] [--no-frames]`` replays the companion three times in the same
run: the baseline (an EKF predict at every IMU sample and a link that decodes every message: the
telemetry path before issue #25), the IMU batched with the link still decoding everything (the
first step), and now (the link decodes only what the process reads:
:meth:`shared.mavlink.link.MavLink.read_only`); the ground twice (decoding everything, now). Skipped frames
are one row, ``SKIPPED`` (never read, or SCALED_IMU while HIGHRES_IMU flows): their cost is the
receive and the header look.
"""

from __future__ import annotations

import argparse
import logging
import os
import resource
import sys
import tempfile
import time
import types
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "mavlink"
PI_SLOWDOWN = 3.0
PI_CORES = 4
PI_CORES_FOR_US = 3


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class _Costs:
    def __init__(self) -> None:
        self.n: dict[str, int] = defaultdict(int)
        self.decode: dict[str, float] = defaultdict(float)
        self.work: dict[str, float] = defaultdict(float)
        self.stage: dict[str, list[float]] = defaultdict(list)


def _instrument_link(link, costs: _Costs) -> None:
    recv = link._recv  # what MavLink.poll reads one message with (pymavlink's recv_msg, or its UDP path)
    tt = time.thread_time

    def recv_msg():
        t0 = tt()
        m = recv()
        if m is not None:
            k = m.get_type()
            costs.n[k] += 1
            costs.decode[k] += tt() - t0
        return m

    link._recv = recv_msg


def _instrument_companion(target, costs: _Costs) -> None:
    app = target.app
    loop = app.loop
    tt = time.thread_time
    _instrument_link(app.autopilot_link, costs)
    on_message, send_setpoint, step = loop._on_message, loop._send_setpoint, app.step

    def _on_message(msg, *a, **kw):
        t0 = tt()
        on_message(msg, *a, **kw)
        costs.work[msg.get_type()] += tt() - t0

    def _send_setpoint(now_s):
        t0 = tt()
        send_setpoint(now_s)
        costs.stage["gimbal setpoint"].append(tt() - t0)

    def _step(*a, **kw):
        t0 = tt()
        step(*a, **kw)
        costs.stage["control tick (all)"].append(tt() - t0)

    loop._on_message, loop._send_setpoint, app.step = _on_message, _send_setpoint, _step


def _instrument_ground(target, costs: _Costs) -> None:
    app = target.app
    tt = time.thread_time
    _instrument_link(app.autopilot_link, costs)
    poll_links, send_outputs, step = app._poll_links, app._send_outputs, app.step

    def _poll_links(now_s):
        n0 = dict(costs.n)
        d0 = sum(costs.decode.values())
        t0 = tt()
        poll_links(now_s)
        own = tt() - t0 - (sum(costs.decode.values()) - d0)
        new = {k: v - n0.get(k, 0) for k, v in costs.n.items() if v - n0.get(k, 0) > 0}
        total = sum(new.values())
        for k, v in new.items():  # the poll's own work, spread over its messages
            costs.work[k] += own * v / total

    def _send_outputs(now_s):
        t0 = tt()
        send_outputs(now_s)
        costs.stage["output (MAVLink out)"].append(tt() - t0)

    def _step(*a, **kw):
        t0 = tt()
        step(*a, **kw)
        costs.stage["control tick (all)"].append(tt() - t0)

    app._poll_links, app._send_outputs, app.step = _poll_links, _send_outputs, _step


def _target(kind: str, costs: _Costs, legacy_imu: bool = False, decode_all: bool = False):
    from sitl.replay import CompanionTarget, GroundTarget

    if kind == "companion":
        class Instrumented(CompanionTarget):
            def __init__(self, *a, **kw):
                super().__init__(*a, **kw)
                if legacy_imu:
                    self.app.solver.imu.period_s = 0.0
                if decode_all:
                    self.app.autopilot_link.read_only(None)
                _instrument_companion(self, costs)
                costs.rss_built_mb = _rss_mb()
    else:
        class Instrumented(GroundTarget):
            def __init__(self, *a, **kw):
                super().__init__(*a, **kw)
                if decode_all:
                    self.app.autopilot_link.read_only(None)
                _instrument_ground(self, costs)
                costs.rss_built_mb = _rss_mb()
    Instrumented.name = kind
    return Instrumented


def replay_budget(kind: str, path: Path, legacy_imu: bool = False, label: str = "", decode_all: bool = False) -> dict:
    from sitl.replay import load_log, run_replay

    rlog = load_log(path)
    costs = _Costs()
    with tempfile.TemporaryDirectory() as tmp:
        s = run_replay(None, _target(kind, costs, legacy_imu, decode_all), Path(tmp) / "out.tlog", replay_log=rlog)
    span, cpu = s.replay_span_s, s.cpu_s
    print(f"\n--- {kind}{label} <- {path.name}: {s.played} msgs over {span:.1f} s; replay thread CPU {cpu:.2f} s "
          f"= {span / cpu:.1f}x real time per idle core ({s.x_real_time:.1f}x wall on this busy machine); "
          f"RSS built {costs.rss_built_mb:.0f} MB, after {_rss_mb():.0f} MB, peak {_peak_mb():.0f} MB")
    rows = sorted(costs.n, key=lambda k: -(costs.decode[k] + costs.work[k]))
    print(f"{'message':34s} {'n':>6s} {'per s':>6s} {'decode us':>9s} {'work us':>8s} {'total us':>8s} "
          f"{'CPU ms/s':>8s} {'Pi ms/s':>7s}")
    tot_ms_s = 0.0
    for k in rows:
        n = costs.n[k]
        d, w = costs.decode[k], costs.work[k]
        ms_s = (d + w) * 1e3 / span
        tot_ms_s += ms_s
        print(f"{k:34s} {n:6d} {n / span:6.1f} {d / n * 1e6:9.0f} {w / n * 1e6:8.0f} {(d + w) / n * 1e6:8.0f} "
              f"{ms_s:8.2f} {ms_s * PI_SLOWDOWN:7.1f}")
    nmsg = sum(costs.n.values())
    print(f"{'all messages':34s} {nmsg:6d} {nmsg / span:6.1f} {sum(costs.decode.values()) / nmsg * 1e6:9.0f} "
          f"{sum(costs.work.values()) / nmsg * 1e6:8.0f} "
          f"{(sum(costs.decode.values()) + sum(costs.work.values())) / nmsg * 1e6:8.0f} {tot_ms_s:8.2f} "
          f"{tot_ms_s * PI_SLOWDOWN:7.1f}")
    for name, v in costs.stage.items():
        if v:
            print(f"{name:34s} {len(v):6d} {len(v) / span:6.1f} {'':9s} {sum(v) / len(v) * 1e6:8.0f} {'':8s} "
                  f"{sum(v) * 1e3 / span:8.2f} {sum(v) * 1e3 / span * PI_SLOWDOWN:7.1f}")
    return {"cpu_s": cpu, "span_s": span, "msgs_ms_s": tot_ms_s, "x_cpu": span / cpu,
            "tick_ms_s": sum(costs.stage["control tick (all)"]) * 1e3 / span}


class _ProcessTimeShim(types.SimpleNamespace):
    pass


def frame_budget(quick: bool) -> float | None:
    """Per camera frame of the ground process on a simulator street scenario (CPU ms per stage)."""
    import ground.app as gapp
    import ground.scene_fix as gfix
    from sitl.ground_loop import ensure_database, start_ground_loop
    from sitl.scenario import ScenarioConfig, generate_scenario

    dur = 6.0 if quick else 12.0
    with tempfile.TemporaryDirectory(prefix="budget_") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        generate_scenario(ScenarioConfig(out=root, seed=11, duration_s=dur, ground_fps=5.0, uav_fps=1.0,
                                         uav_width_px=160, uav_height_px=96, label_every=1000), progress=False)
        db = ensure_database(root, root / "scenes.sqlite")
        print(f"\n--- ground per camera frame: {dur:.0f} s street scenario, 5 fps (generated and surveyed in "
              f"{time.perf_counter() - t0:.0f} s wall, not counted)")
        shim = _ProcessTimeShim(**{k: getattr(time, k) for k in dir(time) if not k.startswith("_")})
        shim.perf_counter = time.process_time  # the stage timers read CPU time instead of wall time
        old = gapp.time, gfix.time
        gapp.time = gfix.time = shim
        stages: dict[str, list[float]] = defaultdict(list)
        try:
            run = start_ground_loop(root, db, uav_fixes=True)
            rss_built = _rss_mb()
            app = run.app
            process_frame, send_outputs = app.process_frame, app._send_outputs

            def _process_frame(frame, now_s):
                process_frame(frame, now_s)
                if app._pending_latency:
                    for k, v in app._pending_latency[-1][1].items():
                        stages[k.removesuffix("_s")].append(v)

            def _send_outputs(now_s):
                t = time.process_time()
                send_outputs(now_s)
                stages["output (per 10 ms tick)"].append(time.process_time() - t)

            app.process_frame, app._send_outputs = _process_frame, _send_outputs
            c0 = time.process_time()
            run.run_until(dur - 0.5)
            cpu = time.process_time() - c0
            run.close()
        finally:
            gapp.time, gfix.time = old
        frames = len(stages.get("frame_total", []))
        print(f"{frames} frames in {dur - 0.5:.1f} s simulated, process CPU {cpu:.2f} s; RSS built "
              f"{rss_built:.0f} MB, after {_rss_mb():.0f} MB, peak {_peak_mb():.0f} MB")
        print(f"{'stage':34s} {'n':>6s} {'mean ms':>8s} {'p95 ms':>8s} {'Pi ms':>7s}")
        for k in ("imu_ekf", "odometry", "detect", "recognise", "range_fix", "ekf_update", "frame_total",
                  "output (per 10 ms tick)"):
            v = sorted(stages.get(k, []))
            if v:
                mean = sum(v) / len(v)
                print(f"{k:34s} {len(v):6d} {mean * 1e3:8.2f} {v[int(0.95 * (len(v) - 1))] * 1e3:8.2f} "
                      f"{mean * 1e3 * PI_SLOWDOWN:7.1f}")
        v = stages.get("frame_total", [])
        return sum(v) / len(v) if v else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks budget", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="the small simulator recording and a 6 s scenario")
    p.add_argument("--no-frames", action="store_true", help="skip the per-camera-frame table")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    uav_log = ROOT / "tests" / "data" / "sim_uav_12s.tlog"
    gimbal = DATA / "ardupilot_sitl_copter_gimbal_flight.tlog"
    rover = DATA / "ardupilot_sitl_rover_drive.tlog"
    if not args.quick and gimbal.exists():
        uav_log = gimbal
    ground_log = rover if not args.quick and rover.exists() else uav_log
    print(f"CPU time (thread_time / process_time), not wall time. Pi 4 estimate: x{PI_SLOWDOWN:.0f} per CPU ms "
          f"(see the module docstring), {PI_CORES} cores, {PI_CORES_FOR_US} for our processes.")
    before = replay_budget("companion", uav_log, legacy_imu=True, decode_all=True,
                           label=" (baseline: EKF predict at every IMU sample, every message decoded)")
    batched = replay_budget("companion", uav_log, decode_all=True,
                            label=" (IMU integrated, predict at the filter rate; every message decoded)")
    after = replay_budget("companion", uav_log, label=" (now: IMU integrated, only what is read decoded)")
    ground_all = replay_budget("ground", ground_log, decode_all=True, label=" (every message decoded)")
    ground = replay_budget("ground", ground_log, label=" (now: only what is read decoded)")
    ground_uav = replay_budget("ground", uav_log, label=" (now)") if ground_log != uav_log else ground
    frame_s = None if args.no_frames else frame_budget(args.quick)

    print("\n--- summary (this machine, CPU per second of flight; Pi = x3)")
    print(f"{'':44s} {'CPU ms/s':>8s} {'Pi ms/s':>7s} {'Pi core %':>9s} {'x real/core':>11s}")
    for name, r in (("companion telemetry, baseline", before), ("companion, IMU batched, all decoded", batched),
                    ("companion telemetry, now", after),
                    ("ground (" + ground_log.name[:20] + "), all decoded", ground_all),
                    ("ground telemetry (" + ground_log.name[:20] + ")", ground),
                    ("ground telemetry (" + uav_log.name[:20] + ")", ground_uav)):
        ms = r["cpu_s"] * 1e3 / r["span_s"]
        print(f"{name:44s} {ms:8.1f} {ms * PI_SLOWDOWN:7.1f} {ms * PI_SLOWDOWN / 10:8.1f}% {r['x_cpu']:11.1f}")
    print(f"companion telemetry now / baseline CPU: {after['cpu_s'] / before['cpu_s']:.2f} "
          f"({before['cpu_s'] / after['cpu_s']:.1f}x cheaper), now / IMU batched: "
          f"{after['cpu_s'] / batched['cpu_s']:.2f}; ground now / all decoded: "
          f"{ground['cpu_s'] / ground_all['cpu_s']:.2f}; same run (load {os.getloadavg()[0]:.1f} at the end)")
    both_ms = (after["cpu_s"] / after["span_s"] + ground["cpu_s"] / ground["span_s"]) * 1e3 * PI_SLOWDOWN
    left_ms = PI_CORES_FOR_US * 1000.0 - both_ms
    print(f"Pi 4 budget: {PI_CORES_FOR_US} cores = {PI_CORES_FOR_US * 1000} ms/s; telemetry + control of both "
          f"processes (as if on one board) ~{both_ms:.0f} ms/s; left for images ~{left_ms:.0f} ms/s")
    if frame_s:
        pi_frame_ms = frame_s * 1e3 * PI_SLOWDOWN
        print(f"ground camera frame {frame_s * 1e3:.1f} CPU ms here, ~{pi_frame_ms:.0f} ms on the Pi: "
              f"~{left_ms / pi_frame_ms:.1f} frames/s on what is left (one Python vision thread: at most "
              f"{1000 / pi_frame_ms:.1f} frames/s per core)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
