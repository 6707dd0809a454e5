"""Robustness figures (issue #9), printed as tables:

1. **Fuzzed streams** through the real processes (:mod:`sitl.fuzz`): the simulator recording and,
   when ../shared/data is there, the real ArduPilot logs, mutated (bit flips, truncation, garbage,
   shuffles, duplicates, absurd values) and replayed over UDP; crashes and non-finite outputs counted.
2. **Spoofing** a signed link (real UDP, :class:`shared.mavlink.link.MavLink`): unsigned, wrongly signed,
   replayed and foreign-sysid messages, share rejected; genuine ones, share accepted.
3. **Closed loop under faults** (``--closed-loop``, minutes): the demo clean vs 10 % loss + 50 ms
   jitter on both links, and scripted faults (a 5 s link cut, the ground camera unplugged for
   10 s, the rover autopilot rebooting, the companion killed and restarted), median / max errors.

    python -m benchmarks.robustness [--quick] [--streams N] [--closed-loop] [--duration-s S]
"""

from __future__ import annotations

import argparse
import logging
import socket
import tempfile
import time
from collections import Counter
from pathlib import Path

from sitl.net import free_udp_port

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "mavlink"


def fuzz_table(n_streams: int, workdir: Path) -> None:
    from sitl.fuzz import MODES, fuzz_once

    logs = [("sim_uav_12s.tlog", ROOT / "tests" / "data" / "sim_uav_12s.tlog", ("companion", "ground"), None)]
    for name, target in (("ardupilot_sitl_copter_gimbal_flight.tlog", "companion"),
                         ("ardupilot_sitl_rover_drive.tlog", "ground")):
        if (DATA / name).is_file():
            logs.append((name, DATA / name, (target,), 30.0))  # the first 30 s: the cost is per message
    rows = []
    for name, path, targets, max_s in logs:
        for target in targets:
            c: Counter = Counter()
            examples: list[str] = []
            t0 = time.perf_counter()
            per = max(1, n_streams // (len(logs) + 1))
            for k in range(per):
                mode = MODES[k % len(MODES)]
                r = fuzz_once(path, target, k, mode, workdir=workdir, max_duration_s=max_s)
                c["streams"] += 1
                c["crash"] += r.crashed is not None
                c["non_finite"] += bool(r.non_finite)
                c["refused"] += r.replay_error is not None
                if (r.crashed or r.non_finite) and len(examples) < 3:
                    examples.append(f"{mode}/{k}: {(r.crashed or '')[-200:]} {r.non_finite[:2]}")
            rows.append((name, target, c, time.perf_counter() - t0, examples))
    print(f"{'log':<42} {'process':<10} {'streams':>7} {'crashes':>7} {'NaN out':>7} {'refused':>7} {'wall s':>7}")
    total = Counter()
    for name, target, c, wall, examples in rows:
        total.update(c)
        print(f"{name:<42} {target:<10} {c['streams']:>7} {c['crash']:>7} {c['non_finite']:>7} {c['refused']:>7} "
              f"{wall:>7.1f}")
        for e in examples:
            print(f"    {e}")
    print(f"{'total':<53} {total['streams']:>7} {total['crash']:>7} {total['non_finite']:>7} {total['refused']:>7}")
    print("refused = the mutated file was no longer a log at all (a clean error, exit 2), not a crash")


def spoof_table(n: int) -> None:
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from shared.mavlink.link import MavLink
    from shared.mavlink.signing import signing_timestamp

    key = bytes(range(7, 39))
    port = free_udp_port()
    rx = MavLink(f"udpin:127.0.0.1:{port}", 1, 191, signing_key=key, allowed_sysids={2})
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def packet(sysid, k, ts):
        mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=191)
        if k is not None:
            mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.link_id = k, True, 1
            mav.signing.timestamp = ts
        return mavlink.MAVLink_follow_target_message(1, 7, 320600000, 1187970000, 10.0, [0.0] * 3, [0.0] * 3,
                                                     [1.0, 0, 0, 0], [0.0] * 3, [0.0] * 3, 0).pack(mav)

    got = Counter()
    ts0 = signing_timestamp(time.time())
    kinds = {"genuine": [], "unsigned": [], "wrong key": [], "replayed": [], "foreign sysid": []}
    for i in range(n):
        good = packet(2, key, ts0 + 10 * i)
        kinds["genuine"].append(good)
        kinds["unsigned"].append(packet(2, None, 0))
        kinds["wrong key"].append(packet(2, bytes(32), ts0 + 10 * i))
        kinds["foreign sysid"].append(packet(9, key, ts0 + 10 * i + 5))
    kinds["replayed"] = list(kinds["genuine"])  # the same signed bytes again, after the originals
    for kind in ("genuine", "unsigned", "wrong key", "foreign sysid", "replayed"):
        before = sum(rx.rejected.values())
        accepted = 0
        for i, pkt in enumerate(kinds[kind]):
            raw.sendto(pkt, ("127.0.0.1", port))
            if i % 50 == 49:
                time.sleep(0.005)
                accepted += sum(1 for m in rx.poll(1000) if m.get_type() == "FOLLOW_TARGET")
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            accepted += sum(1 for m in rx.poll(1000) if m.get_type() == "FOLLOW_TARGET")
            time.sleep(0.01)
        got[kind] = (accepted, sum(rx.rejected.values()) - before)
    raw.close()
    rx.close()
    print(f"{'messages':<15} {'sent':>6} {'accepted':>9} {'rejected':>9} {'share rejected':>15}")
    for kind, (acc, rej) in got.items():
        print(f"{kind:<15} {n:>6} {acc:>9} {rej:>9} {rej / n:>15.1%}")
    print(f"rejected by kind: {dict(rx.rejected)}")


