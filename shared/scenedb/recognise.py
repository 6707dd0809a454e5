"""Stage: recognition. One frame in, the geotagged scene it shows - or an honest "no fix" - out.

Pipeline per frame (Wang et al. 2025, section 2.2, made fast):

1. RootSIFT of the frame: the whole frame at ``features.detect_max_side_px`` (320) for retrieval;
   for matching, SIFT inside each detector box at full or upsampled resolution
   (:func:`~shared.scenedb.features.extract_boxes`, as the database's feature boxes were), or,
   without boxes, the whole frame at ``frame_match_max_side_px`` (640). Databases built without
   box features (schema-1 builds) match the whole-frame keypoints inside the boxes instead;
2. global retrieval: VLAD cosine similarity, top ``shortlist_k`` reference photos (optionally
   only photos within ``radius_m`` of a prior position);
3. per candidate photo: kNN + Lowe ratio test, then per feature (sign) a USAC_MAGSAC homography;
   alpha_i = verified matches of feature i;
4. Eq. 4 score with the priority gates (:mod:`shared.scenedb.scoring`);
5. decision: the best scene must pass a gate, reach ``min_score`` and beat the best scene *at
   another place* (farther than ``same_place_radius_m``) by ``margin_ratio`` (both ranked on
   ``ScoringConfig.rank_by``, default the weighted verified matches); otherwise no fix
   with reason ``"no_features"``, ``"no_candidate"``, ``"below_threshold"`` or ``"ambiguous"``;
6. position: Eq. 5 centroid of the passing features' coordinates when they have any, else the
   scene coordinate; a heuristic isotropic covariance from the number of verified matches.

``shortlist_k=None`` verifies every photo: the exhaustive, paper-style baseline.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from shared.geometry.geodesy import GeodeticOrigin, enu_from_geodetic, geodetic_from_enu
from shared.geometry.metrics import iou_matrix
from shared.geometry.scene_geometry import centroid_geodetic
from shared.scenedb.features import FeatureConfig, extract_boxes, extract_gray
from shared.scenedb.images import load_gray
from shared.scenedb.matching import MatchConfig, Matches, find_homography, ratio_match, ratio_match_similarity
from shared.scenedb.retrieval import GlobalIndex, project, vlad
from shared.scenedb.scoring import SceneScore, ScoringConfig, rank_value, scene_score
from shared.scenedb.store import SceneDatabase
from shared.scenedb.tiles import TiledRecogniser, is_tiled, open_tiles

log = logging.getLogger(__name__)

NO_FEATURES = "no_features"
NO_CANDIDATE = "no_candidate"
BELOW_THRESHOLD = "below_threshold"
AMBIGUOUS = "ambiguous"
NO_FIX_REASONS = (NO_FEATURES, NO_CANDIDATE, BELOW_THRESHOLD, AMBIGUOUS)


@dataclass(frozen=True)
class FrameGateConfig:
    """Whole-photo matches: a reference photo stored without feature boxes (a street walk, an
    aerial survey) is one big "feature", and Eq. 4's percentage gates, made for sign crops, say
    nothing about it. Such a match is verified geometrically instead; it passes when its
    USAC_MAGSAC homography has at least ``min_inliers`` inliers, they are at least
    ``min_inlier_share`` of the ratio-test matches and their convex hull covers at least
    ``min_spread`` of the frame (a few inliers on one repeated texture are no scene).

    Calibrated on real photos (benchmarks/README_scenedb.md, "real photos"): wrong-place and
    open-set pairs (600 German road scenes, 179 storefronts, Arezzo, Berlin, Helsinki against a
    Lund street walk and a Texas aerial survey) never gave more than 5 homography inliers with the
    product's features (9 in a full-resolution prototype); correct neighbours 20 to 1000.

    Position (``weight_power``, the ``georef_*`` map): see :meth:`Recogniser._decide_frame`;
    1-sigma per axis ``sqrt(sigma_floor_m ** 2 + (weighted spread + map residual variance) / n_eff)``."""

    min_inliers: int = 24
    min_inlier_share: float = 0.15
    min_spread: float = 0.03
    weight_power: float = 2.0
    sigma_floor_m: float = 3.0
    max_place_extent_m: float = 150.0
    """Two passing photos farther apart than ``same_place_radius_m`` are still one place when they
    pass this gate against each other (overlapping views) and lie within this distance."""
    georef: bool = True
    """Nadir surveys: map the frame's centre through the homography into a survey photo whose
    pixel -> ground map (a similarity: scale and rotation) is fitted from its own neighbours."""
    georef_radius_m: float = 80.0
    """Neighbours within this distance of a survey photo fit its pixel -> ground map..."""
    georef_min_neighbours: int = 3
    georef_max_rotation_deg: float = 45.0
    """...only those seen with the same heading (the homography turns them by at most this):
    a camera's GPS lags or leads its photo along the direction of travel, the same for every photo
    of one flight line and the opposite on the next (measured on the Caliterra survey: fit residuals
    15-30 m RMS with every neighbour, 2-8 m with same-heading ones)..."""
    georef_max_rms_frac: float = 0.5
    """...and the map is used only when it predicts the neighbours' positions to within this share
    of their distances (RMS): a street photo's homography (a facade, the camera moving forward)
    does not map ground positions, and fails this test."""

    def __post_init__(self) -> None:
        if self.min_inliers < 4:
            raise ValueError(f"frame.min_inliers must be >= 4 (a homography needs 4), got {self.min_inliers}")
        if not 0.0 <= self.min_inlier_share <= 1.0 or not 0.0 <= self.min_spread <= 1.0:
            raise ValueError("frame.min_inlier_share and frame.min_spread must be within [0, 1]")
        if self.weight_power < 0 or self.sigma_floor_m < 0 or self.max_place_extent_m < 0:
            raise ValueError("frame.weight_power, frame.sigma_floor_m and frame.max_place_extent_m must be >= 0")


@dataclass(frozen=True)
class RecogniserConfig:
    """Everything the recogniser decides with; defaults are the product settings."""

    features: FeatureConfig = field(default_factory=FeatureConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    shortlist_k: int | None = 6
    """Photos verified geometrically after retrieval; None = every photo (exhaustive baseline)."""
    faiss_min_photos: int = 50000
    """From this many photos the retrieval searches with faiss (when installed) instead of numpy:
    ``faiss_index`` ``flat`` (exact, the default) or ``hnsw`` (approximate; loses recall on whitened
    VLADs, :class:`~shared.scenedb.retrieval.GlobalIndex`)."""
    faiss_index: str = "flat"
    frame_max_side_px: int | None = 4096
    """Frames larger than this are downscaled on load (huge images)."""
    min_query_keypoints: int = 12
    same_place_radius_m: float = 30.0
    """A runner-up closer than this to the best scene is the same place, not an ambiguity."""
    sigma_floor_m: float = 3.0
    sigma_scale_m: float = 7.0
    """1-sigma position error = floor + scale * sqrt(min_inliers / inliers) (heuristic)."""
    box_margin_frac: float = 0.1
    """Databases built without box features: whole-frame keypoints this far outside a detector
    box still count as inside it."""
    frame_match_max_side_px: int | None = 640
    """Frames without detector boxes: SIFT for matching runs on the frame downscaled to this
    longest side (None = full resolution); retrieval always uses ``features.detect_max_side_px``."""
    frame_match_max_keypoints: int = 1500
    box_fallback_whole_frame: bool = False
    """Frames with detector boxes that give no fix are matched again as a whole frame (the
    coarse-to-fine path of frames without boxes): a sign the detector missed can still fix the
    scene. Costs the whole-frame passes on every frame without a fix."""
    cache_photos: int = 4096
    preload: bool = False
    frame: FrameGateConfig = field(default_factory=lambda: FrameGateConfig())
    """Reference photos without feature boxes (a survey of whole photos): the geometric gates and
    the position rule that replace Eq. 4 for them (:class:`FrameGateConfig`)."""

    def __post_init__(self) -> None:
        if self.shortlist_k is not None and self.shortlist_k < 1:
            raise ValueError(f"shortlist_k must be >= 1 or None, got {self.shortlist_k}")
        if self.faiss_index not in ("flat", "hnsw"):
            raise ValueError(f"faiss_index must be 'flat' or 'hnsw', got {self.faiss_index!r}")
        if self.same_place_radius_m < 0 or self.sigma_floor_m < 0 or self.sigma_scale_m < 0:
            raise ValueError("same_place_radius_m, sigma_floor_m and sigma_scale_m must be >= 0")


@dataclass(frozen=True)
class FeatureMatch:
    """Per-feature outcome for one reference photo."""

    priority: int
    n_keypoints: int
    n_matches: int
    n_inliers: int
    rate_pct: float
    threshold_pct: float
    weight: float
    passed: bool
    lat_deg: float | None = None
    lon_deg: float | None = None
    query_box_px: tuple[float, float, float, float] | None = None
    """(x1, y1, x2, y2) in query-frame pixels: the bounding box of this feature's RANSAC inlier
    keypoints in the frame (None when the feature has no homography). Where to read its depth."""
    H_query_from_ref: np.ndarray | None = None
    """This feature's own homography (reference photo -> query frame pixels, the sign's plane),
    None without one: maps the reference outline of the sign into the frame (aerial ranging)."""


@dataclass(frozen=True)
class Candidate:
    """A verified reference photo."""

    scene_index: int
    scene_id: str
    photo_index: int
    image: str
    retrieval_similarity: float
    score: float
    n_matches: int
    n_inliers: int
    features: tuple[FeatureMatch, ...]
    H_query_from_ref: np.ndarray | None
    rank_value: float = 0.0
    """What scenes are ranked and the margin is taken on (``ScoringConfig.rank_by``)."""
    n_cross_rejected: int = 0
    """Ratio-test matches dropped because another place's photo matched them almost as well."""
    whole_photo: bool = False
    """The reference photo has no feature boxes: verified by :class:`FrameGateConfig`, not Eq. 4."""
    inlier_share: float = 0.0
    """Whole-photo matches: homography inliers / ratio-test matches."""
    spread: float = 0.0
    """Whole-photo matches: area of the inliers' convex hull in the frame / the frame's area."""

    @property
    def passed(self) -> bool:
        return any(f.passed for f in self.features)


