"""Ground process latency: frame -> MAVLink (p50 / p95) and the per-stage breakdown, on this machine.

The real process (:meth:`ground.app.GroundApp.run`: vision thread + output loop, wall clock) reads a
simulator scenario in real time (10 fps colour + depth + IMU), runs the IMU/EKF, the depth odometer,
the scene recogniser (its default resolutions, the scenario's database) and ranging, and sends
GPS_INPUT over real UDP to a fake rover. "Frame -> MAVLink" is from the moment the vision thread
has the frame to the first GPS_INPUT sent after its fix was fused (so it includes the wait for the
next 10 Hz output slot; the UAV's cross fixes, emulated, start the EKF). Frames the vision thread
cannot keep up with are dropped, as a RealSense queue of one drops them; the table says how many.

``python -m benchmarks ground_latency [--quick] [--scenario DIR] [--duration-s S]``
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def _table(rows: list[tuple[str, np.ndarray]]) -> None:
    print(f"{'stage':<28}{'n':>6}{'p50 ms':>10}{'p95 ms':>10}{'max ms':>10}")
    for name, v in rows:
        if v.size:
            print(f"{name:<28}{v.size:>6}{np.percentile(v, 50) * 1e3:>10.1f}{np.percentile(v, 95) * 1e3:>10.1f}"
                  f"{v.max() * 1e3:>10.1f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks ground_latency", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a 10 s scenario instead of 20 s")
    p.add_argument("--scenario", default=None, help="an existing scenario folder (default: generate one)")
    p.add_argument("--db", default=None, help="its scene database (default: built from its survey)")
    p.add_argument("--duration-s", type=float, default=None)
    args = p.parse_args(argv)

    from ground.app import GroundApp
    from ground.config import load_ground_config
    from ground.sources import ScenarioCamera
    from shared.geometry.geodesy import GeodeticOrigin
    from shared.mavlink.link import SystemClock
    from sitl.closed_loop import free_udp_port
    from sitl.fake_rover import FakeRover
    from sitl.ground_loop import ScenarioTruth, UavEmulator, ensure_database

    tmp = None
    if args.scenario:
        root = Path(args.scenario)
    else:
        from sitl.scenario import ScenarioConfig, generate_scenario

        tmp = tempfile.TemporaryDirectory(prefix="ground_latency_")
        root = Path(tmp.name)
        dur = 10.0 if args.quick else 20.0
        print(f"generating a {dur:.0f} s street scenario (10 fps) in {root} ...", flush=True)
        generate_scenario(ScenarioConfig(out=root, seed=11, duration_s=dur, ground_fps=10.0, uav_fps=1.0,
                                         uav_width_px=160, uav_height_px=96, label_every=1000))
    db = Path(args.db) if args.db else ensure_database(root, Path(tmp.name) / "scenes.sqlite" if tmp else None)
    import json

    o = json.loads((root / "world.json").read_text())["origin"]
    alt = o["alt_m"]
    rover = FakeRover()
    clock = SystemClock()
    partner_port = free_udp_port()
    uav = UavEmulator(ScenarioTruth(root), GeodeticOrigin(o["lat_deg"], o["lon_deg"], alt), partner_port)
    cfg = load_ground_config(None, [f'autopilot.connection="udpout:127.0.0.1:{rover.port}"',
                                    f'partner.connection="udpin:127.0.0.1:{partner_port}"',
                                    'camera.source="external"', f'scene.database="{db.as_posix()}"',
                                    f'scene.reference_poses="{(root / "survey/manifest.csv").as_posix()}"',
                                    f"vehicle.ground_alt_amsl_m={float(alt)!r}"])
    camera = ScenarioCamera(root, clock, realtime=True)
    app = GroundApp(cfg, clock, camera)
    done = threading.Event()
    t0 = time.monotonic()

    def rover_loop():
        while not done.wait(0.01):
            rover.step(time.monotonic() - t0)
            uav.step(time.monotonic() - t0)

    threading.Thread(target=rover_loop, daemon=True).start()
    duration = args.duration_s or camera.duration_s
    try:
        app.run(duration)
    finally:
        done.set()
        app.close()
        rover.close()
        uav.close()
    lat = app.latencies
    print(f"\nground process on {root.name}: {duration:.0f} s wall clock, frames processed {app.counts['frames']}, "
          f"dropped {camera.frames_dropped}, GPS_INPUT received {len(rover.received['GPS_INPUT'])}")
    rows = [("frame -> MAVLink", np.array([lt for lt, _ in lat]))]
    for key in ("imu_ekf_s", "odometry_s", "detect_s", "recognise_s", "range_fix_s", "ekf_update_s", "frame_total_s"):
        rows.append((key.removesuffix("_s"), np.array([st[key] for _, st in lat if key in st])))
    _table(rows)
    gaps = np.diff([m["t_s"] for m in rover.received["GPS_INPUT"]])
    if gaps.size:
        print(f"GPS_INPUT interval at the rover: p50 {np.median(gaps) * 1e3:.0f} ms, max {gaps.max() * 1e3:.0f} ms "
              f"(ArduPilot limit 215 ms)")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
