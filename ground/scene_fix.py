"""The vision stages of the ground process, one frame in, at most one scene fix out:

detect signs (:mod:`shared.detector`; whole-frame matching when the detector is off or finds
nothing) -> recognise the scene (:class:`shared.scenedb.Recogniser`, geofenced around the EKF's
estimate) -> range each matched feature in the depth image (Eq. 6-7: median of the valid depth
pixels in a small window at the centre of the feature's box in the frame; features of other
scenes are never in the match) -> camera position (Eq. 8, exact form, with the EKF's heading; or
the 2-sign resection, which also gives the heading) with a covariance from the depth noise, the
heading error and the match (:mod:`shared.geometry.scene_fix_geometry`).

The heading (the D435i has no magnetometer) comes from the matched reference photo's heading
plus the rotation between the two views recovered from the homography (decomposed, so that the
baseline does not leak into it; :func:`shared.geometry.scene_fix_geometry.heading_from_reference`) when the
survey's photo poses are configured, or from a 2-sign resection; it starts the EKF and corrects
its heading at every fix.

A database whose matched features carry no coordinate (whole photos, ``scenefix-db build`` from a
manifest with only ``image``: the scene coordinate is the survey photo's GPS, i.e. where the survey
camera stood) gives the camera position directly: a ``photo`` fix at the recogniser's position with
the recogniser's covariance, no depth needed (a phone walk has none). Every stage's time is
measured (``StageTimes``) for the latency benchmark.
"""

from __future__ import annotations

import csv
import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ground.camera import Frame
from shared.geometry.geodesy import GeodeticOrigin, enu_from_geodetic
from shared.geometry.ranging import RangedFeature, locate_camera, range_features, size_range_feature
from shared.geometry.scene_fix_geometry import (
    eq8_fix_covariance_ne,
    heading_from_reference,
    mean_eq8_position_en,
    resection_covariance_ne,
)

log = logging.getLogger(__name__)

SIGN_CLASSES = ("road_sign", "shop_sign")


@dataclass
class StageTimes:
    """Seconds spent per stage for one frame."""

    detect_s: float = 0.0
    recognise_s: float = 0.0
    range_s: float = 0.0
    total_s: float = 0.0


@dataclass(frozen=True)
class SceneFix:
    """A camera fix at camera time ``t_s``: ``pos_ne_m`` in the EKF's local NED plane with its 2x2
    covariance; ``heading_rad`` / ``sigma_heading_rad`` when the fix observed the heading
    (resection, reference photo) else None; ``method`` (``resection``, ``eq8``, ``eq8_size``, ``photo``)."""

    t_s: float
    pos_ne_m: np.ndarray
    cov_ne_m2: np.ndarray
    heading_rad: float | None
    sigma_heading_rad: float | None
    method: str
    scene_id: str
    n_features: int
    ranges_m: tuple = ()
    reference_image: str | None = None
    """The survey photo the match was made against: two fixes from the same photo are not
    independent (the same homography gives the same heading, right or wrong)."""
    landmark: tuple | None = None
    """For an Eq. 8 fix computed with the EKF's own heading: (mean landmark NE m, mean camera
    offset (forward, right) m, NE covariance without the heading's share m^2), fused by
    :meth:`shared.estimation.ins_ekf.PlanarInsEkf.update_landmark` (position and heading) instead of as an
    independent position whose covariance counts the filter's heading error again."""


@dataclass
class FrameOutcome:
    """What one frame produced: a fix or the reason there is none, and the stage times."""

    fix: SceneFix | None
    reason: str
    times: StageTimes = field(default_factory=StageTimes)
    heading_only: tuple | None = None
    """(heading_rad, sigma_rad) from the reference photo when no position could be made."""
    reference_key: tuple | None = None
    """(scene_id, reference_image) of ``heading_only``: repeats of one photo are one observation."""


