"""The paper's Tables 1-3 again: SIFT vs ORB vs AKAZE vs BRISK on dark and light images.

    python -m benchmarks.scenedb_descriptors [--quick] [--scenes 20]

Images: synthetic street scenes (:mod:`sitl.synthetic_scenes`), each re-photographed under a
random perspective/scale/rotation with the ground-truth homography known, then put through the
"dark" or "light" lighting preset (reference and view alike).

* Tables 1 (dark) and 2 (light): mean feature points per image, matching accuracy (share of
  ratio-test matches that land within 3 px of the true position) and time per image pair
  (detect + describe both images + match), full resolution, no keypoint cap - as in the paper.
* Table 3: scene recognition with Eq. 4 (per-sign MAGSAC inliers, priority gates, margin) by
  exhaustive matching of each view against every scene: share of correct scenes, wrong fixes,
  and time per recognition.

SURF is patented and not built into PyPI's OpenCV wheels (the contrib build has AKAZE and BRISK in
``cv2.xfeatures2d`` since OpenCV 5, not SURF): the output says so. Not a test.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from shared.scenedb.features import FeatureConfig, extract_gray
from shared.scenedb.images import load_gray
from shared.scenedb.matching import MatchConfig, find_homography, reprojection_error_px
from shared.scenedb.scoring import ScoringConfig, scene_score
from shared.scenedb.threads import limit_blas_threads
from sitl.synthetic_scenes import preset, render_scene, render_view

RATIO = 0.75
CORRECT_PX = 3.0


class _HarrisSift:
    """Harris corners (GFTT, Harris score) described by SIFT: the paper's "Harris" row."""

    def __init__(self) -> None:
        self.det = cv2.GFTTDetector_create(
            maxCorners=5000, qualityLevel=0.01, minDistance=3, useHarrisDetector=True
        )
        self.desc = cv2.SIFT_create()

    def detectAndCompute(self, img, mask):  # noqa: N802 - OpenCV's name
        kps = self.det.detect(img, mask)
        for k in kps:
            k.size = 12.0
        return self.desc.compute(img, kps)


class _SceneFixRootSift:
    """The recogniser's own features: RootSIFT, detection at 320 px, at most 1000 keypoints."""

    def detectAndCompute(self, img, mask):  # noqa: N802 - OpenCV's name
        f = extract_gray(load_gray(img), FeatureConfig())
        kps = [cv2.KeyPoint(float(x), float(y), float(sz))
               for (x, y), sz in zip(f.xy_px, f.size_px, strict=True)]
        return kps, f.root_sift()


def _create(name: str):
    for mod in (cv2, getattr(cv2, "xfeatures2d", None)):
        fn = getattr(mod, f"{name}_create", None) if mod is not None else None
        if fn is not None:
            return fn()
    return None


def detectors() -> dict[str, tuple[object, int]]:
    """Detector/descriptor pairs available in this OpenCV build (AKAZE and BRISK left the main
    modules in OpenCV 5; they are listed as unavailable there)."""
    out: dict[str, tuple[object, int]] = {
        "SIFT": (cv2.SIFT_create(), cv2.NORM_L2),
        "ORB": (cv2.ORB_create(nfeatures=5000), cv2.NORM_HAMMING),
    }
    for name in ("AKAZE", "BRISK"):
        det = _create(name)
        if det is not None:
            out[name] = (det, cv2.NORM_HAMMING)
    out["Harris"] = (_HarrisSift(), cv2.NORM_L2)
    out["RootSIFT*"] = (_SceneFixRootSift(), cv2.NORM_L2)
    return out


def unavailable() -> list[str]:
    return [n for n in ("AKAZE", "BRISK") if _create(n) is None]


def surf_status() -> str:
    try:
        cv2.xfeatures2d.SURF_create()  # type: ignore[attr-defined]
        return "SURF: available (opencv-contrib with non-free modules)"
    except (AttributeError, cv2.error):
        return (
            "SURF: not available - PyPI's OpenCV builds (opencv-contrib-python-headless included) are made "
            "without the patented non-free code (SURF_create raises 'patented'), so the paper's SURF rows "
            "cannot be reproduced here"
        )


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def ratio_matches(matcher, d_query, d_ref):
    if d_query is None or d_ref is None or len(d_query) < 2 or len(d_ref) < 2:
        return []
    out = []
    for pair in matcher.knnMatch(d_query, d_ref, k=2):
        if len(pair) == 2 and pair[0].distance < RATIO * pair[1].distance:
            out.append(pair[0])
    return out


def make_set(n: int, seed0: int):
    data = []
    for i in range(n):
        s = render_scene(50_000 + i, n_signs=1 + i % 3)
        view, H = render_view(s, 60_000 + i, perspective=0.08)
        data.append((s, view, H))
    return data


