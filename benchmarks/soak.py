"""Soak: both processes in closed loop for a long simulated time (default 20 min, faster than real
time), reporting the process's resident memory and the length of every buffer the two processes
keep, so that growth shows up as a number, not as a crash on the vehicle after a day.

    python -m benchmarks.soak [--duration-s 1200] [--ground-fps 0.5] [--uav-fps 1] [--dt-s 0.02]

Measured (2026-12-13): 3600 s simulated in 447 s (8x real time): RSS 799 -> 802 MB from 600 to
2400 s, one 17 MB step near 2700 s, flat to 820 MB at 3600 s; a 1200 s run had one 16 MB step near
800 s and was flat otherwise (the allocator or the recogniser's photo cache, not a buffer: every
buffer stayed under its cap).
"""

from __future__ import annotations

import argparse
import gc
import logging
import tempfile
import time
from pathlib import Path


def rss_mb() -> float:
    """Resident set size of this process now (MB), from /proc (Linux)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # peak, not current


def buffers(run) -> dict[str, int]:
    """Lengths of the buffers the two processes keep (each should be bounded)."""
    g, c = run.ground, run.companion
    est = g.estimator
    out = {"ground.published": len(g.published), "ground.latencies": len(g.latencies),
           "ground.events": len(est.events), "ground.photo_headings": len(est.fusion.photo_headings.fused_s),
           "ground.pending_latency": len(g._pending_latency)}
    if not run.companion_down:
        loop, sol = c.loop, c.solver
        out.update({"uav.fixes": len(sol.fixes), "uav.aerial_fixes": len(sol.aerial_fixes),
                    "uav.setpoint_times": len(loop.setpoint_times_s), "uav.latencies": len(loop.latencies_s),
                    "uav.pixel_errors": len(loop.pixel_errors_px), "uav.gimbal_history": len(loop.gimbal_history)})
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.soak", description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=1200.0, help="simulated seconds (default 1200)")
    p.add_argument("--ground-fps", type=float, default=0.5)
    p.add_argument("--uav-fps", type=float, default=1.0)
    p.add_argument("--dt-s", type=float, default=0.02, help="simulation step (default 0.02 s)")
    p.add_argument("--sample-s", type=float, default=120.0, help="simulated seconds between samples")
    p.add_argument("--out", type=Path, default=None, help="run folder (default: a temporary one)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    from sitl.demo_run import DemoConfig, DemoRun, ensure_database, prepare_scenario

    with tempfile.TemporaryDirectory(prefix="scenefix_soak_") as tmp:
        out = args.out or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        cfg = DemoConfig(out=out, duration_s=args.duration_s, ground_fps=args.ground_fps, uav_fps=args.uav_fps,
                         dt_s=args.dt_s)
        t0 = time.perf_counter()
        scen = prepare_scenario(cfg, progress=True)
        db = ensure_database(scen, out / "scenes.sqlite")
        print(f"scenario + database: {time.perf_counter() - t0:.0f} s")
        run = DemoRun(cfg, scen, db)
        rows = []
        nxt = [0.0]
        wall0 = time.perf_counter()

        def sample(run_):
            if run_.t_s + 1e-9 < nxt[0]:
                return
            nxt[0] += args.sample_s
            for rec in (run_.ap.received, run_.rover.received):  # the simulator's recorders, not the product
                for v in rec.values():
                    v.clear()
            run_.timeline.clear()
            gc.collect()
            rows.append((run_.t_s, time.perf_counter() - wall0, rss_mb(), len(gc.get_objects()), buffers(run_)))

        run.hooks.append(sample)
        try:
            run.run(args.duration_s, progress=True)
            sample(run)
            nxt[0] = 0.0
            sample(run)
        finally:
            run.close()
    names = list(rows[-1][4])
    print(f"\n{'sim s':>7} {'wall s':>7} {'RSS MB':>7} {'objects':>9} " + " ".join(f"{n:>20}" for n in names))
    for t, w, r, n_obj, b in rows:
        print(f"{t:>7.0f} {w:>7.0f} {r:>7.1f} {n_obj:>9} " + " ".join(f"{b.get(n, 0):>20}" for n in names))
    warm = [r for r in rows if r[0] >= min(600.0, args.duration_s / 4)]
    if len(warm) >= 2:
        (ta, _, ra, oa, _), (tb, _, rb, ob, _) = warm[0], warm[-1]
        per_h = 3600.0 / max(tb - ta, 1e-9)
        print(f"\nafter the warm-up ({ta:.0f} -> {tb:.0f} s simulated): RSS {ra:.1f} -> {rb:.1f} MB "
              f"({(rb - ra) * per_h:+.1f} MB per simulated hour), Python objects {oa} -> {ob} "
              f"({(ob - oa) * per_h:+.0f} per hour)")
    print(f"speed: {rows[-1][0] / max(rows[-1][1], 1e-9):.1f}x real time")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