def load_reference_poses(path: str | Path) -> dict[str, float]:
    """``image -> heading_rad`` from a survey CSV with ``image`` and ``heading_deg`` columns."""
    out = {}
    with Path(path).open(newline="") as fh:
        for row in csv.DictReader(fh):
            h = (row.get("heading_deg") or "").strip()
            if h:
                out[row["image"].strip()] = math.radians(float(h) % 360.0)
    if not out:
        raise ValueError(f"{path}: no image/heading_deg rows")
    return out


def sign_boxes(detector, image_bgr, min_confidence: float, max_regions: int) -> list[tuple]:
    """The boxes the scene recogniser gets from the detector: sign regions (one per sign, whichever
    sign class scores it) from ``min_confidence`` (0: the model's per-class thresholds), best
    first, at most ``max_regions``."""
    det = detector.detect(image_bgr, conf=min_confidence or None)
    return det.sign_regions(SIGN_CLASSES)[:max_regions]


class SceneFixer:
    """The stages, built once. ``recogniser``: a :class:`shared.scenedb.Recogniser`;
    ``detector``: an object with ``detect(image_bgr, conf)`` returning
    :class:`shared.detector.decode.Detections` (None = whole-frame matching);
    ``scene_cfg``: :class:`ground.config.SceneConfig`; ``origin``: the EKF's origin (may be set later)."""

    def __init__(self, recogniser, scene_cfg, detector=None, reference_headings: dict | None = None) -> None:
        self.recogniser = recogniser
        self.detector = detector
        self.cfg = scene_cfg
        self.reference_headings = reference_headings or {}
        self.counts: Counter = Counter()

    def _detect(self, frame: Frame):
        if self.detector is None:
            return None
        boxes = sign_boxes(self.detector, frame.color_bgr, self.cfg.detector_min_confidence,
                           self.cfg.detector_max_regions)
        if not boxes:
            self.counts["no_detection"] += 1
            return None  # whole-frame matching: the detector may miss a sign the matcher finds
        return boxes

    def process(self, frame: Frame, origin_fn: Callable[[float, float], GeodeticOrigin],
                prior_latlon: tuple | None, prior_sigma_m: float | None, heading: tuple | None) -> FrameOutcome:
        """One frame. ``origin_fn(lat_deg, lon_deg)``: the EKF's local origin (set at the first fix
        when not configured); ``prior_latlon`` / ``prior_sigma_m``: the EKF's estimate for the
        geofence (None = search everywhere); ``heading``: (yaw_rad, sigma_rad) from the EKF or None."""
        t_start = time.perf_counter()
        times = StageTimes()
        boxes = self._detect(frame)
        t1 = time.perf_counter()
        times.detect_s = t1 - t_start
        kw = {}
        if prior_latlon is not None and self.cfg.geofence_radius_m > 0:
            kw = {"prior_lat_deg": prior_latlon[0], "prior_lon_deg": prior_latlon[1],
                  "radius_m": self.cfg.geofence_radius_m + 3.0 * float(prior_sigma_m or 0.0)}
        res = self.recogniser.recognise(frame.color_bgr, boxes_px=boxes, **kw)
        t2 = time.perf_counter()
        times.recognise_s = t2 - t1

        def done(fix, reason, heading_only=None) -> FrameOutcome:
            times.range_s = time.perf_counter() - t2
            times.total_s = time.perf_counter() - t_start
            self.counts[reason] += 1
            key = None if heading_only is None else (res.scene_id, res.reference_image)
            return FrameOutcome(fix, reason, times, heading_only, key)

        if not res.fix:
            return done(None, f"no_scene:{res.reason}")
        origin = origin_fn(float(res.lat_deg), float(res.lon_deg))
        ref_heading = self._reference_heading(res, frame)
        if not any(f.passed and f.lat_deg is not None and f.lon_deg is not None for f in res.features):
            return done(self._photo_fix(frame.t_s, res, origin, ref_heading), "fix_photo")
        feats = []
        for f in res.features:
            if not f.passed or f.query_box_px is None or f.n_inliers < self.cfg.min_inliers:
                continue
            lm = None
            if f.lat_deg is not None and f.lon_deg is not None:
                lm = tuple(enu_from_geodetic(f.lat_deg, f.lon_deg, origin.alt_m, origin)[:2])
            feats.append((f"p{f.priority}", f.query_box_px, lm))
        ranged = range_features(frame.depth_raw, frame.depth_scale_m, frame.intrinsics, feats,
                                window_px=self.cfg.depth_window_px, min_depth_m=self.cfg.min_depth_m,
                                max_depth_m=self.cfg.max_depth_m)
        ranged = [r for r in ranged if r.landmark_en_m is not None]
        if not ranged and self.cfg.size_ranging:
            sized = self._size_ranged(res, frame, origin)
            if sized:
                fix = self._fix_from_sizes(frame.t_s, res.scene_id, sized, heading, ref_heading)
                if fix is not None:
                    return done(replace(fix, reference_image=res.reference_image), "fix_size")
        if not ranged:
            return done(None, "no_depth", ref_heading)
        fix = self._fix(frame.t_s, res.scene_id, ranged, heading, ref_heading)
        if fix is not None:
            fix = replace(fix, reference_image=res.reference_image)
        return done(fix, "fix")

    def _photo_fix(self, t_s: float, res, origin, ref_heading) -> SceneFix:
        """The survey camera's position (the scene coordinate of features without one) as the
        camera's, with the recogniser's covariance (East/North -> North/East) or, without one,
        ``sigma_floor_m``; the reference photo's heading when the survey poses are configured."""
        e, n = enu_from_geodetic(float(res.lat_deg), float(res.lon_deg), origin.alt_m, origin)[:2]
        c = res.covariance_en_m2
        cov = np.eye(2) * self.cfg.sigma_floor_m ** 2 if c is None else np.array([[c[1, 1], c[1, 0]],
                                                                                [c[0, 1], c[0, 0]]], float)
        hdg = ref_heading
        return SceneFix(t_s, np.array([n, e], float), cov, None if hdg is None else hdg[0],
                        None if hdg is None else hdg[1], "photo", res.scene_id, sum(f.passed for f in res.features),
                        reference_image=res.reference_image)

    def _size_ranged(self, res, frame: Frame, origin) -> list:
        """(RangedFeature, sigma_z) of the matched photo's signs ranged by their size (Eq. 10,
        :func:`shared.geometry.ranging.size_range_feature`): those with a size and a coordinate in the
        database and their own homography in this frame."""
        db = getattr(self.recogniser, "db", None)
        if db is None or not res.candidates:
            return []
        photo = db.photos[res.candidates[0].photo_index]
        if len(photo.features) != len(res.features):
            return []
        c = self.cfg
        out = []
        for rec, fm in zip(photo.features, res.features, strict=True):
            if not fm.passed or fm.n_inliers < c.min_inliers or fm.H_query_from_ref is None:
                continue
            if not rec.has_size or not rec.has_coordinate:
                self.counts["size_range_no_size"] += 1
                continue
            lm = tuple(enu_from_geodetic(rec.lat_deg, rec.lon_deg, origin.alt_m, origin)[:2])
            got = size_range_feature(rec.feature_id or f"p{rec.priority}", rec.box_px, fm.H_query_from_ref,
                                     float(rec.height_m), frame.intrinsics, lm, c.size_range_sigma_px,
                                     min_height_px=c.size_range_min_px, max_range_m=c.size_range_max_m,
                                     width_m=float(rec.width_m), min_range_m=c.size_range_min_m)
            if got is None:
                self.counts["size_range_refused"] += 1
                continue
            out.append(got)
        return out

    def _fix_from_sizes(self, t_s: float, scene_id: str, sized: list, heading, ref_heading) -> SceneFix | None:
        """Eq. 8 on size ranges (no resection: their range errors are too large to fix a heading)."""
        return self._eq8_fix(t_s, scene_id, [r for r, _ in sized], heading, ref_heading, "eq8_size",
                             [sz for _, sz in sized])

    def _eq8_fix(self, t_s: float, scene_id: str, ranged: list[RangedFeature], heading, ref_heading, method: str,
                 range_sigmas_m=None) -> SceneFix | None:
        """Eq. 8 (mean over the features) with the EKF's heading, or the reference photo's when the
        EKF has none, and its covariance (depth noise, or ``range_sigmas_m``)."""
        c = self.cfg
        use = heading if heading is not None else ref_heading
        if use is None:
            self.counts["no_heading"] += 1
            return None
        yaw, s_yaw = use
        s_yaw = max(float(s_yaw), math.radians(c.sigma_heading_deg) if heading is not None else 0.0)
        z = np.array([r.depth_m for r in ranged])
        xb = np.array([r.lateral_m for r in ranged])
        L = np.array([r.landmark_en_m for r in ranged])
        e, n = mean_eq8_position_en(L, z, xb, yaw)
        cov = eq8_fix_covariance_ne(z, xb, yaw, s_yaw, c.depth_sigma_at_1m_m, c.sigma_floor_m,
                                    range_sigmas_m=range_sigmas_m)
        landmark = None
        if heading is not None:  # the EKF's heading: a landmark measurement of position and heading
            cov0 = eq8_fix_covariance_ne(z, xb, yaw, 0.0, c.depth_sigma_at_1m_m, c.sigma_floor_m,
                                         range_sigmas_m=range_sigmas_m)
            L_mean = L.mean(axis=0)
            landmark = (np.array([L_mean[1], L_mean[0]]), np.array([float(np.mean(z)), float(np.mean(xb))]), cov0)
        hdg = ref_heading  # an independent, absolute heading observation: fused as such
        return SceneFix(t_s, np.array([n, e]), cov, None if hdg is None else hdg[0], None if hdg is None else hdg[1],
                        method, scene_id, len(ranged), tuple(z), landmark=landmark)

    def _reference_heading(self, res, frame: Frame) -> tuple | None:
        """(heading_rad, sigma_rad) of the camera from the reference photo + homography."""
        if res.reference_image is None or res.H_query_from_ref is None:
            return None
        ref = self.reference_headings.get(res.reference_image)
        if ref is None:
            return None
        intr = frame.intrinsics
        K = np.array([[intr.fx_px, 0, intr.cx_px], [0, intr.fy_px, intr.cy_px], [0, 0, 1.0]])
        try:
            hdg = heading_from_reference(ref, res.H_query_from_ref, K)
        except ValueError:
            return None
        return hdg, math.radians(self.cfg.heading_init_sigma_deg)

    def _fix(self, t_s: float, scene_id: str, ranged: list[RangedFeature], heading, ref_heading) -> SceneFix | None:
        c = self.cfg
        z = np.array([r.depth_m for r in ranged])
        xb = np.array([r.lateral_m for r in ranged])
        L = np.array([r.landmark_en_m for r in ranged])
        if len(ranged) >= 2:
            cam = locate_camera(ranged, L.mean(axis=0), None)
            if cam is not None and cam.method == "resection":
                spread = float(np.max(np.ptp(np.stack([xb, z], axis=1), axis=0)))
                cov, s_hdg = resection_covariance_ne(cam.rms_residual_m, spread, float(np.mean(z)), len(ranged),
                                                     c.depth_sigma_at_1m_m, c.sigma_floor_m)
                if cam.rms_residual_m <= 1.5:
                    e, n = cam.position_en_m
                    return SceneFix(t_s, np.array([n, e]), cov, cam.heading_rad, s_hdg, "resection", scene_id,
                                    len(ranged), tuple(z))
                self.counts["resection_residual"] += 1
        return self._eq8_fix(t_s, scene_id, ranged, heading, ref_heading, "eq8")
