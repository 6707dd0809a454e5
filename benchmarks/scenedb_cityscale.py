"""City scale (issue 26): build throughput on Dask workers, the end-to-end locate at 1 000 /
10 000 / 100 000 scenes (exact scan against FAISS HNSW, in one run), memory of a tile window.

    python -m benchmarks.scenedb_cityscale [--parts build locate window] [--photos 120] [--repeats 2]
        [--sizes 1000 10000 100000] [--queries 200] [--pool 1500] [--tile-photos 600]

* **Build**: ``--photos`` synthetic survey photos (``sitl.synthetic_scenes``, 640x480, 1-3 signs,
  written to disk first) extracted in this process, then on a ``dask.distributed`` LocalCluster
  of 1 and of 2 worker processes (the cluster's start-up timed apart), ``--repeats`` rounds, each
  row with the machine's load average before and after it. Photos per second.
* **Locate**: the production ``Recogniser.recognise`` (SIFT of the frame, VLAD, retrieval of the
  top 6, the local-feature verification that makes or refuses the fix) on three retrieval indexes:
  the exact scan in numpy, faiss's exact flat scan and faiss HNSW (``RecogniserConfig``
  ``faiss_min_photos`` 10**12 / 0, ``faiss_index`` flat / hnsw), the same queries, one index after
  the other, each first in a third of them; then HNSW's efSearch swept on a second query set.
  Databases: the cached synthetic ones of
  ``benchmarks.scenedb_latency`` (``$TMPDIR/scenefix_bench``: 1 000 and 10 000 scenes, each a real
  build of real renders) and, above the largest, that one copied and grown with **distractor
  entries** (:func:`build_with_distractors`, cached beside it): each a place of its own whose
  reference photo is one of ``--pool`` renders of scenes in no database and no query, with the
  keypoints the production extraction gave that render (85 % of them) and a global descriptor
  computed from real descriptors (that render's whole photo plus half of another's). A wrong
  retrieval therefore meets real features of another scene in the verification: it gives no fix,
  or a wrong one. Queries: re-photographs (``render_view``) of scenes 0-999, in every database.
  Per size and index: locate p50 / p95 (``latency_ms``), the search's own p50, correct and wrong
  fixes, the share of queries whose own scene is in the top 6, and HNSW's top 6 against the exact.
* **Tile window**: a tiled database of ``--tile-photos`` photos (0.002 deg tiles), resident memory
  of a :class:`~shared.scenedb.tiles.TiledRecogniser` holding the tiles within 300 m against one
  holding every tile (fresh processes would be cleaner; the numbers are RSS deltas in one).
"""

from __future__ import annotations

import argparse
import logging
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
from shared.scenedb.recognise import Recogniser, RecogniserConfig
from shared.scenedb.retrieval import project, vlad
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


def bench_build(photos: list[PhotoSpec], repeats: int = 2) -> list[tuple[str, float, float, float, float]]:
    """(how, cluster start s, photos / s, load average before, after), ``repeats`` rounds of
    in-process, 1 worker, 2 workers."""
    cfg = BuildConfig()
    rows = []
    for _ in range(repeats):
        l0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        extract_photos(photos, cfg)
        rows.append(("in this process", 0.0, len(photos) / (time.perf_counter() - t0), l0, os.getloadavg()[0]))
        for workers in (1, 2):
            l0 = os.getloadavg()[0]
            t0 = time.perf_counter()
            with dask_client(workers=workers) as client:
                t1 = time.perf_counter()
                extract_photos(photos, cfg, client)
                rate = len(photos) / (time.perf_counter() - t1)
            rows.append((f"LocalCluster, {workers} worker(s)", t1 - t0, rate, l0, os.getloadavg()[0]))
    return rows


# -- end-to-end locate at 1 000 / 10 000 / 100 000 scenes ---------------------------------------------

POOL_SEED0 = SEED0 + 500_000
"""Seeds of the distractor pool: renders of scenes that are in no database and in no query."""


def _pool_photos(n: int, folder: Path) -> list[PhotoSpec]:
    out = []
    for j in range(n):
        s = render_scene(POOL_SEED0 + j, n_signs=1 + j % 3)
        path = folder / f"pool{j:05d}.png"
        cv2.imwrite(str(path), s.image_bgr)
        out.append(PhotoSpec(str(path), f"pool{j}", 0.0, 0.0, None, tuple(FeatureSpec(b) for b in s.boxes_px),
                             name=path.name))
    return out


