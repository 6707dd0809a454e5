"""Companion timing and accuracy benchmark: ``python -m benchmarks.companion_timing``.

1. Real time (wall clock, threads, real UDP): the fake autopilot runs in its own thread, a camera
   thread renders the live fake gimbal's view and the marker detector runs on it, while the
   control loop streams gimbal setpoints. Printed: setpoint interval and jitter (p50/p99/max),
   frame-to-setpoint latency (p50/p95), pixel error of the detections.
2. Simulated clock (deterministic): the UAV positioned from the ground unit (GPS denied, Eq. 16-18)
   at 50 m in the ``street`` preset; the measured horizontal error next to the Eq. 16 error budget
   computed with the shared sensitivity functions (gimbal angle noise, height error, partner
   position, latency).

Printed tables only; nothing is asserted (timing on a shared machine is not a test).
"""

from __future__ import annotations

import argparse
import logging
import math
import time

import numpy as np

from companion.config import CompanionConfig
from shared.geometry.conversion import eq16_sensitivity_table
from sitl.assets import WorldAssets
from sitl.closed_loop import run_realtime, start_closed_loop
from sitl.trajectory import simulate_truth
from sitl.world import generate_world


def _pct(x, q) -> float:
    return float(np.percentile(np.asarray(x, float), q)) if len(x) else float("nan")


def realtime(world, truth, assets, duration_s: float, rate_hz: float, width_px: int, height_px: int,
             fps: float) -> dict:
    t0 = time.monotonic()
    app, _ = run_realtime(world, truth, assets, duration_s, [f"gimbal.setpoint_rate_hz={rate_hz}",
                                                              "gimbal.rate_max_deg_s=90.0",
                                                              "fallback.role='uav_positions_ground'"],
                          fps, width_px, height_px)
    t = np.asarray(app.loop.setpoint_times_s)
    t = t[t > t[0] + 2.0] if len(t) else t  # after the handshake
    gaps = np.diff(t)
    jitter = np.abs(gaps - 1.0 / rate_hz)
    return {"setpoints": len(t), "interval_p50_ms": _pct(gaps, 50) * 1e3, "jitter_p99_ms": _pct(jitter, 99) * 1e3,
            "jitter_max_ms": float(jitter.max() * 1e3) if len(jitter) else float("nan"),
            "latency_p50_ms": _pct(app.loop.latencies_s, 50) * 1e3,
            "latency_p95_ms": _pct(app.loop.latencies_s, 95) * 1e3, "frames": app.tracker.frames,
            "detections": app.tracker.detections,
            "pixel_p95_px": _pct([e for t, e in app.loop.pixel_errors_px if t > t0 + 3.0], 95),
            "kp_per_s": app.tracker.controller.kp}


