"""Replay throughput (issue #8): messages/s and x real time of ``scenefix-sitl replay --fast``.

Three sinks per log: ``null`` (a process that only drains its UDP socket: the replay machinery
itself: log timeline, stand-in autopilot, real UDP, recording), ``companion`` (the real UAV
companion on its simulated clock) and ``ground`` (the real ground process, when ground/app.py
exists). Loading the log is timed separately. Goal: >= 50x real time for a telemetry-only log.

    python -m benchmarks replay_speed [--quick]
"""

from __future__ import annotations

import argparse
import logging
import socket
import sys
import tempfile
import time
from pathlib import Path

from sitl.replay import ReplayTarget, load_log, run_replay

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "mavlink"
GOAL_X = 50.0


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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks replay_speed", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="the small simulator recording only")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    logs = [ROOT / "tests" / "data" / "sim_uav_12s.tlog"]
    if not args.quick:
        logs += [DATA / "ardupilot_sitl_copter_gimbal_flight.tlog", DATA / "ardupilot_sitl_rover_drive.tlog"]
    targets: list = [NullTarget, "companion"]
    if (ROOT / "ground" / "app.py").exists():
        targets.append("ground")
    print(f"{'log':42s} {'sink':10s} {'msgs':>7s} {'span s':>7s} {'load s':>7s} {'play s':>7s} {'msgs/s':>8s} "
          f"{'x real':>7s} {'cpu s':>6s} {'x (cpu)':>7s}  goal {GOAL_X:.0f}x")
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
                ok = "ok" if s.x_real_time >= GOAL_X else "BELOW"
                print(f"{path.name:42s} {name:10s} {s.played:7d} {s.replay_span_s:7.1f} {load_s:7.2f} {s.wall_s:7.2f} "
                      f"{s.messages_per_s:8.0f} {s.x_real_time:7.1f} {cpu_s:6.2f} {s.replay_span_s / cpu_s:7.1f}  {ok}",
                      flush=True)
                if name == "companion":
                    worst_companion = s.x_real_time if worst_companion is None else min(worst_companion,
                                                                                        s.x_real_time)
    print("\n'play s' excludes loading; x real = log span / play s; cpu s = CPU time of this thread (the process "
          "included: it runs in this thread), x (cpu) = span / cpu s (what an idle core would give). The "
          "companion's own per-message work (decode, IMU -> EKF predict at every SCALED_IMU and HIGHRES_IMU "
          "sample) dominates its rows.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