@dataclass(frozen=True)
class RecognitionResult:
    """Outcome of one frame. When ``fix`` is False, ``reason`` says why and the position fields
    are None. ``covariance_en_m2`` is the 2x2 (East, North) position covariance in m^2."""

    fix: bool
    reason: str | None
    detail: str
    latency_ms: float
    scene_id: str | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    heading_deg: float | None = None
    score: float | None = None
    feature_rates_pct: tuple[float, ...] = ()
    features: tuple[FeatureMatch, ...] = ()
    n_inliers: int = 0
    H_query_from_ref: np.ndarray | None = None
    covariance_en_m2: np.ndarray | None = None
    reference_image: str | None = None
    runner_up_scene_id: str | None = None
    runner_up_score: float | None = None
    n_query_keypoints: int = 0
    candidates: tuple[Candidate, ...] = ()

    def to_json_dict(self, image: str) -> dict:
        """The ``scenefix-db locate --json`` record."""
        d = {
            "image": image,
            "fix": self.fix,
            "lat_deg": self.lat_deg,
            "lon_deg": self.lon_deg,
            "scene_id": self.scene_id,
            "score": None if self.score is None else round(float(self.score), 6),
            "latency_ms": round(float(self.latency_ms), 2),
        }
        if not self.fix:
            d["reason"] = self.reason
        return d


def _dist(sim: np.ndarray) -> np.ndarray:
    """RootSIFT similarity (dot product of unit vectors) -> Euclidean distance."""
    return np.sqrt(np.maximum(2.0 - 2.0 * sim, 0.0))


def _no_fix(t0: float, reason: str, detail: str, **kw) -> RecognitionResult:
    return RecognitionResult(False, reason, detail, (time.perf_counter() - t0) * 1000.0, **kw)


