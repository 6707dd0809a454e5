"""City scale (issue 26): build throughput on Dask workers, retrieval at 1 000 / 10 000 / 100 000
scenes (exact scan against FAISS HNSW, in one run), memory of a vehicle's tile window.

    python -m benchmarks.scenedb_cityscale [--photos 120] [--sizes 1000 10000 100000] [--tile-photos 600]

* **Build**: ``--photos`` synthetic survey photos (``sitl.synthetic_scenes``, 640x480, 1-3 signs,
  written to disk first) extracted in this process, then on a ``dask.distributed`` LocalCluster
  of 1 and of 2 worker processes (the cluster's start-up timed apart). Photos per second.
* **Retrieval**: the global descriptors of the cached synthetic databases of
  ``benchmarks.scenedb_latency`` (``$TMPDIR/scenefix_bench``; built there when missing) and, above
  the largest one, stand-ins: the normalised sum of two random real descriptors plus noise (the
  photos that would make them are not rendered: ~90 000 renders are hours here), so the index holds
  N descriptors, each between two real scenes: harder than real distinct scenes. Queries: VLADs of re-photographs of
  database scenes (the latency benchmark's views). Per size: p50 / p95 search time, recall@6 of
  HNSW against the exact scan's top 6, and the share of queries whose own scene is in the top 6
  (what the verification then needs). The end-to-end fix latency at 1 000 / 10 000 scenes is the
  latency benchmark's; at 100 000 it is not measured here (it needs ~90 000 more rendered photos).
* **Tile window**: a tiled database of ``--tile-photos`` photos (0.002 deg tiles), resident memory
  of a :class:`~shared.scenedb.tiles.TiledRecogniser` holding the tiles within 300 m against one
  holding every tile (fresh processes would be cleaner; the numbers are RSS deltas in one).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.scenedb_latency import SEED0, _lat, _lon, ensure_db
from shared.scenedb.build import BuildConfig, FeatureSpec, PhotoSpec
from shared.scenedb.features import extract_gray
from shared.scenedb.images import load_gray
from shared.scenedb.parallel import dask_client, extract_photos
from shared.scenedb.recognise import Recogniser
from shared.scenedb.retrieval import GlobalIndex, project, vlad
from shared.scenedb.store import SceneDatabase
from shared.scenedb.threads import limit_blas_threads
from sitl.synthetic_scenes import render_scene, render_view


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def survey_photos(n: int, folder: Path) -> list[PhotoSpec]:
    out = []
    for i in range(n):
        s = render_scene(SEED0 + i, n_signs=1 + i % 3)
        path = folder / f"s{i:05d}.png"
        if not path.exists():
            cv2.imwrite(str(path), s.image_bgr)
        out.append(PhotoSpec(str(path), f"s{i}", _lat(i), _lon(i), None, tuple(FeatureSpec(b) for b in s.boxes_px),
                             name=path.name))
    return out


def bench_build(photos: list[PhotoSpec]) -> list[tuple[str, float, float]]:
    cfg = BuildConfig()
    rows = []
    t0 = time.perf_counter()
    extract_photos(photos, cfg)
    rows.append(("in this process", 0.0, len(photos) / (time.perf_counter() - t0)))
    for workers in (1, 2):
        t0 = time.perf_counter()
        with dask_client(workers=workers) as client:
            t1 = time.perf_counter()
            extract_photos(photos, cfg, client)
            rows.append((f"LocalCluster, {workers} worker(s)", t1 - t0, len(photos) / (time.perf_counter() - t1)))
    return rows


def query_vlads(db: SceneDatabase, n_scenes: int, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    cfg = BuildConfig().features
    out, truth = [], []
    for q in range(n):
        i = int(rng.integers(0, n_scenes))
        frame, _ = render_view(render_scene(SEED0 + i, n_signs=1 + i % 3), seed + q)
        f = extract_gray(load_gray(frame), cfg)
        out.append(project(vlad(f.root_sift(), db.vocabulary), db.pca_mean, db.pca_components))
        truth.append(i)
    return np.stack(out), np.array(truth)


def distractors(matrix: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` stand-in global descriptors: the normalised sum of two random real ones plus noise of
    the real ones' per-dimension spread (see the module docstring). Each lies between two real
    scenes, so they crowd the real ones: a harder index than n real scenes would be."""
    rng = np.random.default_rng(seed)
    sd = matrix.std(axis=0, keepdims=True)
    out = np.empty((n, matrix.shape[1]), np.float32)
    for k in range(0, n, 8192):
        m = min(8192, n - k)
        a, b = rng.integers(0, len(matrix), m), rng.integers(0, len(matrix), m)
        x = matrix[a] + matrix[b] + 0.5 * sd * rng.standard_normal((m, matrix.shape[1])).astype(np.float32)
        out[k:k + m] = x / np.linalg.norm(x, axis=1, keepdims=True)
    return out