def positions(world, truth, assets, duration_s: float, denied_from_s: float, ground_sigma_m: float,
              sensor_errors) -> dict:
    run = start_closed_loop(world, truth, assets, gps_denied_windows_s=[(denied_from_s, 1e9)],
                            overrides=["gimbal.rate_max_deg_s=90.0"], ground_sigma_m=ground_sigma_m,
                            camera_latency_s=0.05, sensor_errors=sensor_errors)
    try:
        run.run_until(duration_s)
        err = run.gps_input_errors_m(denied_from_s + 2.0)
        fixes = [f for f in run.app.solver.fixes if f.who == "uav"]
        dep = [math.atan2(48.5, max(f.range_m, 1e-3)) for f in fixes]
        ranges = [f.range_m for f in fixes]
        k = [truth.index(t) for t in np.arange(denied_from_s, duration_s, 0.1)]
        v_rel = np.linalg.norm(truth.ground_vel_enu[k, :2] - truth.uav_vel_enu[k, :2], axis=1)
        pix = run.true_pixel_errors_px(3.0)
        lat = list(run.app.loop.latencies_s)
        return {"err": err, "depression_rad": float(np.median(dep)) if dep else float("nan"),
                "range_m": float(np.median(ranges)) if ranges else float("nan"),
                "v_rel_rms_mps": float(np.sqrt(np.mean(v_rel ** 2))), "pixel": pix, "latency_s": lat,
                "cfg": run.app.cfg, "fixes": len(fixes)}
    finally:
        run.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.companion_timing", description=__doc__.split("\n")[0])
    p.add_argument("--duration-s", type=float, default=20.0, help="real-time run length")
    p.add_argument("--rate-hz", type=float, default=25.0, help="gimbal setpoint rate")
    p.add_argument("--fps", type=float, default=10.0)
    p.add_argument("--width-px", type=int, default=640)
    p.add_argument("--height-px", type=int, default=360)
    p.add_argument("--seed", type=int, default=3)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    world = generate_world(args.seed, "street")
    truth = simulate_truth(world, max(args.duration_s, 30.0) + 2.0, 50.0, args.seed)
    assets = WorldAssets(world)

    rt = realtime(world, truth, assets, args.duration_s, args.rate_hz, args.width_px, args.height_px, args.fps)
    print(f"\n== Real time: {args.duration_s:.0f} s, setpoints at {args.rate_hz:.0f} Hz, vision "
          f"{args.width_px}x{args.height_px} at {args.fps:.0f} fps (ArUco), fake autopilot over UDP ==")
    print(f"{'quantity':<34}{'value':>12}")
    for key, label, fmt in (("setpoints", "setpoints sent (after 2 s)", "{:.0f}"),
                            ("interval_p50_ms", "setpoint interval p50 (ms)", "{:.1f}"),
                            ("jitter_p99_ms", "interval jitter p99 (ms)", "{:.1f}"),
                            ("jitter_max_ms", "interval jitter max (ms)", "{:.1f}"),
                            ("latency_p50_ms", "frame-to-setpoint latency p50 (ms)", "{:.1f}"),
                            ("latency_p95_ms", "frame-to-setpoint latency p95 (ms)", "{:.1f}"),
                            ("frames", "frames processed", "{:.0f}"), ("detections", "detections", "{:.0f}"),
                            ("pixel_p95_px", "detection px error p95 (after 3 s)", "{:.1f}"),
                            ("kp_per_s", "kp after the loop-delay bound (1/s)", "{:.2f}")):
        print(f"{label:<34}{fmt.format(rt[key]):>12}")

    n = CompanionConfig().noise
    sensor_errors = (math.radians(n.sigma_pitch_deg), math.radians(n.sigma_yaw_deg), n.sigma_height_m)
    pos = positions(world, truth, assets, 30.0, 6.0, n.sigma_partner_position_m, sensor_errors)
    cfg = pos["cfg"]
    h = 50.0 - cfg.tracker.target_height_m
    dep = pos["depression_rad"]
    row = eq16_sensitivity_table(h, [dep], math.radians(n.sigma_pitch_deg), math.radians(n.sigma_yaw_deg),
                                 n.sigma_height_m)[0]
    lat_p50 = _pct(pos["latency_s"], 50)
    # timing: the gimbal status nearest a frame is up to half a 20 Hz period away (uniform, sigma 14 ms);
    # during that time the relative geometry moves by v_rel * dt
    sigma_t_s = (1.0 / cfg.streams.gimbal_device_attitude_status_hz) / math.sqrt(12.0)
    err_latency = pos["v_rel_rms_mps"] * sigma_t_s
    budget = [("gimbal pitch noise", f"{n.sigma_pitch_deg:.2f} deg", row["err_from_pitch_m"]),
              ("gimbal yaw noise", f"{n.sigma_yaw_deg:.2f} deg", row["err_from_yaw_m"]),
              ("height error", f"{n.sigma_height_m:.2f} m", row["err_from_height_m"]),
              ("ground unit position", f"{n.sigma_partner_position_m:.2f} m", n.sigma_partner_position_m),
              (f"latency (v_rel x {sigma_t_s * 1e3:.0f} ms timing)", f"{pos['v_rel_rms_mps']:.2f} m/s", err_latency)]
    total = math.sqrt(sum(e * e for _, _, e in budget))
    err = pos["err"]
    print(f"\n== Position: UAV from the ground unit (Eq. 16-18), 50 m, street preset, GPS denied, "
          f"{pos['fixes']} looks; median depression {math.degrees(dep):.1f} deg, range {pos['range_m']:.1f} m ==")
    print("   simulated errors: gimbal pitch/yaw and rangefinder with the config's sigmas (Gauss-Markov, 5 s), "
          "FOLLOW_TARGET white noise")
    print(f"{'error source (1 sigma)':<36}{'input':>12}{'horizontal error (m)':>24}")
    for name, inp, e in budget:
        print(f"{name:<36}{inp:>12}{e:>24.2f}")
    print(f"{'total per look (RSS, Eq. 16 sensitivity)':<48}{total:>24.2f}")
    print(f"{'measured GPS_INPUT error, median':<48}{float(np.median(err)):>24.2f}")
    print(f"{'measured GPS_INPUT error, p95':<48}{_pct(err, 95):>24.2f}")
    print(f"{'(EKF averages ~10 looks/s, so median < per-look budget)':<48}")
    print(f"{'tracking: true pixel error p95 (px, of 640)':<48}{_pct(pos['pixel'], 95):>24.1f}")
    print(f"\n== Eq. 16 per-look error at h = {h:.1f} m by depression (same sigmas; the simulator flies near "
          "nadir) ==")
    print(f"{'depression (deg)':>16}{'range (m)':>11}{'pitch (m)':>11}{'yaw (m)':>10}{'height (m)':>12}"
          f"{'+ partner, RSS (m)':>20}")
    deps = [math.radians(d) for d in (30.0, 45.0, 60.0, 75.0)] + [dep]
    for r in eq16_sensitivity_table(h, deps, math.radians(n.sigma_pitch_deg), math.radians(n.sigma_yaw_deg),
                                    n.sigma_height_m):
        tot = math.hypot(r["total_m"], n.sigma_partner_position_m)
        print(f"{math.degrees(r['depression_rad']):>16.1f}{r['range_m']:>11.1f}{r['err_from_pitch_m']:>11.2f}"
              f"{r['err_from_yaw_m']:>10.2f}{r['err_from_height_m']:>12.2f}{tot:>20.2f}")
    print(f"{'sim frame-to-setpoint latency p50 (ms)':<48}{lat_p50 * 1e3:>24.1f}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
