"""Rendering speed of the synthetic world: ``python -m benchmarks.sitl_render``.

Prints frames per second for the ground camera (640 x 480, colour + depth) and the UAV camera
(1280 x 720), for the render alone and for the full per-frame work of ``scenefix-sitl scenario``
(render + lighting/noise + depth noise + encoding), over poses along a real scenario trajectory.
"""

from __future__ import annotations

import argparse
import time

import cv2

from sitl.assets import WorldAssets
from sitl.render import GROUND_INTRINSICS, apply_lighting, depth_to_z16, uav_intrinsics
from sitl.scenario import ground_camera_pose, track_with_gimbal, uav_camera_pose
from sitl.survey import JPEG_PARAMS, PNG_PARAMS
from sitl.trajectory import simulate_truth
from sitl.world import generate_world


def _fps(fn, poses) -> float:
    fn(poses[0])  # warm-up (caches)
    t0 = time.perf_counter()
    for p in poses:
        fn(p)
    return len(poses) / (time.perf_counter() - t0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=60, help="frames per measurement (default 60)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    import numpy as np

    t0 = time.perf_counter()
    world = generate_world(args.seed, "street")
    truth = simulate_truth(world, 60.0, 50.0, args.seed)
    track_with_gimbal(truth)
    assets = WorldAssets(world)
    setup_s = time.perf_counter() - t0
    idx = np.linspace(0, len(truth.t_s) - 1, args.frames).astype(int)
    g_poses = [ground_camera_pose(truth, int(k)) for k in idx]
    u_items = [(uav_camera_pose(truth, int(k)), assets.vehicle_planes(truth.ground_pos_enu[k], truth.ground_yaw_rad[k]))
               for k in idx]
    uav = uav_intrinsics(1280, 720)
    rng = np.random.default_rng(0)

    def ground_render(p):
        return assets.ground_renderer.render(p, GROUND_INTRINSICS)

    def ground_full(p):
        r = ground_render(p)
        cv2.imencode(".jpg", apply_lighting(r.colour_bgr, "light", rng), JPEG_PARAMS)
        cv2.imencode(".png", depth_to_z16(r.depth_m, rng), PNG_PARAMS)

    def uav_render(item):
        pose, vp = item
        return assets.uav_renderer.render(pose, uav, vp, want_depth=False)

    def uav_full(item):
        r = uav_render(item)
        cv2.imencode(".jpg", apply_lighting(r.colour_bgr, "light", rng), JPEG_PARAMS)

    rows = [
        ("ground 640x480", "render (colour + depth + ids)", _fps(ground_render, g_poses)),
        ("ground 640x480", "render + noise + JPEG + depth PNG", _fps(ground_full, g_poses)),
        ("UAV 1280x720", "render (colour + ids)", _fps(uav_render, u_items)),
        ("UAV 1280x720", "render + noise + JPEG", _fps(uav_full, u_items)),
    ]
    print(f"scenefix-sitl render benchmark: {args.frames} frames per row, world seed {args.seed}, "
          f"cv2 threads {cv2.getNumThreads()}, setup {setup_s:.1f} s (world + truth + textures)")
    print(f"{'camera':<16} {'work':<36} {'frames/s':>9}")
    print("-" * 63)
    for cam, work, fps in rows:
        print(f"{cam:<16} {work:<36} {fps:9.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
