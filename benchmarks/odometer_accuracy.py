"""The depth odometer's speeds against the truth (printed tables), the gyro's rotation and the depths
taken as exact (as before 2026-12-21) against their noise modelled (the default): the rotation corrected
by the image with the gyro's prior (``ekf.odometry_gyro_*``, the grid also searched at +-1 sigma of
pitch) and each point weighted by what its depth noise does to it (``scene.depth_sigma_at_1m_m``):

the street scenario's ground vehicle (simulator: frames rendered by ``sitl.render`` at the truth's
camera pose, the D435i's depth noise, the camera head panning at stops), 5 frames/s, the camera's IMU
simulated at 200 Hz with a gyro bias drawn at ``sitl.imu.ImuNoise``'s 0.002 rad/s (the scenario's own)
and at 0.01 rad/s (the D435i's BMI055 specifies +-0.017 rad/s uncalibrated). Per reading the truth is
the camera's mean velocity over the frame pair along (forward) and across (right) its mid-pair
boresight. Rows: the truth standing (the head may pan), below 1 m/s, from 1 m/s. Columns: readings
given / refused, the forward speed's mean error (its bias), rms, the share beyond twice the claimed
sigma, the share more than 0.5 m/s off, the lag-1 (0.2 s) autocorrelation of its error; the sideways
speed's bias, rms and share beyond twice its sigma; the time per reading as a ratio
to the exact one in the same run (the machine is shared). Both start the fit from standing and from the
grid's best minima (not switchable).

    python -m benchmarks.odometer_accuracy [--quick] [--duration-s S] [--seed N]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np


def frames(duration_s: float, seed: int, gyro_bias_sigma_rad_s: float, fps: float = 5.0):
    """(Frame, truth forward m/s, truth right m/s, standing) for consecutive frames of the street
    scenario; the first frame's truth is None."""
    from ground.camera import Frame, ImuSample
    from ground.sources import DEPTH_SCALE_M
    from sitl.assets import WorldAssets
    from sitl.imu import ImuNoise, simulate_imu
    from sitl.render import GROUND_INTRINSICS, apply_lighting, depth_to_z16
    from sitl.scenario import BASE_RATE_HZ, ScenarioConfig, ground_camera_pose, validate_config
    from sitl.survey import frame_rng
    from sitl.trajectory import simulate_truth

    world = validate_config(ScenarioConfig(out="unused", seed=seed, duration_s=duration_s))
    truth = simulate_truth(world, duration_s, ScenarioConfig.altitude_m, seed)
    imu = simulate_imu(truth.t_s, truth.ground_omega_body, truth.ground_f_body, np.random.default_rng([seed, 21]),
                       ImuNoise(gyro_bias_sigma_rad_s=gyro_bias_sigma_rad_s))
    assets = WorldAssets(world)
    step = int(round(BASE_RATE_HZ / fps))
    prev_k = None
    for fi, k in enumerate(range(0, len(truth.t_s), step)):
        pose = ground_camera_pose(truth, k)
        res = assets.ground_renderer.render(pose, GROUND_INTRINSICS)
        rng = frame_rng(seed, 1, fi)
        colour = apply_lighting(res.colour_bgr, "light", rng)
        depth = depth_to_z16(res.depth_m, rng)
        lo = 0 if prev_k is None else prev_k + 1
        samples = []
        for j in range(lo, k + 1):
            samples += [ImuSample(float(imu.t_s[j]), "accel", tuple(map(float, imu.accel_mps2[j]))),
                        ImuSample(float(imu.t_s[j]), "gyro", tuple(map(float, imu.gyro_rad_s[j])))]
        frame = Frame(float(truth.t_s[k]), colour, depth, DEPTH_SCALE_M, GROUND_INTRINSICS, tuple(samples))
        if prev_k is None:
            yield frame, None, None, None
        else:
            dt = float(truth.t_s[k] - truth.t_s[prev_k])
            v = (truth.ground_pos_enu[k, :2] - truth.ground_pos_enu[prev_k, :2]) / dt
            yaw = float(np.angle(np.mean(np.exp(1j * truth.ground_cam_yaw_rad[prev_k:k + 1]))))  # mid-pair
            fwd = float(v[0] * math.sin(yaw) + v[1] * math.cos(yaw))
            right = float(v[0] * math.cos(yaw) - v[1] * math.sin(yaw))
            yield frame, fwd, right, bool(np.hypot(*v) < 0.02)
        prev_k = k


