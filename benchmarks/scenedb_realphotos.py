"""Scene fixes on real photos (issue 19): the product recogniser against a naive exhaustive SIFT
matcher, in one run, on real surveys of overlapping photos, plus the calibration of the
whole-photo gate.

    python -m benchmarks.scenedb_realphotos [--data ../shared/data] [--negatives 800] [--json OUT.json]

Protocol (also used by ``tests/test_scenedb_realphotos.py``):

* Surveys, split by position in the sequence: the even photos (0-based 0, 2, 4, ...) are the
  database, built with the production ``build_database`` from their EXIF GPS; the odd photos are
  the queries, their own EXIF GPS is the truth (a phone's / a camera's GPS: metres of noise).
  ``lund``: a real street walk, ``geotagged/opensfm_lund/01-14.jpg`` (1024x768, 2-16 m apart);
  ``caliterra``: a real nadir drone survey, ``aerial_sequences/caliterra`` (75 photos, 1600x1200,
  9.4 m apart).
* A fix is correct within 25 m. Claimed accuracy: DRMS = sqrt(trace(covariance)); a consistent
  2-D estimator has a median error / DRMS of about 0.83 and ~2 % of fixes beyond 2x.
* Open set: Arezzo, Berlin and Helsinki photos (``geotagged/exif_samples_gps``, ``opensfm_berlin``)
  against each database: every fix is false.
* Naive baseline: RootSIFT on the photo at <= 1024 px, ratio 0.8, USAC_MAGSAC homography, every
  database photo verified, the one with the most inliers wins and its GPS is the answer.
* Calibration of the gate (``FrameGateConfig.min_inliers``): the positives are the survey queries
  (correct = within 25 m), the negatives the open set plus real road scenes and storefronts
  (``real_signs/gtsdb``, ``real_signs/signboards``: places neither survey covers), against both
  databases. For each threshold the product recogniser is rerun on the positives; for the
  negatives the most homography inliers of any candidate that passes the share / spread gates is
  recorded once (a negative can give a fix at threshold T only when that is >= T: an upper bound).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from shared.geometry.accuracy import horizontal_accuracy_m
from shared.geometry.geodesy import GeodeticOrigin, enu_from_geodetic
from shared.scenedb.build import PhotoSpec, build_database
from shared.scenedb.exif import read_exif_gps
from shared.scenedb.recognise import Recogniser, RecogniserConfig
from shared.scenedb.threads import limit_blas_threads

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SURVEYS = {"lund": "geotagged/opensfm_lund", "caliterra": "aerial_sequences/caliterra/images"}
OPEN_SET = ("geotagged/exif_samples_gps", "geotagged/opensfm_berlin")
NEGATIVE_FOLDERS = ("real_signs/gtsdb/images", "real_signs/signboards/images")
CORRECT_M = 25.0


@dataclass(frozen=True)
class GeoPhoto:
    path: str
    lat_deg: float
    lon_deg: float


def survey(data: Path, name: str) -> list[GeoPhoto]:
    """The photos of a survey in sequence order with their EXIF GPS."""
    out = []
    for p in sorted((data / SURVEYS[name]).glob("*.jpg")):
        g = read_exif_gps(p)
        if g is None:
            raise ValueError(f"{p}: no EXIF GPS")
        out.append(GeoPhoto(str(p), g.lat_deg, g.lon_deg))
    return out


def split(photos: list[GeoPhoto]) -> tuple[list[GeoPhoto], list[GeoPhoto]]:
    """(database, queries): even and odd positions of the sequence."""
    return photos[0::2], photos[1::2]


def open_set(data: Path) -> list[str]:
    return [str(p) for f in OPEN_SET for p in sorted((data / f).glob("*.jpg"))]


def build(photos: list[GeoPhoto], out: Path) -> Path:
    if not out.exists():
        build_database([PhotoSpec(p.path, p.path, p.lat_deg, p.lon_deg) for p in photos], out, progress=False)
    return out


def error_m(lat_deg: float, lon_deg: float, truth: GeoPhoto) -> float:
    e = enu_from_geodetic(lat_deg, lon_deg, 0.0, GeodeticOrigin(truth.lat_deg, truth.lon_deg, 0.0))
    return float(np.hypot(e[0], e[1]))


@dataclass
class Row:
    """One method on one query set."""

    queries: int = 0
    fixes: int = 0
    errors_m: list = dataclasses.field(default_factory=list)
    ratios: list = dataclasses.field(default_factory=list)
    latency_ms: list = dataclasses.field(default_factory=list)
    reasons: dict = dataclasses.field(default_factory=dict)

    def summary(self) -> dict:
        e = np.array(self.errors_m, float)
        r = np.array(self.ratios, float)
        return {
            "queries": self.queries,
            "fixes": self.fixes,
            "within_25m_share": float((e <= CORRECT_M).sum() / max(self.queries, 1)),
            "median_error_m": float(np.median(e)) if e.size else None,
            "p95_error_m": float(np.percentile(e, 95)) if e.size else None,
            "error_over_drms_median": float(np.median(r)) if r.size else None,
            "beyond_2x_share": float((r > 2.0).mean()) if r.size else None,
            "latency_p50_ms": float(np.median(self.latency_ms)) if self.latency_ms else None,
            "latency_p95_ms": float(np.percentile(self.latency_ms, 95)) if self.latency_ms else None,
            "no_fix_reasons": dict(self.reasons),
        }


def run_product(rec: Recogniser, queries: list[GeoPhoto]) -> Row:
    row = Row()
    for q in queries:
        res = rec.recognise(q.path)
        row.queries += 1
        row.latency_ms.append(res.latency_ms)
        if not res.fix:
            row.reasons[res.reason] = row.reasons.get(res.reason, 0) + 1
            continue
        row.fixes += 1
        e = error_m(res.lat_deg, res.lon_deg, q)
        row.errors_m.append(e)
        row.ratios.append(e / horizontal_accuracy_m(res.covariance_en_m2))
    return row


class NaiveMatcher:
    """The baseline: exhaustive RootSIFT + ratio 0.8 + MAGSAC, the most inliers wins."""

    def __init__(self, photos: list[GeoPhoto], max_side_px: int = 1024) -> None:
        self.sift = cv2.SIFT_create(nfeatures=2000)
        self.max_side_px = max_side_px
        self.photos = photos
        self.refs = [self._features(p.path) for p in photos]

    def _features(self, path: str):
        img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"cannot read {path}")
        s = self.max_side_px / max(img.shape)
        if s < 1:
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        kp, d = self.sift.detectAndCompute(img, None)
        if d is None:
            return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)
        d = np.sqrt(d / (d.sum(axis=1, keepdims=True) + 1e-9)).astype(np.float32)
        return np.float32([k.pt for k in kp]), d

    def locate(self, path: str) -> tuple[GeoPhoto | None, int]:
        qxy, qd = self._features(path)
        best, best_n = None, 0
        for ref, (rxy, rd) in zip(self.photos, self.refs, strict=True):
            if len(qd) < 2 or len(rd) < 2:
                continue
            sim = qd @ rd.T
            top2 = np.sort(sim, axis=1)[:, -2:]
            d1, d2 = np.sqrt(np.maximum(2 - 2 * top2[:, 1], 0)), np.sqrt(np.maximum(2 - 2 * top2[:, 0], 0))
            ok = d1 < 0.8 * d2
            if ok.sum() < 8:
                continue
            qi = np.nonzero(ok)[0]
            ri = sim[qi].argmax(axis=1)
            H, mask = cv2.findHomography(rxy[ri], qxy[qi], cv2.USAC_MAGSAC, 6.4, maxIters=2000, confidence=0.999)
            n = 0 if H is None or mask is None else int(mask.sum())
            if n > best_n:
                best, best_n = ref, n
        return best, best_n


def run_naive(naive: NaiveMatcher, queries: list[GeoPhoto]) -> Row:
    row = Row()
    for q in queries:
        t0 = time.perf_counter()
        ref, _ = naive.locate(q.path)
        row.latency_ms.append((time.perf_counter() - t0) * 1000.0)
        row.queries += 1
        if ref is not None:
            row.fixes += 1
            row.errors_m.append(error_m(ref.lat_deg, ref.lon_deg, q))
    return row


def max_passing_inliers(rec: Recogniser, path: str) -> tuple[int, int, bool]:
    """The most homography inliers of any candidate passing the share and spread gates, the most
    of any candidate at all, and whether the frame gave a fix."""
    res = rec.recognise(path)
    best = raw = 0
    for c in res.candidates:
        f = c.features[0] if c.features else None
        if f is None:
            continue
        raw = max(raw, f.n_inliers)
        if c.inlier_share >= rec.config.frame.min_inlier_share and c.spread >= rec.config.frame.min_spread:
            best = max(best, f.n_inliers)
    return best, raw, res.fix


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.scenedb_realphotos", description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared data folder (default %(default)s)")
    p.add_argument("--work", type=Path, default=Path(os.environ.get("TMPDIR", "/tmp")) / "scenefix_realphotos",
                   help="where the databases are built (reused)")
    p.add_argument("--negatives", type=int, default=800, help="real negatives for the calibration (0 = skip)")
    p.add_argument("--thresholds", type=int, nargs="+", default=[8, 12, 16, 20, 24, 32, 48, 64])
    p.add_argument("--json", type=Path, help="also write the numbers as JSON")
    args = p.parse_args(argv)
    limit_blas_threads(1)
    if not (args.data / SURVEYS["lund"]).is_dir():
        print(f"real data not found under {args.data}", file=sys.stderr)
        return 1
    args.work.mkdir(parents=True, exist_ok=True)
    out: dict = {"machine": f"{os.cpu_count()} CPUs", "sets": {}}
    dbs = {}
    print(f"real photos, {os.cpu_count()} CPUs; database = even photos, queries = odd photos", flush=True)
    for name in SURVEYS:
        db_photos, queries = split(survey(args.data, name))
        dbs[name] = build(db_photos, args.work / f"{name}.sqlite")
        with Recogniser(dbs[name]) as rec:
            rec.recognise(queries[0].path)  # warm-up: SIFT objects, page cache
            product = run_product(rec, queries)
            opens = run_product(rec, [GeoPhoto(o, 0.0, 0.0) for o in open_set(args.data)])
        naive = run_naive(NaiveMatcher(db_photos), queries)
        out["sets"][name] = {"database_photos": len(db_photos), "product": product.summary(),
                             "naive": naive.summary(), "open_set_queries": opens.queries,
                             "open_set_fixes": opens.fixes}
        print(f"  {name}: product {product.summary()}", flush=True)
        print(f"  {name}: naive   {naive.summary()}", flush=True)
        print(f"  {name}: open set {opens.fixes} fixes of {opens.queries}", flush=True)

    print("\n| survey | method | fixed | within 25 m | median / p95 error | error / DRMS median, > 2x | "
          "latency p50 / p95 | open-set fixes |")
    print("|---|---|---|---|---|---|---|---|")
    for name, s in out["sets"].items():
        for method in ("product", "naive"):
            m = s[method]
            ratio = ("-" if m["error_over_drms_median"] is None
                     else f"{m['error_over_drms_median']:.2f}, {100 * m['beyond_2x_share']:.0f} %")
            opens = f"{s['open_set_fixes']} / {s['open_set_queries']}" if method == "product" else "-"
            print(f"| {name} | {method} | {m['fixes']} / {m['queries']} | {100 * m['within_25m_share']:.0f} % | "
                  f"{m['median_error_m']:.1f} / {m['p95_error_m']:.1f} m | {ratio} | "
                  f"{m['latency_p50_ms']:.0f} / {m['latency_p95_ms']:.0f} ms | {opens} |")

    if args.negatives > 0:
        negs = open_set(args.data)
        for f in NEGATIVE_FOLDERS:
            negs += [str(x) for x in sorted((args.data / f).glob("*.jpg"))]
        negs = negs[: args.negatives]
        low = RecogniserConfig(frame=dataclasses.replace(RecogniserConfig().frame, min_inliers=min(args.thresholds)))
        neg_best, neg_raw = {}, {}
        t0 = time.perf_counter()
        for name, db in dbs.items():
            with Recogniser(db, low) as rec:
                got = [max_passing_inliers(rec, n) for n in negs]
            neg_best[name], neg_raw[name] = [g[0] for g in got], [g[1] for g in got]
            print(f"  negatives against {name}: {len(negs)} in {time.perf_counter() - t0:.0f} s, most inliers "
                  f"{max(neg_best[name])} (passing share and spread), {max(neg_raw[name])} (any)", flush=True)
        rows = []
        for thr in args.thresholds:
            cfg = RecogniserConfig(frame=dataclasses.replace(RecogniserConfig().frame, min_inliers=thr))
            correct = wrong = total = 0
            for name, db in dbs.items():
                _, queries = split(survey(args.data, name))
                with Recogniser(db, cfg) as rec:
                    for q in queries:
                        res = rec.recognise(q.path)
                        total += 1
                        if res.fix:
                            ok = error_m(res.lat_deg, res.lon_deg, q) <= CORRECT_M
                            correct += ok
                            wrong += not ok
            false_neg = sum(int(b >= thr) for v in neg_best.values() for b in v)
            false_raw = sum(int(b >= thr) for v in neg_raw.values() for b in v)
            rows.append({"min_inliers": thr, "correct": correct, "positives": total, "wrong_place": wrong,
                         "negative_fixes_upper_bound": false_neg, "negative_fixes_inliers_only": false_raw,
                         "negatives": len(negs) * len(dbs)})
        out["calibration"] = rows
        print(f"\ncalibration of FrameGateConfig.min_inliers (default {RecogniserConfig().frame.min_inliers}); "
              f"negatives: {len(negs)} real photos x {len(dbs)} databases")
        print("| min_inliers | correct fixes (positives) | wrong-place fixes | negative fixes (upper bound) | "
              "negative fixes, inliers alone |")
        print("|---:|---|---:|---|---|")
        for r in rows:
            print(f"| {r['min_inliers']} | {r['correct']} / {r['positives']} | {r['wrong_place']} | "
                  f"{r['negative_fixes_upper_bound']} / {r['negatives']} | "
                  f"{r['negative_fixes_inliers_only']} / {r['negatives']} |")
        hist = np.array([b for v in neg_raw.values() for b in v])
        out["negative_inliers_max"] = int(hist.max()) if hist.size else 0
        out["negative_inliers_p99"] = float(np.percentile(hist, 99)) if hist.size else 0.0
        print(f"negatives, any candidate: most inliers {out['negative_inliers_max']}, "
              f"p99 {out['negative_inliers_p99']:.0f}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