def _conformance_cell(res: dict, faults) -> str:
    """``ok``; ``ok*`` when the only violations are rate gaps and the proxy drops packets (the
    gaps are the link's, measured at the receiver, not the sender's); else ``FAIL`` (printed)."""
    if all(res["conformance"].values()):
        return "ok"
    bad = [v for vs in res["violations"].values() for v in vs]
    if faults is not None and getattr(faults, "drop", 0.0) > 0 and all("gaps longer than" in v for v in bad):
        return "ok*"
    print("   violations:", res["violations"])
    return "FAIL"


def recovery_s(run_dir: Path, vehicle: str, t_return_s: float, max_error_m: float) -> float | None:
    """Seconds from ``t_return_s`` (a link back) to the first estimate ``vehicle``'s autopilot took
    as a fix (GPS_INPUT fix_type 3 / vision) within ``max_error_m`` of the truth; None if none came."""
    import numpy as np

    from sitl.evaluate import estimates_ne_m, load_run, read_tlog, read_truth

    run = load_run(run_dir)
    origin, epoch_us, truth = read_truth(run_dir / run.get("scenario_dir", "scenario"))
    t, p = estimates_ne_m(read_tlog(run_dir / run["vehicles"][vehicle]["autopilot_tlog"], epoch_us), origin)
    for ti, pi in zip(t, p, strict=True):
        if ti >= t_return_s and float(np.hypot(*(pi - truth.at(vehicle, ti)))) <= max_error_m:
            return float(ti - t_return_s)
    return None


