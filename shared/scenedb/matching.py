"""Stage: geometric matching. kNN + Lowe's ratio test on RootSIFT, then a homography verified by
RANSAC (OpenCV USAC_MAGSAC, i.e. MAGSAC++).

Pure numpy for the nearest neighbours: RootSIFT vectors have unit L2 norm, so the two nearest
neighbours are the two largest dot products and ``dist = sqrt(2 - 2 * dot)``; one BLAS matrix
product per candidate is several times faster than a brute-force matcher and exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class MatchConfig:
    """Ratio test and RANSAC settings. ``ransac_threshold_px`` is the inlier distance in query
    pixels for a frame whose longest side is 640 px; the recogniser scales it with the frame."""

    ratio: float = 0.75
    ransac_threshold_px: float = 4.0
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 2000
    min_matches: int = 8
    cross_scene_ratio: float | None = 0.85
    """Recognition: a ratio-test match to a photo is kept only if its distance is below this
    fraction of the query descriptor's distance to the nearest keypoint of the shortlisted photos
    of other places (None: off). Measured: with min_inliers 6, repeated letters and logos gave
    6-8-inlier fixes on synthetic scenes that are not in the database."""
    affine_fallback: bool = True
    """When the homography fails or is implausible (a small, distant sign: its keypoints span a
    few pixels, the 8-dof fit is ill-conditioned and often flips), fit a 6-dof affine map by
    RANSAC instead (returned as a 3x3 with last row 0 0 1). Only plausible affine maps count:
    orientation kept, scale change within ``max_affine_scale``, anisotropy below ``max_affine_anisotropy``."""
    max_affine_scale: float = 8.0
    max_affine_anisotropy: float = 4.0
    shared_sign_iou: float | None = 0.3
    """Recognition: when every sign that fixes the best scene also passes its gate at another place
    (the features' inlier boxes in the frame overlapping by this IoU), the frame shows a sign both
    places have (a chain store's) and gives no fix, whatever the margin (None: off). Measured: a
    held-out view of one QUIKMART fixed the QUIKMART of a scene 2 blocks away (47 against 20
    inliers, above the margin)."""

    def __post_init__(self) -> None:
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        if self.ransac_threshold_px <= 0:
            raise ValueError(f"ransac_threshold_px must be > 0, got {self.ransac_threshold_px}")
        if self.shared_sign_iou is not None and not 0.0 < self.shared_sign_iou <= 1.0:
            raise ValueError(f"shared_sign_iou must be in (0, 1] or None, got {self.shared_sign_iou}")
        if self.min_matches < 4:
            raise ValueError(f"min_matches must be >= 4 (a homography needs 4), got {self.min_matches}")


@dataclass(frozen=True)
class Matches:
    """Putative correspondences: ``query_idx[j]`` <-> ``ref_idx[j]`` with distance ``dist[j]``.
    Each reference keypoint appears at most once (its best query match is kept)."""

    query_idx: np.ndarray
    ref_idx: np.ndarray
    dist: np.ndarray

    def __len__(self) -> int:
        return int(self.query_idx.shape[0])


def _empty() -> Matches:
    e = np.zeros(0, np.int64)
    return Matches(e, e.copy(), np.zeros(0, np.float32))


def ratio_match(query_desc: np.ndarray, ref_desc: np.ndarray, ratio: float = 0.8) -> Matches:
    """Query -> reference 2-NN with Lowe's ratio test ``d1 < ratio * d2`` on unit-norm float
    descriptors (RootSIFT). A reference with a single keypoint accepts no match (no second
    neighbour to compare with). Duplicate hits on one reference keypoint keep the closest."""
    nq, nr = query_desc.shape[0], ref_desc.shape[0]
    if nq == 0 or nr < 2:
        return _empty()
    return ratio_match_similarity(query_desc @ ref_desc.T, ratio)


def ratio_match_similarity(sim: np.ndarray, ratio: float = 0.8) -> Matches:
    """:func:`ratio_match` from the (query x reference) similarity matrix of unit-norm
    descriptors (modified in place)."""
    nq, nr = sim.shape
    if nq == 0 or nr < 2:
        return _empty()
    rows = np.arange(nq)
    best = sim.argmax(axis=1)
    s1 = sim[rows, best].copy()
    sim[rows, best] = -np.inf
    s2 = sim.max(axis=1)
    d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
    d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
    ok = d1 < ratio * d2
    q_idx = rows[ok]
    r_idx = best[ok]
    dist = d1[ok]
    if q_idx.size == 0:
        return _empty()
    # One-to-one on the reference side: keep the closest query for each reference keypoint.
    order = np.lexsort((dist, r_idx))
    r_sorted = r_idx[order]
    first = np.ones(order.size, bool)
    first[1:] = r_sorted[1:] != r_sorted[:-1]
    keep = order[first]
    return Matches(q_idx[keep].astype(np.int64), r_idx[keep].astype(np.int64), dist[keep].astype(np.float32))


@dataclass(frozen=True)
class Homography:
    """``H_query_from_ref`` (3x3) maps reference-photo pixels to query-frame pixels;
    ``inliers`` is a boolean mask over the correspondences given to :func:`find_homography`."""

    H_query_from_ref: np.ndarray
    inliers: np.ndarray

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def _plausible(H: np.ndarray) -> bool:
    """Reject degenerate homographies: non-finite, (near-)singular, orientation-flipping or with
    an extreme scale change of the linear part."""
    if not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
        return False
    Hn = H / H[2, 2]
    det = float(np.linalg.det(Hn[:2, :2]))
    return 1e-3 < det < 1e3


def find_homography(
    ref_xy_px: np.ndarray,
    query_xy_px: np.ndarray,
    config: MatchConfig = MatchConfig(),
    threshold_px: float | None = None,
) -> Homography | None:
    """Homography query <- reference by USAC_MAGSAC, or None when there are fewer than
    ``config.min_matches`` correspondences or the model is degenerate.

    ``threshold_px`` (query pixels) overrides ``config.ransac_threshold_px``.
    """
    n = int(ref_xy_px.shape[0])
    if n < max(4, config.min_matches):
        return None
    src = np.ascontiguousarray(ref_xy_px, dtype=np.float32).reshape(-1, 1, 2)
    dst = np.ascontiguousarray(query_xy_px, dtype=np.float32).reshape(-1, 1, 2)
    thr = float(threshold_px if threshold_px is not None else config.ransac_threshold_px)
    try:
        H, mask = cv2.findHomography(
            src,
            dst,
            cv2.USAC_MAGSAC,
            thr,
            maxIters=config.ransac_max_iters,
            confidence=config.ransac_confidence,
        )
    except cv2.error:
        return None
    if H is None or mask is None or not _plausible(H):
        return _affine(src, dst, config, thr) if config.affine_fallback else None
    return Homography(H / H[2, 2], mask.ravel().astype(bool))


def _affine(src: np.ndarray, dst: np.ndarray, config: MatchConfig, thr: float) -> Homography | None:
    try:
        A, mask = cv2.estimateAffine2D(
            src, dst, method=cv2.RANSAC, ransacReprojThreshold=thr,
            maxIters=config.ransac_max_iters, confidence=config.ransac_confidence,
        )
    except cv2.error:
        return None
    if A is None or mask is None or not np.all(np.isfinite(A)):
        return None
    sv = np.linalg.svd(A[:, :2], compute_uv=False)
    det = float(np.linalg.det(A[:, :2]))
    s_max = config.max_affine_scale
    if not (det > 0 and 1.0 / s_max <= sv[1] and sv[0] <= s_max and sv[0] <= config.max_affine_anisotropy * sv[1]):
        return None
    return Homography(np.vstack([A, [0.0, 0.0, 1.0]]), mask.ravel().astype(bool))


def refine_homography_by_warping(
    ref_gray_u8: np.ndarray,
    query_gray_u8: np.ndarray,
    H_query_from_ref,
    iterations: int = 2,
    trim_px: float = 1.5,
    max_keypoints: int = 4000,
    search_px: float = 4.0,
) -> np.ndarray:
    """Sub-pixel homography: warp the reference into the query frame with the current estimate,
    match SIFT between the warped reference and the query (now a near-identity pair, so many
    more and far more precise matches survive), fit the residual homography by least squares
    with iterative trimming at ``trim_px`` and compose. Pixel coordinates are those of the two
    arrays given. Returns the refined 3x3 ``H_query_from_ref`` (the input when a step fails).

    Costs two or three SIFT extractions per iteration: for offline or precise use (graf test,
    calibration), not the live recognition loop.
    """
    # Local import: features imports images only, matching stays usable without it otherwise.
    from shared.scenedb.features import FeatureConfig, extract_gray
    from shared.scenedb.images import load_gray

    H = np.asarray(H_query_from_ref, dtype=float)
    H = H / H[2, 2]
    cfg = FeatureConfig(max_keypoints=max_keypoints, detect_max_side_px=None)
    qf = extract_gray(load_gray(query_gray_u8), cfg)
    qd = qf.root_sift()
    h, w = query_gray_u8.shape[:2]
    for _ in range(iterations):
        warped = cv2.warpPerspective(ref_gray_u8, H, (w, h), flags=cv2.INTER_LINEAR)
        wf = extract_gray(load_gray(warped), cfg)
        m = ratio_match(qd, wf.root_sift(), 0.8)
        src, dst = wf.xy_px[m.ref_idx], qf.xy_px[m.query_idx]
        near = np.linalg.norm(src - dst, axis=1) < search_px
        src, dst = src[near], dst[near]
        if len(src) < 8:
            break
        Hr, _ = cv2.findHomography(src, dst, 0)
        for _ in range(3):
            if Hr is None:
                break
            inl = reprojection_error_px(Hr, src, dst) < trim_px
            if inl.sum() < 8:
                Hr = None
                break
            Hr, _ = cv2.findHomography(src[inl], dst[inl], 0)
        if Hr is None or not _plausible(Hr):
            break
        H = Hr @ H
        H = H / H[2, 2]
    return H


def project_px(H: np.ndarray, xy_px: np.ndarray) -> np.ndarray:
    """Apply a 3x3 homography to (N, 2) pixel coordinates."""
    xy = np.asarray(xy_px, dtype=float).reshape(-1, 2)
    p = np.c_[xy, np.ones(len(xy))] @ np.asarray(H, dtype=float).T
    w = p[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / w


def reprojection_error_px(H: np.ndarray, src_xy: np.ndarray, dst_xy: np.ndarray) -> np.ndarray:
    """Per-point distance (px) between ``H(src)`` and ``dst``; inf where the projection fails."""
    e = np.linalg.norm(project_px(H, src_xy) - np.asarray(dst_xy, float).reshape(-1, 2), axis=1)
    return np.where(np.isfinite(e), e, np.inf)


def corner_error_px(H_est: np.ndarray, H_true: np.ndarray, width_px: int, height_px: int) -> np.ndarray:
    """Distance (px) between the image corners mapped by the estimated and the true homography
    (the usual homography accuracy metric); returns 4 values."""
    c = np.array([[0, 0], [width_px - 1, 0], [width_px - 1, height_px - 1], [0, height_px - 1]], float)
    return np.linalg.norm(project_px(H_est, c) - project_px(H_true, c), axis=1)


def estimate_homography(
    ref_image,
    query_image,
    config: MatchConfig = MatchConfig(),
    precise: bool = True,
    max_keypoints: int = 1000,
) -> Homography | None:
    """Homography query <- reference between two images (paths or arrays): RootSIFT, ratio test,
    USAC_MAGSAC; with ``precise`` a warp-and-rematch refinement
    (:func:`refine_homography_by_warping`) for sub-pixel corner accuracy. The returned inlier
    mask belongs to the MAGSAC stage. None when no homography is found."""
    from shared.scenedb.features import FeatureConfig, extract_gray
    from shared.scenedb.images import load_gray

    ref = load_gray(ref_image)
    qry = load_gray(query_image)
    cfg = FeatureConfig(max_keypoints=max_keypoints)
    rf, qf = extract_gray(ref, cfg), extract_gray(qry, cfg)
    m = ratio_match(qf.root_sift(), rf.root_sift(), config.ratio)
    thr = config.ransac_threshold_px * max(1.0, max(qry.gray_u8.shape) / 640.0)
    h = find_homography(rf.xy_px[m.ref_idx], qf.xy_px[m.query_idx], config, thr)
    if h is None or not precise:
        return h
    H = refine_homography_by_warping(ref.gray_u8, qry.gray_u8, h.H_query_from_ref)
    return Homography(H, h.inliers)