def tables_1_2(data, lighting: str):
    rows = []
    for name, (det, norm) in detectors().items():
        matcher = cv2.BFMatcher(norm)
        n_kp, acc, times = [], [], []
        for s, view, H in data:
            ref, qry = _gray(preset(s.image_bgr, lighting)), _gray(preset(view, lighting))
            t0 = time.perf_counter()
            kr, dr = det.detectAndCompute(ref, None)
            kq, dq = det.detectAndCompute(qry, None)
            ms = ratio_matches(matcher, dq, dr)
            times.append((time.perf_counter() - t0) * 1000)
            n_kp.append(0.5 * (len(kr) + len(kq)))
            if ms:
                src = np.float32([kr[m.trainIdx].pt for m in ms])
                dst = np.float32([kq[m.queryIdx].pt for m in ms])
                acc.append(float(np.mean(reprojection_error_px(H, src, dst) < CORRECT_PX)))
            else:
                acc.append(0.0)
        rows.append((name, np.mean(n_kp), 100 * np.mean(acc), np.mean(times)))
    return rows


def table_3(data, lighting: str):
    cfg = ScoringConfig()
    mcfg = MatchConfig(ratio=RATIO)
    rows = []
    for name, (det, norm) in detectors().items():
        matcher = cv2.BFMatcher(norm)
        db = []
        for s, _, _ in data:
            k, d = det.detectAndCompute(_gray(preset(s.image_bgr, lighting)), None)
            xy = np.float32([p.pt for p in k]) if k else np.zeros((0, 2), np.float32)
            owner = np.full(len(xy), -1)
            for j, (x0, y0, x1, y1) in enumerate(s.boxes_px):
                inside = (xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1) & (owner < 0)
                owner[inside] = j
            db.append((xy, d, owner, len(s.boxes_px)))
        correct = wrong = 0
        times, n_feat = [], []
        for qi, (_, view, _) in enumerate(data):
            t0 = time.perf_counter()
            kq, dq = det.detectAndCompute(_gray(preset(view, lighting)), None)
            n_feat.append(len(kq))
            qxy = np.float32([p.pt for p in kq]) if kq else np.zeros((0, 2), np.float32)
            scores = []
            for xy, d, owner, nf in db:
                ms = ratio_matches(matcher, dq, d)
                inl, nm, nk = [0] * nf, [0] * nf, [int((owner == j).sum()) for j in range(nf)]
                if ms:
                    r_idx = np.array([m.trainIdx for m in ms])
                    q_idx = np.array([m.queryIdx for m in ms])
                    for j in range(nf):
                        sel = owner[r_idx] == j
                        nm[j] = int(sel.sum())
                        if nm[j] >= cfg.min_inliers:
                            h = find_homography(xy[r_idx[sel]], qxy[q_idx[sel]], mcfg)
                            inl[j] = h.n_inliers if h is not None else 0
                sc = scene_score(inl, nm, nk, max(len(xy), 1), cfg)
                scores.append(sc.score if sc.any_passed else 0.0)
            scores = np.array(scores)
            order = np.argsort(-scores)
            best = int(order[0])
            second = scores[order[1]] if len(order) > 1 else 0.0
            fix = scores[best] >= cfg.min_score and scores[best] >= cfg.margin_ratio * second
            times.append((time.perf_counter() - t0) * 1000)
            correct += fix and best == qi
            wrong += fix and best != qi
        rows.append((name, np.mean(n_feat), 100 * correct / len(data), wrong, np.mean(times)))
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.scenedb_descriptors",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--quick", action="store_true", help="8 scenes instead of --scenes")
    p.add_argument("--scenes", type=int, default=20)
    args = p.parse_args(argv)
    limit_blas_threads(1)
    n = 8 if args.quick else args.scenes
    data = make_set(n, 0)
    print(
        f"OpenCV {cv2.__version__}; {n} scenes, 640x480, one re-photographed view each; ratio {RATIO}; "
        f"a match is correct within {CORRECT_PX:g} px of the ground-truth homography"
    )
    print(surf_status())
    for name in unavailable():
        print(
            f"{name}: not available in this OpenCV build ({cv2.__version__}; moved to opencv_contrib in "
            f"OpenCV 5) - row omitted"
        )
    for t, lighting in ((1, "dark"), (2, "light")):
        print(f"\nTable {t}. Algorithm performance, {lighting} images (per image pair)")
        print(f"{'':8} {'feature points':>15} {'matching accuracy %':>20} {'time ms':>9}")
        for name, kp, acc, ms in tables_1_2(data, lighting):
            print(f"{name:8} {kp:>15.0f} {acc:>20.2f} {ms:>9.1f}")
    for lighting in ("dark", "light"):
        print(f"\nTable 3. Scene recognition with Eq. 4, exhaustive over {n} scenes, {lighting} images")
        print(f"{'':8} {'feature points':>15} {'correct scene %':>16} {'wrong fixes':>12} {'time ms':>9}")
        for name, kp, acc, wrong, ms in table_3(data, lighting):
            print(f"{name:8} {kp:>15.0f} {acc:>16.1f} {wrong:>12d} {ms:>9.1f}")
    print("\nRootSIFT* = scenefix's recogniser features (RootSIFT, SIFT at 320 px, <= 1000 keypoints).")
    print("Paper (Tables 1-3, 1056 photos): SIFT 83-84 % accuracy, ~10 s; SURF 82 %, ~4.3 s; ORB 74-81 %.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