def closed_loop_table(duration_s: float, out_root: Path) -> None:
    from sitl.demo_run import DemoConfig, DemoRun, ensure_database, evaluate_run, prepare_scenario
    from sitl.faults import FaultConfig

    base = out_root / "clean"
    cfg0 = DemoConfig(out=base, duration_s=duration_s)
    scen = prepare_scenario(cfg0, progress=False)
    db = ensure_database(scen, base / "scenes.sqlite")

    def run(name, faults=None, hooks=()):
        out = out_root / name
        out.mkdir(parents=True, exist_ok=True)
        cfg = DemoConfig(out=out, duration_s=duration_s, faults=faults)
        r = DemoRun(cfg, scen, db)
        r.hooks.extend(hooks)
        crashed = None
        try:
            r.run(duration_s, progress=False)
        except Exception as exc:  # a crash is a result here
            crashed = repr(exc)
        finally:
            (out / "scenario").mkdir(exist_ok=True)
            for f in ("world.json", "truth.csv"):
                dst = out / "scenario" / f
                if not dst.exists():
                    dst.write_bytes((scen / f).read_bytes())
            r.write(out)
            r.close()
        return evaluate_run(out), crashed

    lossy = FaultConfig(drop=0.10, jitter_s=0.05)
    # the cut falls inside the UAV's longest GPS-denied window, where it needs the ground's FOLLOW_TARGET
    from sitl.scenario import gps_denied_windows

    w0, w1 = max(gps_denied_windows(duration_s), key=lambda w: w[1] - w[0], default=(duration_s / 2, duration_s))
    cut_s = (w0 + 1.0, w0 + 6.0) if w1 - w0 >= 7.0 else (duration_s / 2, duration_s / 2 + 5.0)
    cut = FaultConfig(cuts_s=(cut_s,))

    def camera_unplugged(run_):
        t = run_.t_s
        run_.ground_camera.faults = run_.ground_camera.faults.__class__(
            unplugged_s=((duration_s / 2, duration_s / 2 + 10.0),)) if t < 0.02 else run_.ground_camera.faults

    def rover_reboot(run_):
        if abs(run_.t_s - duration_s / 2) < 1e-6 and hasattr(run_.rover, "reboot"):
            run_.rover.reboot()

    def companion_restart(run_):
        if abs(run_.t_s - duration_s / 2) < 1e-6:
            run_.kill_companion()
        if abs(run_.t_s - (duration_s / 2 + 5.0)) < 1e-6:
            run_.start_companion()

    cases = [("clean", None, ()), ("10% loss + 50 ms jitter", lossy, ()), ("link cut 5 s", cut, ()),
             ("ground camera unplugged 10 s", None, (camera_unplugged,)),
             ("rover autopilot reboots", None, (rover_reboot,)),
             ("companion killed for 5 s", None, (companion_restart,))]
    print(f"{'case':<30} {'ground med':>10} {'ground max':>10} {'uav med':>8} {'uav max':>8} {'conform':>8} crash")
    ref = None
    for i, (name, faults, hooks) in enumerate(cases):
        res, crashed = run(f"case{i}", faults, hooks)
        g, u = res.get("ground", {}), res.get("uav", {})

        def f(x):
            return "-" if x is None else f"{x:.2f}"

        print(f"{name:<30} {f(g.get('median_error_m')):>10} {f(g.get('max_error_m')):>10} "
              f"{f(u.get('median_error_m')):>8} {f(u.get('max_error_m')):>8} "
              f"{_conformance_cell(res, faults):>8} {crashed or '-'}")
        if i == 0:
            ref = (g.get("median_error_m"), u.get("median_error_m"))
            p95 = (g.get("p95_error_m"), u.get("p95_error_m"))
        if name == "link cut 5 s" and ref is not None:
            back = cut_s[1]
            rec = {v: recovery_s(out_root / f"case{i}", v, back, max(lim or 0.0, 1.0))
                   for v, lim in (("ground", p95[0]), ("uav", p95[1]))}
            print(f"{'':<30} after the link came back at {back:g} s: first fix within the clean run's p95 after "
                  + ", ".join(f"{v} {'-' if r is None else f'{r:.2f} s'}" for v, r in rec.items()) + " (goal <= 1 s)")
        elif i == 1 and ref and None not in ref and g.get("median_error_m") is not None \
                and u.get("median_error_m") is not None:
            print(f"{'':<30} (ok* = only rate gaps, made by the link's drops at the receiver)")
            print(f"{'':<30} ratio to clean: ground {g['median_error_m'] / ref[0]:.2f}x, "
                  f"uav {u['median_error_m'] / ref[1]:.2f}x (goal <= 1.5x)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks robustness", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a few dozen streams, no closed loop")
    p.add_argument("--streams", type=int, default=None, help="fuzzed streams in all (default 120; quick 24)")
    p.add_argument("--spoofs", type=int, default=1000, help="messages per spoofing kind (default 1000)")
    p.add_argument("--closed-loop", action="store_true", help="also the closed-loop fault cases (minutes)")
    p.add_argument("--duration-s", type=float, default=60.0, help="closed-loop scenario length (default 60)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    n = args.streams or (24 if args.quick else 120)
    with tempfile.TemporaryDirectory(prefix="scenefix_robust_") as tmp:
        print("\n-- fuzzed streams through the real processes")
        fuzz_table(n, Path(tmp))
        print("\n-- spoofing a signed link")
        spoof_table(200 if args.quick else args.spoofs)
        if args.closed_loop and not args.quick:
            print(f"\n-- closed loop ({args.duration_s:g} s street scenario) under faults")
            closed_loop_table(args.duration_s, Path(tmp))
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