def bench_retrieval(sizes: list[int], cache: Path, n_queries: int) -> list[dict]:
    # the real databases: those the latency benchmark has cached (the 1 000 one built if missing;
    # a 10 000 one takes 30-60 min here: python -m benchmarks.scenedb_latency --build-only)
    built = [n for n in sorted({min(s, 10_000) for s in sizes})
             if n == min(sizes) or (cache / f"synthetic_{n}_boxfeat.sqlite").is_file()]
    dbs = {n: ensure_db(n, cache, BuildConfig())[0] for n in built}
    rows = []
    for n in sizes:
        base_n = max(b for b in built if b <= n)
        with SceneDatabase(dbs[base_n]) as db:
            matrix = db.global_matrix
            if n > base_n:
                t0 = time.perf_counter()
                extra = distractors(matrix, n - base_n, seed=n)
                print(f"  {n}: {n - base_n} distractors in {time.perf_counter() - t0:.0f} s", flush=True)
                matrix = np.concatenate([matrix, extra])
            q, truth = query_vlads(db, base_n, n_queries, seed=7_000 + n)
        exact = GlobalIndex(matrix, faiss_min_photos=10**12)
        hnsw = GlobalIndex(matrix, faiss_min_photos=0)
        res = {"scenes": n}
        for name, index in (("exact", exact), ("hnsw", hnsw)):
            lat, top = [], []
            for v in q:
                t0 = time.perf_counter()
                idx, _ = index.search(v, 6)
                lat.append((time.perf_counter() - t0) * 1000.0)
                top.append(idx)
            res[name] = {"p50_ms": float(np.median(lat)), "p95_ms": float(np.percentile(lat, 95)),
                         "own_scene_in_top6": float(np.mean([t in set(x.tolist()) for t, x in zip(truth, top,
                                                                                                strict=True)]))}
            res[f"{name}_top"] = top
        res["hnsw_recall_at_6"] = float(np.mean([len(set(a.tolist()) & set(b.tolist())) / 6.0
                                                 for a, b in zip(res["exact_top"], res["hnsw_top"], strict=True)]))
        del res["exact_top"], res["hnsw_top"]
        rows.append(res)
        print(f"  {n}: {res}", flush=True)
    return rows


def bench_window(photos: list[PhotoSpec], work: Path) -> tuple[float, float, int, int]:
    from shared.scenedb.tiles import TiledRecogniser, build_tiled

    with dask_client(workers=2) as client:
        rep = extract_photos(photos, BuildConfig(), client)
    cat = build_tiled(photos, rep.extracts, work / "tiled", tile_deg=0.002)
    r0 = rss_mb()
    win = TiledRecogniser(work / "tiled", 300.0, Recogniser, start_latlon=(_lat(0), _lon(0)))
    win.recognise(render_view(render_scene(SEED0, n_signs=1), 3)[0])
    r_win = rss_mb() - r0
    n_win = len(win.window.tiles)
    win.close()
    r1 = rss_mb()
    with Recogniser(work / "tiled") as every:
        every.recognise(render_view(render_scene(SEED0, n_signs=1), 3)[0])
        r_all = rss_mb() - r1
    return r_win, r_all, n_win, len(cat.tiles)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.scenedb_cityscale", description=__doc__.split("\n")[0])
    p.add_argument("--photos", type=int, default=120, help="photos for the build throughput")
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    p.add_argument("--queries", type=int, default=100)
    p.add_argument("--tile-photos", type=int, default=600, help="photos of the tiled database (0 = skip)")
    p.add_argument("--cache-dir", type=Path, default=Path(os.environ.get("TMPDIR", "/tmp")) / "scenefix_bench")
    args = p.parse_args(argv)
    limit_blas_threads(1)
    args.cache_dir.mkdir(parents=True, exist_ok=True)
    print(f"scenefix city scale; {os.cpu_count()} CPUs; OpenCV {cv2.__version__}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        photos = survey_photos(max(args.photos, args.tile_photos), work)
        rows = bench_build(photos[: args.photos])
        print(f"\nbuild throughput, {args.photos} photos (640x480, 1-3 signs each):")
        print("| extraction | cluster start | photos / s |\n|---|---:|---:|")
        for name, start, rate in rows:
            print(f"| {name} | {start:.1f} s | {rate:.1f} |")
        ret = bench_retrieval(args.sizes, args.cache_dir, args.queries)
        print(f"\nretrieval, {args.queries} queries per size (top 6):")
        print("| scenes | exact p50 / p95 | own scene in top 6 (exact) | HNSW p50 / p95 | own scene in top 6 (HNSW) | "
              "HNSW recall@6 vs exact |\n|---:|---|---:|---|---:|---:|")
        for r in ret:
            e, h = r["exact"], r["hnsw"]
            print(f"| {r['scenes']} | {e['p50_ms']:.2f} / {e['p95_ms']:.2f} ms | "
                  f"{100 * e['own_scene_in_top6']:.0f} % | {h['p50_ms']:.2f} / {h['p95_ms']:.2f} ms | "
                  f"{100 * h['own_scene_in_top6']:.0f} % | {100 * r['hnsw_recall_at_6']:.1f} % |")
        if args.tile_photos:
            r_win, r_all, n_win, n_tiles = bench_window(photos[: args.tile_photos], work)
            print(f"\ntile window: {args.tile_photos} photos in {n_tiles} tiles; resident memory after the first "
                  f"frame: window of {n_win} tile(s) within 300 m {r_win:.0f} MB, every tile {r_all:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