def _fix(t0: float, best: Candidate, scene, lat_deg: float, lon_deg: float, cov_en_m2: np.ndarray, detail: str,
         runner: Candidate | None, common: dict) -> RecognitionResult:
    """A fix from the best candidate ``best`` of ``scene`` at (``lat_deg``, ``lon_deg``)."""
    return RecognitionResult(
        True, None, detail, (time.perf_counter() - t0) * 1000.0,
        scene_id=scene.scene_id,
        lat_deg=lat_deg,
        lon_deg=lon_deg,
        heading_deg=scene.heading_deg,
        score=best.score,
        feature_rates_pct=tuple(f.rate_pct for f in best.features),
        features=best.features,
        n_inliers=best.n_inliers,
        H_query_from_ref=best.H_query_from_ref,
        covariance_en_m2=cov_en_m2,
        reference_image=best.image,
        runner_up_scene_id=None if runner is None else runner.scene_id,
        runner_up_score=None if runner is None else runner.score,
        **common,
    )


def is_whole_photo(rec) -> bool:
    """True for a reference photo stored without feature boxes: its single feature is the whole
    photo (the build's default) and carries no coordinate of its own."""
    if len(rec.features) != 1:
        return False
    f = rec.features[0]
    x0, y0, x1, y1 = f.box_px
    return (not f.has_coordinate and x0 <= 0.5 and y0 <= 0.5
            and x1 >= rec.width_px - 0.5 and y1 >= rec.height_px - 0.5)


def homography_rotation_deg(H: np.ndarray) -> float:
    """The in-plane rotation of a homography's linear part (degrees, counter-clockwise in pixels)."""
    A = np.asarray(H, float)[:2, :2] / float(H[2, 2])
    return float(np.degrees(np.arctan2(A[1, 0] - A[0, 1], A[0, 0] + A[1, 1])))


def hull_share(xy_px: np.ndarray, width_px: float, height_px: float) -> float:
    """Area of the convex hull of ``xy_px`` as a share of the ``width_px`` x ``height_px`` frame."""
    if len(xy_px) < 3 or width_px <= 0 or height_px <= 0:
        return 0.0
    hull = cv2.convexHull(np.ascontiguousarray(xy_px, dtype=np.float32).reshape(-1, 1, 2))
    return float(cv2.contourArea(hull)) / (float(width_px) * float(height_px))


def _in_boxes(xy: np.ndarray, boxes_px, margin_frac: float) -> np.ndarray:
    keep = np.zeros(len(xy), bool)
    for box in boxes_px:
        x0, y0, x1, y1 = (float(v) for v in box)
        if x1 < x0:
            x0, x1 = x1, x0
        if y1 < y0:
            y0, y1 = y1, y0
        mx, my = margin_frac * (x1 - x0), margin_frac * (y1 - y0)
        keep |= (xy[:, 0] >= x0 - mx) & (xy[:, 0] <= x1 + mx) & (xy[:, 1] >= y0 - my) & (xy[:, 1] <= y1 + my)
    return keep


