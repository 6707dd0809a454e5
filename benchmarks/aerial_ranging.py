"""Aerial ranging of signs by their size (Eq. 9-10) against the simulator's truth.

    python -m benchmarks.aerial_ranging [--quick] [--seed 0] [--heights 25,30,40,50] [--duration-s 60]

1. Visibility: at each UAV height, how the scene's signs look in the UAV frames of the scenario
   (1280 x 720, gimbal on the ground vehicle): views with >= 1500 visible sign pixels, views
   passing the detector's label rule (shorter box side >= 24 px, fill >= 50 %), their depression
   angle and azimuth off the sign's normal.
2. Sizes (Eq. 9): the ground survey with the D435 depth model -> each sign's width / height /
   normal vs the world's.
3. Closed loop: the real companion against the fake autopilot + gimbal over UDP on a simulated
   clock, ``[aerial] enabled`` with the aerial database of that height, GPS denied from the start and
   the ground unit's FOLLOW_TARGET ignored (another sysid): aerial signs are the UAV's only
   position source. Per fix: range error (median, p95, bias by method: ``normal`` = foreshortening
   corrected with the stored normal, ``less_foreshortened`` = without), horizontal error of the
   UAV position (median, p95), normalised error (error / reported 1-sigma), frames with a fix;
   and the GPS_INPUT the autopilot took as a fix (fix_type >= 3) while positioned from signs.

Printed tables only: no thresholds asserted here (tests do that with margins).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from shared.geometry.geodesy import geodetic_from_ned, ned_from_enu, ned_from_geodetic
from sitl.aerial_survey import build_survey_databases, scenes_near
from sitl.assets import SIGN_ID0, TREE_ID0, WorldAssets
from sitl.closed_loop import start_closed_loop
from sitl.render import uav_intrinsics
from sitl.scenario import track_with_gimbal, uav_camera_pose
from sitl.survey import visible_boxes
from sitl.trajectory import simulate_truth
from sitl.world import generate_world

WIDTH_PX, HEIGHT_PX = 1280, 720
DENIED_FROM_S = 0.0


def _pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float("nan")


def visibility(world, assets, height_m: float, duration_s: float, seed: int) -> dict:
    truth = simulate_truth(world, duration_s, height_m, seed)
    track_with_gimbal(truth)
    intr = uav_intrinsics(WIDTH_PX, HEIGHT_PX)
    n_frames = big = label = 0
    deps, offs = [], []
    for k in range(0, len(truth.t_s), 100):  # 2 frames/s
        pose = uav_camera_pose(truth, k)
        res = assets.uav_renderer.render(pose, intr, [], want_depth=False)
        n_frames += 1
        for pid, (b, cnt) in visible_boxes(res.ids, SIGN_ID0, TREE_ID0, 60).items():
            bw, bh = b[2] - b[0], b[3] - b[1]
            if min(bw, bh) >= 24 and cnt >= 0.5 * bw * bh:
                label += 1
            if cnt >= 1500:
                big += 1
                s = world.sign_by_id(assets.id_info[pid][1])
                d = np.array(s["centre_enu_m"]) - pose.position_enu_m
                d /= np.linalg.norm(d)
                deps.append(math.degrees(math.asin(-d[2])))
                n = np.array(s["normal_enu"])
                offs.append(math.degrees(math.acos(np.clip(-(d[:2] @ n[:2]) / np.linalg.norm(d[:2]), -1, 1))))
    return {"frames": n_frames, "views_1500px": big, "label_rule": label,
            "depression_deg": float(np.median(deps)) if deps else float("nan"),
            "off_normal_deg": float(np.median(offs)) if offs else float("nan")}


def sizes_table(world, ground_db: Path) -> dict:
    from shared.scenedb.store import SceneDatabase

    with SceneDatabase(ground_db, cache_photos=0) as db:
        by_id = db.features_by_id()
    rows = []
    for fid, f in by_id.items():
        if not f.has_size:
            continue
        s = world.sign_by_id(fid)
        nerr = float("nan")
        if f.normal_enu is not None:
            nerr = math.degrees(math.acos(min(1.0, abs(float(np.dot(f.normal_enu, s["normal_enu"]))))))
        rows.append((f.size_source, f.width_m / s["width_m"] - 1, f.height_m / s["height_m"] - 1, nerr))
    dep = [r for r in rows if r[0] == "depth"]
    return {"sized": len(rows), "by_depth": len(dep),
            "width_err_med_pct": 100 * float(np.median([abs(r[1]) for r in dep])) if dep else float("nan"),
            "width_err_max_pct": 100 * float(np.max([abs(r[1]) for r in dep])) if dep else float("nan"),
            "height_err_med_pct": 100 * float(np.median([abs(r[2]) for r in dep])) if dep else float("nan"),
            "height_err_max_pct": 100 * float(np.max([abs(r[2]) for r in dep])) if dep else float("nan"),
            "normal_err_med_deg": float(np.nanmedian([r[3] for r in dep])) if dep else float("nan")}


def closed_loop(world, assets, height_m: float, duration_s: float, seed: int, work: Path) -> dict:
    truth = simulate_truth(world, duration_s + 2.0, height_m, seed)
    ids = scenes_near(world, truth.ground_pos_enu[:, :2], 60.0)
    t0 = time.perf_counter()
    ground_db, aerial_db = build_survey_databases(world, assets, work / f"h{height_m:g}", height_m,
                                                  uav_intrinsics(WIDTH_PX, HEIGHT_PX), ids)
    t_build = time.perf_counter() - t0
    size = sizes_table(world, ground_db)
    run = start_closed_loop(world, truth, assets, overrides=[
        "aerial.enabled=true", f'aerial.database="{aerial_db}"', "aerial.rate_hz=1.0"],
        gps_denied_windows_s=[(DENIED_FROM_S, 1e9)], fps=5.0, width_px=WIDTH_PX, height_px=HEIGHT_PX,
        ground_sysid=9, seed=seed)
    t0 = time.perf_counter()
    try:
        run.run_until(duration_s)
        t_loop = time.perf_counter() - t0
        solver = run.app.solver
        rng_err, rel_err, h_err, norm_err, methods, rel_naive = [], [], [], [], [], []
        for r in solver.aerial_fixes:
            k = run.ap.index(r.t_s)
            cam_true = truth.uav_pos_enu[k]
            s = world.sign_by_id(r.feature_id)
            true_range = float(np.linalg.norm(np.array(s["centre_enu_m"]) - cam_true))
            rng_err.append(r.fix.range_m - true_range)
            rel_err.append(r.fix.range_m / true_range - 1.0)
            methods.append(r.fix.method)
            rel_naive.append(r.fix.range_less_foreshortened_m / true_range - 1.0)
            lat, lon, alt = geodetic_from_ned(r.fix.camera_ned_m, solver.origin)
            p = ned_from_geodetic(lat, lon, alt, world.origin)
            e = p - ned_from_enu(cam_true)
            h_err.append(math.hypot(e[0], e[1]))
            norm_err.append(math.hypot(e[0], e[1]) / max(r.fix.sigma_horizontal_m, 1e-6))
        frames_with_fix = len({round(r.t_s, 3) for r in solver.aerial_fixes})
        gps = []
        for m in run.ap.received["GPS_INPUT"]:
            if m["t_s"] < DENIED_FROM_S + 1.0 or m.get("fix_type", 0) < 3:
                continue
            k = run.ap.index(m["t_s"])
            p = ned_from_geodetic(m["lat"] * 1e-7, m["lon"] * 1e-7, world.origin.alt_m, world.origin)
            tru = ned_from_enu(truth.uav_pos_enu[k])
            gps.append(math.hypot(p[0] - tru[0], p[1] - tru[1]))
        n_denied_msgs = sum(1 for m in run.ap.received["GPS_INPUT"] if m["t_s"] >= DENIED_FROM_S + 1.0)
        out = {"aerial_frames": solver.aerial_counts["frames"], "frames_with_fix": frames_with_fix,
               "fixes": len(rng_err), "fused": solver.aerial_counts["fused"], "counts": dict(solver.aerial_counts),
               "recogniser": dict(run.app.aerial.counts), "build_s": t_build, "loop_s": t_loop, **size}
        rng_err, rel_err, h_err, norm_err = map(np.asarray, (rng_err, rel_err, h_err, norm_err))
        methods = np.asarray(methods)
        out.update(range_abs_med_m=float(np.median(np.abs(rng_err))) if len(rng_err) else float("nan"),
                   range_abs_p95_m=_pct(np.abs(rng_err), 95),
                   h_err_med_m=float(np.median(h_err)) if len(h_err) else float("nan"),
                   h_err_p95_m=_pct(h_err, 95), norm_err_p95=_pct(norm_err, 95))
        for meth in ("normal", "less_foreshortened"):
            sel = methods == meth
            out[f"bias_{meth}_pct"] = 100 * float(np.median(rel_err[sel])) if sel.any() else float("nan")
            out[f"n_{meth}"] = int(sel.sum())
        # the same fixes without the stored normal (Eq. 10 on the less foreshortened dimension)
        naive = np.asarray(rel_naive)
        out["bias_without_normal_pct"] = 100 * float(np.median(naive)) if len(naive) else float("nan")
        out["abs_without_normal_p95_pct"] = 100 * _pct(np.abs(naive), 95)
        out.update(gps_fix_msgs=len(gps), gps_denied_msgs=n_denied_msgs,
                   gps_med_m=float(np.median(gps)) if gps else float("nan"), gps_p95_m=_pct(gps, 95))
        return out
    finally:
        run.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.aerial_ranging", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="heights 30 and 50 m, 20 s of closed loop")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--heights", default=None, help="comma-separated UAV heights, m (default 25,30,40,50)")
    p.add_argument("--duration-s", type=float, default=None, help="closed-loop length, s (default 60; quick 20)")
    args = p.parse_args(argv)
    heights = [float(h) for h in (args.heights or ("30,50" if args.quick else "25,30,40,50")).split(",")]
    duration = args.duration_s or (20.0 if args.quick else 60.0)
    world = generate_world(args.seed, "street")
    assets = WorldAssets(world)
    print(f"# aerial ranging of signs (Eq. 9-10), seed {args.seed}, UAV camera {WIDTH_PX}x{HEIGHT_PX} hfov 70 deg; "
          f"tallest building {world.tallest_building_m:.1f} m (the UAV view is a flat city: roofs do not hide signs)")
    print("\n## visibility of signs in the UAV frames (2 frames/s over the closed-loop duration)")
    print("| height m | frames | sign views >= 1500 px | label-rule views | depression deg (med) | off normal deg |")
    print("|---|---|---|---|---|---|")
    for h in heights:
        v = visibility(world, assets, h, duration, args.seed)
        print(f"| {h:g} | {v['frames']} | {v['views_1500px']} | {v['label_rule']} | {v['depression_deg']:.0f} | "
              f"{v['off_normal_deg']:.0f} |", flush=True)
    print("\n## closed loop: aerial signs the only UAV position source (GPS denied from the start, ground unit "
          f"ignored) ({duration:g} s, frames 5/s, aerial recognition 1/s)")
    print("| height m | frames tried | frames with a fix | fixes (fused) | range abs err med / p95 m | bias % "
          "(n with normal, n without) | same fixes without the normal: bias / abs p95 % | UAV horiz err med / p95 m "
          "| err/sigma p95 | GPS_INPUT fix_type>=3 (of sent) med / p95 m |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    details = []
    with tempfile.TemporaryDirectory(prefix="aerial_bench_") as tmp:
        for h in heights:
            r = closed_loop(world, assets, h, duration, args.seed, Path(tmp))
            details.append((h, r))
            print(f"| {h:g} | {r['aerial_frames']} | {r['frames_with_fix']} | {r['fixes']} ({r['fused']}) | "
                  f"{r['range_abs_med_m']:.2f} / {r['range_abs_p95_m']:.2f} | {r['bias_normal_pct']:+.1f} / "
                  f"{r['bias_less_foreshortened_pct']:+.1f} ({r['n_normal']}, {r['n_less_foreshortened']}) | "
                  f"{r['bias_without_normal_pct']:+.1f} / {r['abs_without_normal_p95_pct']:.1f} | "
                  f"{r['h_err_med_m']:.2f} / {r['h_err_p95_m']:.2f} | {r['norm_err_p95']:.2f} | "
                  f"{r['gps_fix_msgs']} ({r['gps_denied_msgs']}) {r['gps_med_m']:.2f} / {r['gps_p95_m']:.2f} |",
                  flush=True)
    print("\n## sizes by Eq. 9 (ground survey with the D435 depth model; signs sized by depth)")
    print("| height m | sized (by depth) | width err med / max % | height err med / max % | normal err med deg |")
    print("|---|---|---|---|---|")
    for h, r in details:
        print(f"| {h:g} | {r['sized']} ({r['by_depth']}) | {r['width_err_med_pct']:.1f} / "
              f"{r['width_err_max_pct']:.1f} | {r['height_err_med_pct']:.1f} / {r['height_err_max_pct']:.1f} | "
              f"{r['normal_err_med_deg']:.1f} |")
    print("\n## why frames gave no fix (recogniser and gate counters)")
    for h, r in details:
        print(f"- {h:g} m: recogniser {r['recogniser']}; solver {r['counts']}; build {r['build_s']:.0f} s, "
              f"loop {r['loop_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