def _vlad_parts(desc: np.ndarray, vocab: np.ndarray) -> np.ndarray:
    """The un-normalised VLAD of RootSIFT ``desc``: per word the sum of residuals (words, 128),
    additive over descriptor sets (:func:`shared.scenedb.retrieval.vlad` normalises it)."""
    out = np.zeros(vocab.shape, np.float64)
    if len(desc):
        assign = (desc @ vocab.T - 0.5 * (vocab * vocab).sum(axis=1)[None, :]).argmax(axis=1)
        np.add.at(out, assign, desc)
        out -= np.bincount(assign, minlength=len(vocab))[:, None] * vocab
    return out


def _finish_vlad(raw: np.ndarray) -> np.ndarray:
    """Rows of raw VLADs (m, words, 128) -> intra-normalised, signed-sqrt, L2-normalised (m, words*128),
    as :func:`shared.scenedb.retrieval.vlad`."""
    n = np.linalg.norm(raw, axis=2, keepdims=True)
    raw = np.divide(raw, n, out=np.zeros_like(raw), where=n > 0).reshape(len(raw), -1)
    raw = np.sign(raw) * np.sqrt(np.abs(raw))
    n = np.linalg.norm(raw, axis=1, keepdims=True)
    return np.divide(raw, n, out=np.zeros_like(raw), where=n > 0).astype(np.float32)


