"""Replay throughput (issue #8): messages/s and x real time of ``scenefix-sitl replay --fast``.

Three sinks per log: ``null`` (a process that only drains its UDP socket: the replay machinery
itself: log timeline, stand-in autopilot, real UDP, recording), ``companion`` (the real UAV
companion on its simulated clock) and ``ground`` (the real ground process, when ground/app.py
exists). Loading the log is timed separately. Goals (issue #25): companion >= 50x real time per idle
core on the real gimbal flight, ground >= 100x, null >= 200x.

``--legacy`` adds, right before each process's row, the same process with its autopilot link
decoding every message (``MavLink.read_only(None)``: the link before issue #25's decode-only-what-
is-read; the other changes of that issue are in both rows), for a before / after in one run.

    python -m benchmarks replay_speed [--quick] [--legacy]
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

from sitl.replay import ReplayTarget, load_log, run_replay

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "mavlink"
GOALS_X_CPU = {"null": 200.0, "companion": 50.0, "ground": 100.0}
"""x real time per idle core (span / CPU s of the replay thread), issue #25."""


class NullTarget(ReplayTarget):
    """Drains its socket: what the replay costs without a process behind it."""

    name = "null"

    def __init__(self, port, clock, config_path=None, overrides=(), camera=None, autopilot_sysid=1) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sock.sendto(b"\xfd\x09\x00\x00\x00\xff\xbe\x00\x00\x00" + bytes(11), ("127.0.0.1", port))
        self.received = 0

    def step(self) -> None:
        while True:
            try:
                self.sock.recv(65535)
            except BlockingIOError:
                return
            self.received += 1

    def close(self) -> None:
        self.sock.close()


def _decoding_all(name: str):
    """The process with its autopilot link decoding every message (the link before issue #25)."""
    from sitl.replay import TARGETS

    class DecodeAll(TARGETS[name]):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.app.autopilot_link.read_only(None)

    DecodeAll.name = f"{name}/all"
    return DecodeAll


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks replay_speed", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="the small simulator recording only")
    p.add_argument("--legacy", action="store_true", help="each process also with its link decoding every message")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    logs = [ROOT / "tests" / "data" / "sim_uav_12s.tlog"]
    if not args.quick:
        logs += [DATA / "ardupilot_sitl_copter_gimbal_flight.tlog", DATA / "ardupilot_sitl_rover_drive.tlog"]
    targets: list = [NullTarget, "companion"]
    if (ROOT / "ground" / "app.py").exists():
        targets.append("ground")
    if args.legacy:
        targets = [t for n in targets for t in ([_decoding_all(n), n] if isinstance(n, str) else [n])]
    print(f"load average {os.getloadavg()[0]:.1f} at the start ({os.cpu_count()} cores)")
    print(f"{'log':42s} {'sink':14s} {'msgs':>7s} {'span s':>7s} {'load s':>7s} {'play s':>7s} {'msgs/s':>8s} "
          f"{'x real':>7s} {'cpu s':>6s} {'x (cpu)':>7s}  goal x (cpu)")
    worst_companion = None
    with tempfile.TemporaryDirectory() as tmp:
        for path in logs:
            if not path.exists():
                print(f"{path.name:42s} (not present, skipped)")
                continue
            t0 = time.perf_counter()
            rlog = load_log(path)
            load_s = time.perf_counter() - t0
            for target in targets:
                name = target if isinstance(target, str) else target.name
                s = run_replay(None, target, Path(tmp) / "out.tlog", replay_log=rlog)
                cpu_s = s.cpu_s  # the replay loop's thread: stand-in and process steps (BLAS helpers excluded)
                goal = GOALS_X_CPU[name.split("/")[0]]
                ok = f"{goal:.0f} " + ("ok" if s.replay_span_s / cpu_s >= goal else "BELOW")
                print(f"{path.name:42s} {name:14s} {s.played:7d} {s.replay_span_s:7.1f} {load_s:7.2f} {s.wall_s:7.2f} "
                      f"{s.messages_per_s:8.0f} {s.x_real_time:7.1f} {cpu_s:6.2f} {s.replay_span_s / cpu_s:7.1f}  {ok}",
                      flush=True)
                if name == "companion":
                    worst_companion = s.x_real_time if worst_companion is None else min(worst_companion,
                                                                                        s.x_real_time)
    print(f"\nload average {os.getloadavg()[0]:.1f} at the end. 'play s' excludes loading; x real = log span / "
          "play s; cpu s = CPU time of this thread (the process included: it runs in this thread), x (cpu) = span / "
          "cpu s (what an idle core would give); '/all' = the process's link decoding every message.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