class Recogniser:
    """Scene recognition over one database, loaded once (metadata, global descriptors; local
    features through the database's LRU cache, or all at start with ``preload``).

    Not thread-safe: use one Recogniser per thread (they can share nothing but the file).
    """

    def __init__(self, database, config: RecogniserConfig | None = None) -> None:
        """``database``: a path (an SQLite scene database, or a tiled database's folder: all its
        tiles), an open :class:`SceneDatabase` (not closed by :meth:`close`), or a
        :class:`~shared.scenedb.tiles.MergedDatabase` (closed by :meth:`close`)."""
        self.config = config or RecogniserConfig()
        if isinstance(database, (str, Path)):
            if is_tiled(database):
                self.db = open_tiles(database, cache_photos=self.config.cache_photos, preload=self.config.preload)
            else:
                self.db = SceneDatabase(database, cache_photos=self.config.cache_photos, preload=self.config.preload)
            self._owns_db = True
        else:  # an open SceneDatabase, or a MergedDatabase of tiles (closed with the recogniser)
            self.db = database
            self._owns_db = not isinstance(database, SceneDatabase)
        self.index = GlobalIndex(self.db.global_matrix, faiss_min_photos=self.config.faiss_min_photos,
                                 faiss_index=self.config.faiss_index)
        self.whole_photo_db = bool(self.db.photos) and all(is_whole_photo(p) for p in self.db.photos)
        """Every reference photo is a whole photo (no feature boxes): detector boxes of a frame are
        not used, the whole frame is matched (:class:`FrameGateConfig`)."""
        self._near_cache: dict[int, np.ndarray] | None = None
        self._covis_cache: dict[tuple[int, int], bool] = {}
        self._georef_cache: dict[int, tuple[complex, float] | None] = {}
        self._scene_photos: dict[int, list[int]] | None = None
        self._scene_tree = None
        built = self.db.feature_config
        if built and any(
            built.get(k) != v for k, v in dataclasses.asdict(self.config.features).items() if k in built
        ):
            log.info("frame feature settings %s differ from the database's %s", self.config.features, built)

    def close(self) -> None:
        if self._owns_db:
            self.db.close()

    def __enter__(self) -> Recogniser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- geofence -------------------------------------------------------------------------------
    def _geofence(self, prior_lat_deg, prior_lon_deg, radius_m) -> np.ndarray | None:
        if prior_lat_deg is None and prior_lon_deg is None and radius_m is None:
            return None
        if prior_lat_deg is None or prior_lon_deg is None or radius_m is None:
            raise ValueError("a geofence needs prior_lat_deg, prior_lon_deg and radius_m together")
        if not radius_m > 0:
            raise ValueError(f"radius_m must be > 0, got {radius_m}")
        origin = GeodeticOrigin(float(prior_lat_deg), float(prior_lon_deg), 0.0)
        ll = self.db.scene_latlon_deg
        enu = enu_from_geodetic(ll[:, 0], ll[:, 1], np.zeros(len(ll)), origin)
        inside = np.hypot(enu[:, 0], enu[:, 1]) <= radius_m
        return inside[self.db.photo_scene_index]

    # -- verification ---------------------------------------------------------------------------
    def _verify(
        self,
        photo_index: int,
        q_xy: np.ndarray,
        q_desc: np.ndarray,
        similarity: float,
        threshold_px: float,
        background_sim: np.ndarray | None = None,
        sim: np.ndarray | None = None,
        frame_size_px: tuple[float, float] = (0.0, 0.0),
    ) -> Candidate:
        cfg = self.config
        rec = self.db.photos[photo_index]
        scene = self.db.scenes[rec.scene_index]
        pf = self.db.photo_features(photo_index)
        if sim is not None and len(pf.root_sift) >= 2:
            m = ratio_match_similarity(sim, cfg.match.ratio)
        else:
            m = ratio_match(q_desc, pf.root_sift, cfg.match.ratio)
        if is_whole_photo(rec):
            return self._verify_whole(photo_index, m, q_xy, float(similarity), threshold_px, frame_size_px)
        n_cross = 0
        if background_sim is not None and len(m):
            keep = m.dist < cfg.match.cross_scene_ratio * _dist(background_sim[m.query_idx])
            n_cross = int((~keep).sum())
            m = Matches(m.query_idx[keep], m.ref_idx[keep], m.dist[keep])
        n_feat = len(rec.features)
        n_kp = [f.n_keypoints for f in rec.features]
        n_matches = [0] * n_feat
        n_inliers = [0] * n_feat
        homographies: list[np.ndarray | None] = [None] * n_feat
        query_boxes: list[tuple[float, float, float, float] | None] = [None] * n_feat
        if len(m) >= cfg.scoring.min_inliers:
            feat_of_match = pf.feature_of_kp[m.ref_idx]
            for j in range(n_feat):
                sel = feat_of_match == j
                n_matches[j] = int(sel.sum())
                if n_matches[j] < max(cfg.match.min_matches, cfg.scoring.min_inliers):
                    continue
                h = find_homography(pf.xy_px[m.ref_idx[sel]], q_xy[m.query_idx[sel]], cfg.match, threshold_px)
                if h is not None:
                    n_inliers[j] = h.n_inliers
                    homographies[j] = h.H_query_from_ref
                    xy_in = q_xy[m.query_idx[sel]][h.inliers]
                    if len(xy_in):
                        query_boxes[j] = (float(xy_in[:, 0].min()), float(xy_in[:, 1].min()),
                                          float(xy_in[:, 0].max()), float(xy_in[:, 1].max()))
        else:
            feat_of_match = pf.feature_of_kp[m.ref_idx]
            for j in range(n_feat):
                n_matches[j] = int((feat_of_match == j).sum())
        sc: SceneScore = scene_score(n_inliers, n_matches, n_kp, rec.n_keypoints, cfg.scoring)
        feats = tuple(
            FeatureMatch(
                f.priority,
                n_kp[j],
                n_matches[j],
                n_inliers[j],
                float(sc.rates_pct[j]),
                float(sc.thresholds_pct[j]),
                float(sc.weights[j]),
                bool(sc.passed[j]),
                f.lat_deg,
                f.lon_deg,
                query_boxes[j],
                homographies[j],
            )
            for j, f in enumerate(rec.features)
        )
        passed = [j for j in range(n_feat) if sc.passed[j]]
        pick = passed[0] if passed else int(np.argmax(n_inliers)) if n_feat else None
        H = homographies[pick] if pick is not None else None
        return Candidate(
            rec.scene_index,
            scene.scene_id,
            photo_index,
            rec.image,
            float(similarity),
            sc.score,
            len(m),
            int(sum(n_inliers[j] for j in passed)),
            feats,
            H,
            rank_value(sc, cfg.scoring),
            n_cross,
        )

    def _verify_whole(self, photo_index: int, m: Matches, q_xy: np.ndarray, similarity: float,
                      threshold_px: float, frame_size_px: tuple[float, float]) -> Candidate:
        """A reference photo without feature boxes, verified by :class:`FrameGateConfig`: one
        homography over all ratio-test matches, its inliers, their share and their spread. The
        cross-scene ratio test is not applied: in a survey of overlapping photos the neighbours see
        the same facades, and the geometry (with the margin between places in :meth:`_decide_frame`)
        is what tells places apart."""
        cfg, gate = self.config, self.config.frame
        rec = self.db.photos[photo_index]
        scene = self.db.scenes[rec.scene_index]
        pf = self.db.photo_features(photo_index)
        f = rec.features[0]
        n_inl, share, spread, H, box = 0, 0.0, 0.0, None, None
        if len(m) >= max(cfg.match.min_matches, 4):
            h = find_homography(pf.xy_px[m.ref_idx], q_xy[m.query_idx], cfg.match, threshold_px)
            if h is not None:
                n_inl, H = h.n_inliers, h.H_query_from_ref
                xy_in = q_xy[m.query_idx][h.inliers]
                share = n_inl / max(len(m), 1)
                spread = hull_share(xy_in, *frame_size_px)
                if len(xy_in):
                    box = (float(xy_in[:, 0].min()), float(xy_in[:, 1].min()),
                           float(xy_in[:, 0].max()), float(xy_in[:, 1].max()))
        passed = n_inl >= gate.min_inliers and share >= gate.min_inlier_share and spread >= gate.min_spread
        fm = FeatureMatch(f.priority, f.n_keypoints, len(m), n_inl, 100.0 * share, 100.0 * gate.min_inlier_share,
                          1.0, passed, None, None, box, H)
        score = n_inl / rec.n_keypoints if passed and rec.n_keypoints else 0.0  # Eq. 4 with one feature
        return Candidate(rec.scene_index, scene.scene_id, photo_index, rec.image, similarity, score, len(m),
                         n_inl if passed else 0, (fm,), H, float(n_inl if passed else 0), 0, True, share, spread)

    def _covisible(self, photo_a: int, photo_b: int) -> bool:
        """True when two whole-photo reference photos pass the frame gate against each other (one
        homography over their ratio-test matches): they show a common scene, as the overlapping
        footprints of an aerial survey's neighbouring flight lines do. Cached per pair."""
        key = (min(photo_a, photo_b), max(photo_a, photo_b))
        hit = self._covis_cache.get(key)
        if hit is not None:
            return hit
        ok = self._pair_homography(photo_a, photo_b) is not None
        self._covis_cache[key] = ok
        return ok

    def _pair_homography(self, photo_ref: int, photo_dst: int):
        """Homography between two reference photos (``photo_ref`` pixels -> ``photo_dst`` pixels)
        when they pass the frame gate against each other, else None."""
        cfg, gate = self.config, self.config.frame
        fa, fb = self.db.photo_features(photo_ref), self.db.photo_features(photo_dst)
        rb = self.db.photos[photo_dst]
        m = ratio_match(fb.root_sift, fa.root_sift, cfg.match.ratio)
        if len(m) < gate.min_inliers:
            return None
        thr = cfg.match.ransac_threshold_px * max(1.0, max(rb.width_px, rb.height_px) / 640.0)
        h = find_homography(fa.xy_px[m.ref_idx], fb.xy_px[m.query_idx], cfg.match, thr)
        if h is None:
            return None
        xy_in = fb.xy_px[m.query_idx][h.inliers]
        if (h.n_inliers >= gate.min_inliers and h.n_inliers / len(m) >= gate.min_inlier_share
                and hull_share(xy_in, rb.width_px, rb.height_px) >= gate.min_spread):
            return h.H_query_from_ref
        return None

    def _georef(self, photo_index: int) -> tuple[complex, float] | None:
        """The pixel -> ground map of a whole-photo survey photo, fitted from its neighbours
        (:class:`FrameGateConfig` ``georef_*``): ``(z, rms_m)`` with ENU offset (east + i north) =
        z * (dx - i dy) for a pixel offset (dx, dy) from the photo's centre, or None when the
        photo has too few same-heading neighbours or the map does not predict them. Cached."""
        if photo_index in self._georef_cache:
            return self._georef_cache[photo_index]
        gate = self.config.frame
        rec = self.db.photos[photo_index]
        self._near_scenes(rec.scene_index)  # builds the scene KD-tree
        tree = self._scene_tree
        if self._scene_photos is None:
            self._scene_photos = {}
            for k, si in enumerate(self.db.photo_scene_index.tolist()):
                self._scene_photos.setdefault(si, []).append(k)
        here = tree.data[rec.scene_index]
        px, dm = [], []
        for si in tree.query_ball_point(here, gate.georef_radius_m):
            for j in self._scene_photos.get(si, []):
                if j == photo_index or not is_whole_photo(self.db.photos[j]):
                    continue
                H = self._pair_homography(j, photo_index)
                if H is None or abs(homography_rotation_deg(H)) > gate.georef_max_rotation_deg:
                    continue
                rj = self.db.photos[j]
                c = H @ np.array([rj.width_px / 2.0, rj.height_px / 2.0, 1.0])
                if not abs(c[2]) > 1e-9:
                    continue
                px.append(complex(c[0] / c[2] - rec.width_px / 2.0, -(c[1] / c[2] - rec.height_px / 2.0)))
                d = tree.data[si] - here
                dm.append(complex(d[0], d[1]))
        out = None
        if len(px) >= gate.georef_min_neighbours:
            p, d = np.array(px), np.array(dm)
            z = complex((np.conj(p) * d).sum() / max(float((np.abs(p) ** 2).sum()), 1e-12))
            rms_m = float(np.sqrt(np.mean(np.abs(z * p - d) ** 2)))
            if rms_m <= gate.georef_max_rms_frac * float(np.sqrt(np.mean(np.abs(d) ** 2))):
                out = (z, rms_m)
        self._georef_cache[photo_index] = out
        return out

    def _near_scenes(self, scene_index: int) -> np.ndarray:
        """Indices of the scenes within ``same_place_radius_m`` of ``scene_index`` (itself included):
        the same place. Chord distances between the scene coordinates at 0 m altitude (a KD-tree
        over them, built once), equal to the ground distance at this scale."""
        if self._near_cache is None:
            ll = self.db.scene_latlon_deg
            origin = GeodeticOrigin(float(ll[0, 0]), float(ll[0, 1]), 0.0)
            xyz = np.atleast_2d(enu_from_geodetic(ll[:, 0], ll[:, 1], np.zeros(len(ll)), origin))
            self._scene_tree = cKDTree(xyz.reshape(len(ll), 3))
            self._near_cache = {}
        near = self._near_cache.get(scene_index)
        if near is None:
            pts = self._scene_tree.data[scene_index]
            near = np.asarray(sorted(self._scene_tree.query_ball_point(pts, self.config.same_place_radius_m)),
                              dtype=np.int64)
            self._near_cache[scene_index] = near
        return near

    def _backgrounds(self, photos: np.ndarray, q_desc: np.ndarray, sims: list[np.ndarray]) -> list[np.ndarray | None]:
        """Per shortlisted photo, each query descriptor's best similarity to the shortlisted photos
        of *other places* (scenes farther than ``same_place_radius_m``): the cross-scene ratio test
        (``MatchConfig.cross_scene_ratio``) keeps a match only when it is clearly closer than that.
        A letter, a logo or a chain-store sign that other scenes have too is not distinctive.

        Linear in the shortlist (the exhaustive baseline verifies every photo): per query
        descriptor the best few photos are kept, and each photo's background is the first of them
        at another place (all photos only for the descriptors whose best few are all here)."""
        cfg = self.config
        n = len(photos)
        if cfg.match.cross_scene_ratio is None or n < 2:
            return [None] * n
        best = np.stack([s.max(axis=1, initial=-1.0) for s in sims])  # (photos, query descriptors)
        scenes = self.db.photo_scene_index[np.asarray(photos, dtype=np.int64)]
        k = min(n, 8)
        top = np.argpartition(-best, k - 1, axis=0)[:k] if k < n else np.repeat(np.arange(n)[:, None], best.shape[1], 1)
        top = np.take_along_axis(top, np.argsort(-np.take_along_axis(best, top, 0), axis=0, kind="stable"), 0)
        top_vals = np.take_along_axis(best, top, 0)
        top_scenes = scenes[top]
        cols = np.arange(best.shape[1])
        per_scene: dict[int, np.ndarray | None] = {}
        out: list[np.ndarray | None] = []
        for si in scenes.tolist():
            if si not in per_scene:
                near = self._near_scenes(si)
                far_rows = ~np.isin(scenes, near)
                if not far_rows.any():
                    per_scene[si] = None
                else:
                    far_top = ~np.isin(top_scenes, near)
                    has = far_top.any(axis=0)
                    bg = np.where(has, top_vals[far_top.argmax(axis=0), cols], -1.0)
                    if not has.all():
                        bg[~has] = best[far_rows][:, ~has].max(axis=0)
                    per_scene[si] = bg
            out.append(per_scene[si])
        return out

    # -- the query -------------------------------------------------------------------------------
    def recognise(
        self,
        frame,
        boxes_px=None,
        prior_lat_deg: float | None = None,
        prior_lon_deg: float | None = None,
        radius_m: float | None = None,
    ) -> RecognitionResult:
        """Recognise the scene in ``frame`` (path or image array, any depth/channels).

        Args:
            frame: image path or array.
            boxes_px: optional detector boxes (x0, y0, x1, y1) in frame pixels; only keypoints
                inside them (plus ``box_margin_frac``) are used. Ignored by a database of whole
                photos (``whole_photo_db``).
            prior_lat_deg, prior_lon_deg, radius_m: optional geofence around a prior position.
        """
        t0 = time.perf_counter()
        cfg = self.config

        def no_fix(reason: str, detail: str, **kw) -> RecognitionResult:
            return _no_fix(t0, reason, detail, **kw)

        if len(self.db.photos) == 0:
            return no_fix(NO_CANDIDATE, "the scene database is empty")
        allowed = self._geofence(prior_lat_deg, prior_lon_deg, radius_m)
        if self.whole_photo_db:
            boxes_px = None  # the survey has no signs to match inside the boxes: the whole frame is the scene
        img = load_gray(frame, max_side_px=cfg.frame_max_side_px)
        whole = extract_gray(img, cfg.features)
        fine_frame = False
        if boxes_px is not None and self.db.box_features:
            local, _ = extract_boxes(img, boxes_px, cfg.features)
        elif boxes_px is not None:
            local = whole.subset(_in_boxes(whole.xy_px, boxes_px, cfg.box_margin_frac))
        else:
            local = whole
            fine_frame = self.db.box_features and cfg.frame_match_max_side_px != cfg.features.detect_max_side_px
        photos = sims = None
        if len(whole) >= cfg.min_query_keypoints or len(local) >= cfg.min_query_keypoints:
            g = project(vlad(whole.root_sift(), self.db.vocabulary), self.db.pca_mean, self.db.pca_components)
            photos, sims = self.index.search(g, cfg.shortlist_k, allowed)
        res = first = self._decide(t0, img, local, photos, sims)
        if boxes_px is not None and self.db.box_features and cfg.box_fallback_whole_frame and not res.fix:
            res = self._decide(t0, img, whole, photos, sims)
            fine_frame = cfg.frame_match_max_side_px != cfg.features.detect_max_side_px
        if fine_frame and not res.fix:
            # Coarse-to-fine: small signs need the frame's full resolution (a second SIFT pass).
            fine = extract_gray(
                img,
                dataclasses.replace(
                    cfg.features,
                    detect_max_side_px=cfg.frame_match_max_side_px,
                    max_keypoints=cfg.frame_match_max_keypoints,
                ),
            )
            if photos is None and len(fine) >= cfg.min_query_keypoints:
                g = project(vlad(whole.root_sift(), self.db.vocabulary), self.db.pca_mean, self.db.pca_components)
                photos, sims = self.index.search(g, cfg.shortlist_k, allowed)
            res = self._decide(t0, img, fine, photos, sims)
        if not res.fix and boxes_px is not None and res is not first:
            # The reason that concerns the detector's boxes, with the time of every pass.
            return dataclasses.replace(first, latency_ms=(time.perf_counter() - t0) * 1000.0)
        return res

    def _shared_sign(self, best: Candidate, ranked) -> Candidate | None:
        """The candidate at another place (farther than ``same_place_radius_m``) whose passed
        features cover every passed feature of ``best`` in the frame (their inlier boxes overlap by
        ``MatchConfig.shared_sign_iou``), or None. The same sign in the frame then passes its gate at
        two places: a sign several places have (a chain store's logo), which says nothing about which
        of them this is, whichever scores higher. None when ``shared_sign_iou`` is None.
        (Counting the other place's features with ``min_inliers`` inliers under their gate as well
        removed the last unfenced wrong fix of worlds 3-5, but cost 1-2 correct unfenced fixes per
        world: benchmarks/README_scenedb.md.)"""
        iou_min = self.config.match.shared_sign_iou
        if iou_min is None:
            return None
        mine = [f.query_box_px for f in best.features if f.passed and f.query_box_px is not None]
        if not mine:
            return None
        here = set(self._near_scenes(best.scene_index).tolist())
        for c in ranked:
            if c.scene_index in here:
                continue
            theirs = [f.query_box_px for f in c.features if f.passed and f.query_box_px is not None]
            if theirs and bool((iou_matrix(mine, theirs).max(axis=1) >= iou_min).all()):
                return c
        return None

    def _decide_frame(self, t0: float, cands: list[Candidate], nq: int,
                      frame_size_px: tuple[float, float]) -> RecognitionResult:
        """The decision for whole-photo references (:class:`FrameGateConfig`).

        Neighbours are one place, not rivals: the passing photos are linked into places by single
        linkage, two photos closer than ``same_place_radius_m`` being one place (a survey of
        overlapping photos is a chain: 2-16 m apart on a street walk, 9 m in an aerial survey, so
        every photo that sees what the frame sees joins the chain, whatever the chain's length).
        Two photos farther apart are one place too when they pass the gate against each other
        and lie within ``max_place_extent_m`` (overlapping views: neighbouring flight lines).
        The place of the photo with the most inliers is the fix. Another place is a rival only
        when it is linked to no photo of the fix (so it lies well beyond the fix's claimed
        accuracy) and its best photo has more than 1 / ``margin_ratio``
        of the best inliers, or when its inliers cover the same part of the frame as the best
        photo's (``MatchConfig.shared_sign_iou`` of their boxes: a view both places have, as the
        shared-sign rule of the sign path): then the frame is ``ambiguous``.

        Position: the frame's centre mapped through each photo's homography and fitted
        pixel -> ground map where the photo has one (:meth:`_georef`, nadir surveys), else the
        photos' own coordinates; averaged with weights inliers ** ``weight_power`` (better than the
        best photo's coordinate when the frame lies between survey photos). 1-sigma per axis:
        ``sqrt(sigma_floor_m ** 2 + (weighted spread + the maps' residual variance) / n_eff)``."""
        cfg, gate = self.config, self.config.frame
        common = {"n_query_keypoints": nq, "candidates": tuple(sorted(cands, key=lambda c: -c.n_inliers))}
        passing = sorted((c for c in cands if c.passed), key=lambda c: (c.n_inliers, c.spread), reverse=True)
        if not passing:
            best = max(cands, key=lambda c: (c.features[0].n_inliers, c.n_matches))
            fm = best.features[0]
            return _no_fix(
                t0, BELOW_THRESHOLD,
                f"best photo {best.image!r}: {fm.n_inliers} homography inliers of {best.n_matches} matches "
                f"(share {best.inlier_share:.2f}, spread {best.spread:.3f}); the gate asks >= {gate.min_inliers}, "
                f">= {gate.min_inlier_share:.2f}, >= {gate.min_spread:.3f}",
                score=0.0, **common,
            )
        ll = self.db.scene_latlon_deg[[c.scene_index for c in passing]]
        origin = GeodeticOrigin(float(ll[0, 0]), float(ll[0, 1]), 0.0)
        enu = np.atleast_2d(enu_from_geodetic(ll[:, 0], ll[:, 1], np.zeros(len(ll)), origin))[:, :2]
        best = passing[0]
        place = np.zeros(len(passing), bool)
        place[0] = True
        rival = None
        while True:
            # single linkage: grow the place through every photo within the radius of one of it
            grew = True
            while grew:
                d = np.linalg.norm(enu[:, None, :] - enu[None, place, :], axis=2).min(axis=1)
                new = (~place) & (d <= cfg.same_place_radius_m)
                grew = bool(new.any())
                place |= new
            k = next((i for i in range(len(passing)) if not place[i]), None)
            if k is None:
                rival = None
                break
            rival = passing[k]
            d_best_m = float(np.linalg.norm(enu[k] - enu[0]))
            if d_best_m <= gate.max_place_extent_m and self._covisible(best.photo_index, rival.photo_index):
                place[k] = True  # the two survey photos see one another's scene: overlapping views
                continue
            break
        iou_min = cfg.match.shared_sign_iou
        box_best = best.features[0].query_box_px
        for c, here in zip(passing, place, strict=True):
            box = c.features[0].query_box_px
            if here or iou_min is None or box is None or box_best is None:
                continue
            if float(iou_matrix([box_best], [box])[0, 0]) >= iou_min:
                # the same part of the frame verifies at a place that neither lies near the fix nor
                # sees it: a view both places have (a repeated facade, a chain store): not distinctive
                return _no_fix(
                    t0, AMBIGUOUS,
                    f"the part of the frame that fixes {best.image!r} ({best.n_inliers} inliers) passes at "
                    f"{c.image!r} too ({c.n_inliers} inliers), another place: not distinctive",
                    runner_up_scene_id=c.scene_id, runner_up_score=c.score, score=best.score, **common,
                )
        if rival is not None and best.n_inliers < cfg.scoring.margin_ratio * rival.n_inliers:
            d_m = float(np.linalg.norm(enu[passing.index(rival)] - enu[0]))
            return _no_fix(
                t0, AMBIGUOUS,
                f"photo {best.image!r} ({best.n_inliers} inliers) vs {rival.image!r} ({rival.n_inliers} inliers) "
                f"{d_m:.0f} m away, not linked by other photos within {cfg.same_place_radius_m:.0f} m nor "
                f"seeing one another: margin below {cfg.scoring.margin_ratio}",
                runner_up_scene_id=rival.scene_id, runner_up_score=rival.score, score=best.score, **common,
            )
        members = [c for c, here in zip(passing, place, strict=True) if here]
        xy = enu[place]
        w = np.array([c.n_inliers for c in members], float) ** gate.weight_power
        how = "weighted mean of the photos' coordinates"
        fit_var = 0.0
        if gate.georef:
            est, wg, var = [], [], []
            cx, cy = frame_size_px[0] / 2.0, frame_size_px[1] / 2.0
            for c, pos, wc in zip(members, xy, w, strict=True):
                g = None if abs(homography_rotation_deg(c.H_query_from_ref)) > gate.georef_max_rotation_deg \
                    else self._georef(c.photo_index)
                if g is None:
                    continue
                rc = self.db.photos[c.photo_index]
                try:
                    q = np.linalg.solve(c.H_query_from_ref, np.array([cx, cy, 1.0]))
                except np.linalg.LinAlgError:
                    continue
                if not abs(q[2]) > 1e-9:
                    continue
                off = g[0] * complex(q[0] / q[2] - rc.width_px / 2.0, -(q[1] / q[2] - rc.height_px / 2.0))
                if abs(off) > gate.max_place_extent_m:
                    continue
                est.append(pos + np.array([off.real, off.imag]))
                wg.append(wc)
                var.append(g[1] ** 2 / 2.0)
            if est:
                xy, w = np.array(est), np.array(wg)
                fit_var = float(np.dot(w / w.sum(), var))
                how = f"the frame's centre through {len(est)} survey photo(s)' fitted ground maps"
        w = w / w.sum()
        n_eff = 1.0 / float((w**2).sum())  # Kish's effective number of photos
        mean = (w[:, None] * xy).sum(axis=0)
        spread2 = float((w * ((xy - mean) ** 2).sum(axis=1)).sum()) / 2.0  # per axis
        sigma2 = gate.sigma_floor_m**2 + (spread2 + fit_var) / n_eff
        scene = self.db.scenes[best.scene_index]
        if len(xy) == 1 and not fit_var:  # one photo's own coordinate: exactly, not through ENU
            lat, lon = scene.lat_deg, scene.lon_deg
        else:
            lat, lon, _ = geodetic_from_enu(np.array([mean[0], mean[1], 0.0]), origin)
        return _fix(t0, best, scene, float(lat), float(lon), np.eye(2) * sigma2,
                    f"ok: {len(members)} photo(s) of one place, best {best.image!r} with {best.n_inliers} inliers; "
                    f"position: {how}", rival, common)

    def _decide(self, t0: float, img, local, photos, sims) -> RecognitionResult:
        """Verify the shortlisted ``photos`` against the query keypoints ``local`` and decide."""
        cfg = self.config

        def no_fix(reason: str, detail: str, **kw) -> RecognitionResult:
            return _no_fix(t0, reason, detail, **kw)
        nq = len(local)
        if nq < cfg.min_query_keypoints:
            return no_fix(
                NO_FEATURES,
                f"{nq} keypoints in the frame (need {cfg.min_query_keypoints})",
                n_query_keypoints=nq,
            )
        q_desc = local.root_sift()
        q_xy = local.xy_px
        if photos is None or photos.size == 0:
            return no_fix(NO_CANDIDATE, "no reference photo inside the geofence", n_query_keypoints=nq)
        threshold_px = cfg.match.ransac_threshold_px * max(
            1.0, max(img.original_width_px, img.original_height_px) / 640.0
        )
        # One similarity matrix per shortlisted photo, shared by the cross-scene background and
        # the ratio test.
        sim_mats = [q_desc @ self.db.photo_features(int(p)).root_sift.T for p in photos]
        whole = [is_whole_photo(self.db.photos[int(p)]) for p in photos]
        backgrounds = [None] * len(photos) if all(whole) else self._backgrounds(photos, q_desc, sim_mats)
        frame_size = (float(img.original_width_px), float(img.original_height_px))
        cands = [
            self._verify(int(p), q_xy, q_desc, float(s), threshold_px, bg, sm, frame_size)
            for p, s, bg, sm in zip(photos, sims, backgrounds, sim_mats, strict=True)
        ]
        if cands and all(c.whole_photo for c in cands):
            return self._decide_frame(t0, cands, nq, frame_size)
        # Best photo per scene, scenes by their rank value (ScoringConfig.rank_by).
        per_scene: dict[int, Candidate] = {}
        for c in cands:
            cur = per_scene.get(c.scene_index)
            if cur is None or (c.rank_value, c.n_inliers) > (cur.rank_value, cur.n_inliers):
                per_scene[c.scene_index] = c
        ranked = sorted(per_scene.values(), key=lambda c: (c.rank_value, c.n_inliers), reverse=True)
        best = ranked[0]
        common = {"n_query_keypoints": nq, "candidates": tuple(ranked)}
        if not best.passed or best.score < cfg.scoring.min_score:
            shared_ = sorted((c for c in ranked if c.n_cross_rejected >= cfg.scoring.min_inliers),
                             key=lambda c: c.n_cross_rejected, reverse=True)
            if len(shared_) >= 2:
                return no_fix(
                    AMBIGUOUS,
                    f"scenes {shared_[0].scene_id!r} and {shared_[1].scene_id!r} share their features "
                    f"({shared_[0].n_cross_rejected} and {shared_[1].n_cross_rejected} matches fail the cross-scene "
                    "ratio test): not distinctive",
                    runner_up_scene_id=shared_[1].scene_id,
                    score=best.score,
                    **common,
                )
            return no_fix(
                BELOW_THRESHOLD,
                f"best scene {best.scene_id!r}: score {best.score:.4f}, no feature above its gate",
                score=best.score,
                **common,
            )
        here = set(self._near_scenes(best.scene_index).tolist())
        runner = next((c for c in ranked[1:] if c.rank_value > 0 and c.scene_index not in here), None)
        if runner is not None and best.rank_value < cfg.scoring.margin_ratio * runner.rank_value:
            return no_fix(
                AMBIGUOUS,
                f"scene {best.scene_id!r} ({best.score:.4f}) vs {runner.scene_id!r} ({runner.score:.4f}): "
                f"margin below {cfg.scoring.margin_ratio}",
                runner_up_scene_id=runner.scene_id,
                runner_up_score=runner.score,
                **common,
            )
        other = self._shared_sign(best, ranked)
        if other is not None:
            return no_fix(
                AMBIGUOUS,
                f"the sign(s) that fix scene {best.scene_id!r} pass at {other.scene_id!r} too (another place): "
                "a sign both places have (a chain store's), not distinctive",
                runner_up_scene_id=other.scene_id,
                runner_up_score=other.score,
                **common,
            )
        scene = self.db.scenes[best.scene_index]
        coords = [
            (f.lat_deg, f.lon_deg)
            for f in best.features
            if f.passed and f.lat_deg is not None and f.lon_deg is not None
        ]
        if coords:
            lat_deg, lon_deg = centroid_geodetic([c[0] for c in coords], [c[1] for c in coords])
        else:
            lat_deg, lon_deg = scene.lat_deg, scene.lon_deg
        sigma_m = cfg.sigma_floor_m + cfg.sigma_scale_m * math.sqrt(
            cfg.scoring.min_inliers / max(best.n_inliers, 1)
        )
        return _fix(t0, best, scene, float(lat_deg), float(lon_deg), np.eye(2) * sigma_m**2, "ok", runner, common)


def open_recogniser(database: str | Path, config=None, window_radius_m: float | None = None,
                    start_latlon: tuple | None = None):
    """What a vehicle opens for ``scene.database``: a :class:`Recogniser` on a database file, or on a
    tiled folder a :class:`~shared.scenedb.tiles.TiledRecogniser` whose window holds the tiles within
    ``window_radius_m`` of the vehicle (None: every tile, one recogniser)."""
    if is_tiled(database) and window_radius_m is not None:
        return TiledRecogniser(database, window_radius_m, lambda db: Recogniser(db, config), start_latlon)
    return Recogniser(database, config)