def autocorr(x: np.ndarray, lag: int) -> float:
    """The sample autocorrelation of ``x`` at ``lag`` (NaN for too few)."""
    x = x - x.mean()
    return float(np.sum(x[lag:] * x[:-lag]) / np.sum(x * x)) if x.size > lag + 2 else math.nan


CLASSES = (("standing", lambda v: v < 0.02), ("< 1 m/s", lambda v: 0.02 <= v < 1.0),
           (">= 1 m/s", lambda v: v >= 1.0))
"""The truth's speed classes of the table's rows (standing: the head may pan)."""


def run(duration_s: float, seed: int, bias: float) -> dict:
    """{odometer: [(truth speed, forward error, its sigma, sideways error, its sigma) or None (refused)]},
    and the seconds spent per odometer."""
    from ground.odometry import DepthOdometer

    exact = DepthOdometer(gyro_bias_sigma_rad_s=0.0, gyro_time_sigma_s=0.0, depth_sigma_at_1m_m=0.0)
    modes = {"exact gyro+depth": exact, "noise modelled": DepthOdometer()}
    got: dict = {m: [] for m in modes}
    spent = {m: 0.0 for m in modes}
    for frame, fwd, right, _ in frames(duration_s, seed, bias):
        for m, odo in modes.items():
            t0 = time.perf_counter()
            out = odo.process(frame)
            spent[m] += time.perf_counter() - t0
            if fwd is None:
                continue
            speed = math.hypot(fwd, right)
            got[m].append((speed, None) if out is None else
                          (speed, (out.speed_mps - fwd, out.sigma_mps, out.lateral_mps - right, out.sigma_lateral_mps)))
    return got, spent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.odometer_accuracy", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="40 s of the scenario instead of 120 s")
    p.add_argument("--duration-s", type=float, default=None)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    duration = args.duration_s or (40.0 if args.quick else 120.0)
    print(f"street scenario seed {args.seed}, {duration:g} s, 5 frames/s (simulator-rendered frames)")
    hdr = (f"{'gyro bias':>9} {'odometer':<16} {'truth':<9} {'n':>4} {'refused':>7} {'fwd bias':>8} {'rms':>5} "
           f"{'>2 sig':>6} {'>0.5':>5} {'ac 0.2s':>7} | {'side bias':>9} {'rms':>5} {'>2 sig':>6} | {'time':>5}")
    print(hdr)
    print("-" * len(hdr))
    for bias in (0.002, 0.01):
        got, spent = run(duration, args.seed, bias)
        base = spent["exact gyro+depth"]
        for m, readings in got.items():
            for name, inside in CLASSES:
                sel = [r for s, r in readings if inside(s)]
                r = [x for x in sel if x is not None]
                if not r:
                    continue
                e, s, el, sl = (np.array(c) for c in zip(*r, strict=True))
                rms, out2, gross = np.sqrt(np.mean(e * e)), np.mean(np.abs(e) > 2 * s), np.mean(np.abs(e) > 0.5)
                side_rms, side_out2 = np.sqrt(np.mean(el * el)), np.mean(np.abs(el) > 2 * sl)
                print(f"{bias:>7.3f}/s {m:<16} {name:<9} {len(r):>4} {len(sel) - len(r):>7} {e.mean():>+8.3f} "
                      f"{rms:>5.3f} {out2:>6.1%} {gross:>5.1%} {autocorr(e, 1):>7.2f} | {el.mean():>+9.3f} "
                      f"{side_rms:>5.3f} {side_out2:>6.1%} | {spent[m] / base:>4.2f}x")
    print("m/s; '>0.5': readings more than 0.5 m/s off; 'ac 0.2s': the error's autocorrelation at the next reading "
          "(of the class, in order); time: all readings, to the exact one's at the same bias")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