def build_with_distractors(base: Path, n_total: int, pool: list, out: Path, seed: int = 0) -> None:
    """A copy of the real database ``base`` grown to ``n_total`` scenes with distractor entries.

    Distractor k is a place at its own coordinate (a grid 1 degree north of the real scenes) whose
    reference photo is pool render ``a`` (a scene in no database and no query): its stored
    keypoints are those the production extraction gave that render (its sign boxes' SIFT), a
    random 85 % of them, so verification against it is real matching against real features of
    another scene; its global descriptor is the VLAD (the database's vocabulary, projected by its
    PCA) of render ``a``'s whole-photo descriptors together with a random half of another pool
    render ``b``'s (a facade with ``a``'s signs beside part of another building), computed as the
    build computes one, from real descriptors (pairs drawn at random: a few repeat)."""
    import shutil
    import sqlite3

    from shared.scenedb.store import SceneDatabase as _DB

    with _DB(base, cache_photos=0) as db:
        vocab, mean, comps, n_base = db.vocabulary, db.pca_mean, db.pca_components, len(db.scenes)
    n_new = n_total - n_base
    rng = np.random.default_rng(seed)
    parts = []  # per pool render: raw VLAD of all its whole-photo descriptors, and of each half
    for ex in pool:
        d = ex.whole.root_sift()
        half = rng.permutation(len(d))
        h0, h1 = half[: len(d) // 2], half[len(d) // 2:]
        parts.append((_vlad_parts(d, vocab), _vlad_parts(d[h0], vocab), _vlad_parts(d[h1], vocab)))
    tmp = out.with_name(out.name + ".tmp")
    shutil.copyfile(base, tmp)
    con = sqlite3.connect(tmp, isolation_level=None)
    con.execute("PRAGMA journal_mode=OFF")
    con.execute("PRAGMA synchronous=OFF")
    con.execute("BEGIN")
    pk0 = int(con.execute("SELECT MAX(photo_pk) FROM photos").fetchone()[0])
    spk0 = int(con.execute("SELECT MAX(scene_pk) FROM scenes").fetchone()[0])
    batch = 4096
    for k0 in range(0, n_new, batch):
        ks = range(k0, min(n_new, k0 + batch))
        a_of = [int(rng.integers(len(pool))) for _ in ks]
        b_of = [int((a + rng.integers(1, len(pool))) % len(pool)) for a in a_of]
        raw = np.stack([parts[a][0] + parts[b][1 + int(rng.integers(2))] for a, b in zip(a_of, b_of, strict=True)])
        g = project(_finish_vlad(raw), mean, comps).astype(np.float16)
        scenes, photos, feats = [], [], []
        for j, k in enumerate(ks):
            ex = pool[a_of[j]]
            lat, lon = 41.0 + 0.0005 * (k % 1000), 10.0 + 0.0007 * (k // 1000)
            keep = np.sort(rng.choice(len(ex.stored), int(round(0.85 * len(ex.stored))), replace=False))
            xy, sift, owner = ex.stored.xy_px[keep], ex.stored.sift_u8[keep], ex.owner[keep]
            spk, pk = spk0 + 1 + k, pk0 + 1 + k
            scenes.append((spk, f"d{k}", lat, lon, None))
            photos.append((pk, spk, f"d{k}", ex.stored.width_px, ex.stored.height_px, len(keep),
                           np.ascontiguousarray(xy, np.float32).tobytes(),
                           np.ascontiguousarray(sift, np.uint8).tobytes(),
                           np.ascontiguousarray(owner, np.int8).tobytes(), g[j].tobytes()))
            counts = np.bincount(owner.astype(np.int64) + 1, minlength=len(ex.features) + 1)[1:]
            for f, c in zip(ex.features, counts, strict=True):
                feats.append((pk, f.priority, *map(float, f.box_px), lat, lon, int(c)))
        con.executemany("INSERT INTO scenes (scene_pk, scene_id, lat_deg, lon_deg, heading_deg) "
                        "VALUES (?, ?, ?, ?, ?)", scenes)
        con.executemany("INSERT INTO photos (photo_pk, scene_pk, image, width_px, height_px, n_keypoints, xy_px, "
                        "sift_u8, feature_of_kp, global_desc) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", photos)
        con.executemany("INSERT INTO features (photo_pk, priority, x0_px, y0_px, x1_px, y1_px, lat_deg, lon_deg, "
                        "n_keypoints) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)", feats)
    con.execute("COMMIT")
    con.close()
    os.replace(tmp, out)


def _query_set(n_scenes: int, n: int, seed: int) -> list[tuple[int, np.ndarray]]:
    """Re-photographs (``render_view``) of scenes 0..n_scenes-1: in every database size."""
    rng = np.random.default_rng(seed)
    out = []
    for q in range(n):
        i = int(rng.integers(0, n_scenes))
        out.append((i, render_view(render_scene(SEED0 + i, n_signs=1 + i % 3), seed + q)[0]))
    return out


def _global(frame) -> np.ndarray:
    """The frame's whole-photo RootSIFT (the descriptors its global descriptor is made of)."""
    return extract_gray(load_gray(frame), BuildConfig().features).root_sift()


def ef_sweep(exact: Recogniser, hnsw: Recogniser, queries: list, ef_values: list[int]) -> list[dict]:
    """Search only, on a second query set: HNSW's efSearch against its recall (own scene in the top 6,
    top 6 = the exact scan's) and search time, to choose ``GlobalIndex``'s default."""
    db = exact.db
    gs = [(i, project(vlad(d, db.vocabulary), db.pca_mean, db.pca_components)) for i, d in queries]
    ref = [set(exact.index.search(g, 6)[0].tolist()) for _, g in gs]
    own = np.mean([i in {int(db.photo_scene_index[t]) for t in r} for (i, _), r in zip(gs, ref, strict=True)])
    out = [{"ef": "exact", "own_in_top6": float(own), "same_top6": 1.0, "search_p50_ms": float("nan")}]
    index = hnsw.index._faiss
    default = index.hnsw.efSearch
    for ef in ef_values:
        index.hnsw.efSearch = int(ef)
        lat, hits, same = [], 0, []
        for ((i, g), r) in zip(gs, ref, strict=True):
            t0 = time.perf_counter()
            top, _ = hnsw.index.search(g, 6)
            lat.append((time.perf_counter() - t0) * 1000.0)
            hits += i in {int(db.photo_scene_index[t]) for t in top}
            same.append(len(set(top.tolist()) & r) / max(len(r), 1))
        out.append({"ef": ef, "own_in_top6": hits / len(gs), "same_top6": float(np.mean(same)),
                    "search_p50_ms": float(np.median(lat))})
    index.hnsw.efSearch = default
    return out


def bench_locate(sizes: list[int], cache: Path, n_queries: int, n_pool: int, work: Path,
                 ef_values: list[int] = (128, 512, 2048)) -> list[dict]:
    """Per size, the production ``Recogniser.recognise`` (retrieval + verification) on the same
    queries, on the numpy exact scan, faiss's flat scan and faiss HNSW, each first in a third of them."""
    built = [n for n in sorted({min(s, 10_000) for s in sizes})
             if n == min(sizes) or (cache / f"synthetic_{n}_boxfeat.sqlite").is_file()]
    reals = {n: ensure_db(n, cache, BuildConfig())[0] for n in built}
    queries = _query_set(min(min(sizes), 1000), n_queries, seed=31_000)
    feats_cfg = BuildConfig().features
    sweep = [(i, _global(f)) for i, f in _query_set(min(min(sizes), 1000), n_queries, 41_000)]
    rows = []
    for n in sizes:
        base_n = max(b for b in built if b <= n)
        path = reals[base_n]
        if n > base_n:
            path = cache / f"synthetic_{base_n}_plus_{n - base_n}_distractors_pool{n_pool}.sqlite"
            if not path.is_file():
                t0 = time.perf_counter()
                pool = extract_photos(_pool_photos(n_pool, work), BuildConfig()).extracts
                t1 = time.perf_counter()
                build_with_distractors(reals[base_n], n, pool, path, seed=n)
                print(f"  {n}: pool of {n_pool} renders extracted in {t1 - t0:.0f} s, {n - base_n} distractors "
                      f"written in {time.perf_counter() - t1:.0f} s ({path.stat().st_size / 1e9:.1f} GB)", flush=True)
        t0 = time.perf_counter()
        recs = {"exact": Recogniser(SceneDatabase(path), RecogniserConfig(faiss_min_photos=10**12))}
        t1 = time.perf_counter()
        recs["flat"] = Recogniser(SceneDatabase(path), RecogniserConfig(faiss_min_photos=0))
        t2 = time.perf_counter()
        recs["hnsw"] = Recogniser(SceneDatabase(path), RecogniserConfig(faiss_min_photos=0, faiss_index="hnsw"))
        t3 = time.perf_counter()
        assert len(recs["exact"].db.scenes) == n
        assert [r.index.backend for r in recs.values()] == ["exact", "faiss-flat", "faiss-hnsw"]
        db = recs["exact"].db
        res = {"scenes": n, "real": base_n, "open_s": t1 - t0, "flat_open_s": t2 - t1, "hnsw_open_s": t3 - t2,
               "load": os.getloadavg()[0]}
        for r in recs.values():  # warm-up: SIFT objects, the page cache
            for _, f in queries[:5]:
                r.recognise(f)
        out = {name: {"lat": [], "search": [], "correct": 0, "wrong": 0, "top6": 0, "top": []} for name in recs}
        for q, (i, frame) in enumerate(queries):
            g = project(vlad(extract_gray(load_gray(frame), feats_cfg).root_sift(), db.vocabulary), db.pca_mean,
                        db.pca_components)
            names = list(recs)
            for name in names[q % 3:] + names[: q % 3]:  # each index first in a third of the queries
                r, o = recs[name], out[name]
                t0 = time.perf_counter()
                top, _ = r.index.search(g, 6)
                o["search"].append((time.perf_counter() - t0) * 1000.0)
                o["top"].append(set(top.tolist()))
                o["top6"] += i in {int(db.photo_scene_index[t]) for t in top}
                x = r.recognise(frame)
                o["lat"].append(x.latency_ms)
                o["correct"] += bool(x.fix and x.scene_id == f"s{i}")
                o["wrong"] += bool(x.fix and x.scene_id != f"s{i}")
        for name, o in out.items():
            res[name] = {"p50_ms": float(np.median(o["lat"])), "p95_ms": float(np.percentile(o["lat"], 95)),
                         "search_p50_ms": float(np.median(o["search"])), "correct": o["correct"] / len(queries),
                         "wrong": o["wrong"], "own_in_top6": o["top6"] / len(queries)}
        for name in ("flat", "hnsw"):
            res[f"{name}_recall_at_6"] = float(np.mean([len(a & b) / max(len(a), 1) for a, b in
                                                        zip(out["exact"]["top"], out[name]["top"], strict=True)]))
        res["load_after"] = os.getloadavg()[0]
        res["ef"] = ef_sweep(recs["exact"], recs["hnsw"], sweep, ef_values)
        for r in recs.values():
            r.db.close()
        rows.append(res)
        print(f"  {n}: {res}", flush=True)
    return rows


def bench_window(photos: list[PhotoSpec], work: Path) -> tuple[float, float, int, int, int]:
    from shared.scenedb.tiles import TiledRecogniser, build_tiled

    with dask_client(workers=2) as client:
        rep = extract_photos(photos, BuildConfig(), client)
    cat = build_tiled(photos, rep.extracts, work / "tiled", tile_deg=0.002)
    disk = sum(f.stat().st_size for f in (work / "tiled").rglob("*") if f.is_file())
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
    return r_win, r_all, n_win, len(cat.tiles), disk


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.scenedb_cityscale", description=__doc__.split("\n")[0])
    p.add_argument("--parts", nargs="+", choices=("build", "locate", "window"), default=["build", "locate", "window"])
    p.add_argument("--photos", type=int, default=120, help="photos for the build throughput")
    p.add_argument("--repeats", type=int, default=2, help="rounds of the build throughput")
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--pool", type=int, default=1500, help="renders the distractor entries are made of")
    p.add_argument("--ef", type=int, nargs="+", default=[128, 512, 2048], help="HNSW efSearch values to sweep")
    p.add_argument("--tile-photos", type=int, default=600, help="photos of the tiled database")
    p.add_argument("--cache-dir", type=Path, default=Path(os.environ.get("TMPDIR", "/tmp")) / "scenefix_bench")
    args = p.parse_args(argv)
    limit_blas_threads(1)
    logging.basicConfig(level=logging.WARNING)
    args.cache_dir.mkdir(parents=True, exist_ok=True)
    print(f"scenefix city scale; {os.cpu_count()} CPUs; OpenCV {cv2.__version__}; load average "
          f"{' '.join(f'{v:.1f}' for v in os.getloadavg())}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if "build" in args.parts or "window" in args.parts:
            photos = survey_photos(max(args.photos, args.tile_photos if "window" in args.parts else 0), work)
        if "build" in args.parts:
            rows = bench_build(photos[: args.photos], args.repeats)
            print(f"\nbuild throughput, {args.photos} photos (640x480, 1-3 signs each):")
            print("| extraction | cluster start | photos / s | load average before / after |\n|---|---:|---:|---|")
            for name, start, rate, l0, l1 in rows:
                print(f"| {name} | {start:.1f} s | {rate:.1f} | {l0:.1f} / {l1:.1f} |")
        if "locate" in args.parts:
            ret = bench_locate(args.sizes, args.cache_dir, args.queries, args.pool, work, args.ef)
            print(f"\nlocate (retrieval + verification), {args.queries} queries per size, the same ones, top 6:")
            print("| scenes | index | locate p50 / p95 | search p50 | correct fixes | wrong fixes | own scene in top 6 "
                  "| load |\n|---:|---|---|---:|---:|---:|---:|---|")
            for r in ret:
                for name in ("exact", "flat", "hnsw"):
                    e = r[name]
                    print(f"| {r['scenes']} | {name} | {e['p50_ms']:.1f} / {e['p95_ms']:.1f} ms | "
                          f"{e['search_p50_ms']:.2f} ms | {100 * e['correct']:.1f} % | {e['wrong']} | "
                          f"{100 * e['own_in_top6']:.1f} % | {r['load']:.1f} / {r['load_after']:.1f} |")
            print("\n| scenes | real + distractors | top 6 = exact top 6: flat / HNSW | open; + flat; + HNSW build |")
            print("|---:|---|---|---|")
            for r in ret:
                print(f"| {r['scenes']} | {r['real']} + {r['scenes'] - r['real']} | "
                      f"{100 * r['flat_recall_at_6']:.1f} / {100 * r['hnsw_recall_at_6']:.1f} % | "
                      f"{r['open_s']:.1f}; {r['flat_open_s']:.1f}; {r['hnsw_open_s']:.1f} s |")
            print(f"\nHNSW efSearch (search only, {args.queries} other queries): own scene in top 6 / top 6 = exact's "
                  "/ search p50")
            print("| scenes | " + " | ".join(str(e["ef"]) for e in ret[0]["ef"]) + " |")
            print("|---:|" + "---|" * len(ret[0]["ef"]))
            for r in ret:
                print(f"| {r['scenes']} | " + " | ".join(
                    f"{100 * e['own_in_top6']:.1f} % / {100 * e['same_top6']:.1f} % / {e['search_p50_ms']:.2f} ms"
                    for e in r["ef"]) + " |")
            b = ret[0]["exact"]["p50_ms"]
            for r in ret[1:]:
                e = r["exact"]
                for name in ("flat", "hnsw"):
                    h = r[name]
                    print(f"{r['scenes']} scenes, {name}: p50 / the {ret[0]['scenes']}-scene exact p50 = "
                          f"{h['p50_ms'] / b:.2f}x (exact scan {e['p50_ms'] / b:.2f}x); {name} - exact: own scene in "
                          f"top 6 {100 * (h['own_in_top6'] - e['own_in_top6']):+.1f} points, correct fixes "
                          f"{100 * (h['correct'] - e['correct']):+.1f} points")
        if "window" in args.parts:
            r_win, r_all, n_win, n_tiles, disk = bench_window(photos[: args.tile_photos], work)
            print(f"\ntile window: {args.tile_photos} photos in {n_tiles} tiles ({disk / 1e6:.1f} MB on disk with the "
                  f"shared model); resident memory after the first frame: window of {n_win} tile(s) within 300 m "
                  f"{r_win:.0f} MB, every tile {r_all:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
