"""Scene recognition latency vs database size, fast path vs exhaustive baseline.

    python -m benchmarks.scenedb_latency [--quick] [--sizes 100 1000 10000] [--queries 100]

Databases are synthesised (:mod:`sitl.synthetic_scenes`: facades with 1-3 signs) and cached in
``--cache-dir`` so reruns skip the build. Queries are 640x480 re-photographs of database scenes
(random perspective, scale, rotation, brightness, blur, noise). Per size it prints p50/p95
latency and the share of correct fixes for

* ``fast``: RootSIFT + VLAD shortlist (top-k) + ratio test + MAGSAC on the shortlist only;
* ``exhaustive``: the paper-style baseline - the same frame matched against every scene
  (``shortlist_k=None``), measured on fewer queries (it is slow by design);

and the on-disk size per scene. Not a test: no assertions, just a table.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

import numpy as np

from shared.scenedb.build import BuildConfig, FeatureSpec, PhotoSpec, build_database
from shared.scenedb.recognise import Recogniser, RecogniserConfig
from shared.scenedb.store import SceneDatabase
from shared.scenedb.threads import limit_blas_threads
from sitl.synthetic_scenes import render_scene, render_view

SEED0 = 100_000


def _lat(i: int) -> float:
    return 40.0 + 0.0005 * (i % 1000)


def _lon(i: int) -> float:
    return 10.0 + 0.0007 * (i // 1000)


def _specs(n: int) -> list[PhotoSpec]:
    """Specs whose images are rendered on demand during the build (10 000 images would not fit
    in memory); the boxes come from one throw-away render (a few ms each)."""
    out = []
    for i in range(n):
        boxes = render_scene(SEED0 + i, n_signs=1 + i % 3).boxes_px
        out.append(
            PhotoSpec(
                lambda i=i: render_scene(SEED0 + i, n_signs=1 + i % 3).image_bgr,
                f"s{i}",
                _lat(i),
                _lon(i),
                None,
                tuple(FeatureSpec(b) for b in boxes),
                name=f"s{i}",
            )
        )
    return out


def ensure_db(n: int, cache_dir: Path, config: BuildConfig) -> tuple[Path, float | None]:
    path = cache_dir / f"synthetic_{n}_boxfeat.sqlite"  # box-feature layout (issue 4, second pass)
    if path.is_file():
        return path, None
    t0 = time.perf_counter()
    build_database(_specs(n), path, config, progress=True)
    return path, time.perf_counter() - t0


def run_queries(rec: Recogniser, n_scenes: int, n_queries: int, seed: int) -> tuple[np.ndarray, float, float]:
    rng = np.random.default_rng(seed)
    lat, correct, fixes = [], 0, 0
    for q in range(n_queries):
        i = int(rng.integers(0, n_scenes))
        frame, _ = render_view(render_scene(SEED0 + i, n_signs=1 + i % 3), seed + q)
        r = rec.recognise(frame)
        lat.append(r.latency_ms)
        fixes += r.fix
        correct += r.fix and r.scene_id == f"s{i}"
    return np.array(lat), correct / max(n_queries, 1), (correct / fixes if fixes else float("nan"))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.scenedb_latency",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--quick", action="store_true", help="small sizes (50, 200) and few queries")
    p.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10000])
    p.add_argument("--queries", type=int, default=100, help="queries per size for the fast path")
    p.add_argument(
        "--baseline-queries",
        type=int,
        nargs="+",
        default=[10, 5, 2],
        help="queries per size for the exhaustive baseline (one value per size, last repeats)",
    )
    p.add_argument("--top-k", type=int, default=RecogniserConfig.shortlist_k)
    p.add_argument(
        "--cache-dir", type=Path, default=Path(os.environ.get("TMPDIR", "/tmp")) / "scenefix_bench"
    )
    p.add_argument("--build-only", action="store_true",
                   help="build (or find) the cached databases and stop: time the queries in a later run")
    args = p.parse_args(argv)
    limit_blas_threads(1)
    logging.basicConfig(level=logging.WARNING)
    if args.quick:
        args.sizes, args.queries, args.baseline_queries = [50, 200], 30, [5, 3]
    args.cache_dir.mkdir(parents=True, exist_ok=True)
    import cv2

    print(
        f"scenefix scene recognition latency; OpenCV {cv2.__version__}, {cv2.getNumThreads()} threads, "
        f"{os.cpu_count()} CPUs; queries 640x480; top-k {args.top_k}"
    )
    if args.build_only:
        for n in args.sizes:
            path, build_s = ensure_db(n, args.cache_dir, BuildConfig())
            print(f"  {n} scenes: {path} ({'cached' if build_s is None else f'built in {build_s:.0f} s'})")
        return 0
    rows = []
    for j, n in enumerate(args.sizes):
        path, build_s = ensure_db(n, args.cache_dir, BuildConfig())
        with SceneDatabase(path) as db:
            summ = db.summary()
        fast = Recogniser(path, RecogniserConfig(shortlist_k=args.top_k))
        run_queries(fast, n, 3, seed=1)  # warm-up (SIFT objects, page cache)
        lat_f, acc_f, prec_f = run_queries(fast, n, args.queries, seed=10_000)
        nb = args.baseline_queries[min(j, len(args.baseline_queries) - 1)]
        exh = Recogniser(fast.db, RecogniserConfig(shortlist_k=None))
        lat_e, acc_e, prec_e = run_queries(exh, n, nb, seed=20_000)
        fast.close()
        rows.append((n, summ, build_s, lat_f, acc_f, prec_f, lat_e, acc_e, nb))
        print(
            f"  {n} scenes: fast p50 {np.median(lat_f):.1f} ms, exhaustive p50 {np.median(lat_e):.0f} ms",
            flush=True,
        )
    print()
    hdr = (
        f"{'scenes':>7} {'kB/scene':>9} {'build s':>8} | {'fast p50':>9} {'p95':>7} {'correct':>8} "
        f"{'precision':>9} | {'exhaustive p50':>14} {'p95':>8} {'correct':>8} {'n':>3} | {'speed-up':>8}"
    )
    print(hdr)
    print("-" * len(hdr))
    for n, summ, build_s, lat_f, acc_f, prec_f, lat_e, acc_e, nb in rows:
        print(
            f"{n:>7} {summ.bytes_per_scene / 1e3:>9.1f} {f'{build_s:.0f}' if build_s else 'cached':>8} | "
            f"{np.median(lat_f):>6.1f} ms {np.percentile(lat_f, 95):>4.0f} ms {100 * acc_f:>7.1f}% "
            f"{100 * prec_f:>8.1f}% | {np.median(lat_e):>11.0f} ms {np.percentile(lat_e, 95):>5.0f} ms "
            f"{100 * acc_e:>7.1f}% {nb:>3} | {np.median(lat_e) / np.median(lat_f):>7.0f}x"
        )
    if len(rows) > 1:
        base = np.median(rows[0][3])
        print()
        for n, *_rest in rows[1:]:
            lat_f = _rest[2]
            print(f"fast p50 at {n} scenes = {np.median(lat_f) / base:.2f} x the {rows[0][0]}-scene p50")
    print("\n(paper, exhaustive SIFT on a desktop GPU machine: 1.57 s per recognition)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
