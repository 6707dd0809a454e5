"""Aerial ranging of signs by their size (Eq. 9-10) on the UAV's frames: another position source
of the UAV (``aerial_signs``), off by default (``[aerial] enabled``).

- :class:`AerialSignRecogniser` (vision side, slow): recognises the frame against the aerial scene
  database (``scenefix-db build --aerial --sizes-from GROUND.sqlite``), geofenced around the UAV's
  current estimate when it has one; optionally the detector's sign boxes first (else the
  recogniser's box-less path). For each matched feature with a known size and a stored outline
  it maps the reference outline into the frame with the feature's own homography: a
  :class:`SignObservation` (pixels only: no attitude needed here).
- :class:`AerialWorker`: runs the recogniser off the vision thread (its own thread, one frame
  pending at most: a newer frame replaces a waiting one; frames arriving faster than
  ``rate_hz`` are skipped), so a slow recognition never delays heartbeats or gimbal setpoints;
  in a simulated-clock run it processes inline (deterministic).
- The geometry (Eq. 10 range, Eq. 13-15 ray, camera = sign - z * ray, covariance, gates) runs on
  the control side in :meth:`companion.positions.PositionSolver.on_aerial`, with the gimbal
  attitude at the frame's time.

Every frame that yields nothing says why in ``counts`` (and a debug log line): no fix from the
recogniser (its reason), feature without size, no homography, outline outside the frame, ...
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from companion.ports import put_newest

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SignObservation:
    """One recognised sign in a UAV frame: its outline (4 px corners TL, TR, BR, BL), the
    database's id-level data (size m, normal ENU or None, WGS84 centre with altitude AMSL) and
    the number of verified matches."""

    feature_id: str
    outline_px: np.ndarray
    width_m: float
    height_m: float
    normal_enu: tuple[float, float, float] | None
    lat_deg: float
    lon_deg: float
    alt_m: float
    n_inliers: int
    size_source: str | None


@dataclass(frozen=True)
class AerialMeasurement:
    """What the aerial worker hands the control loop for one frame: capture time (companion clock,
    s), the recognised signs (maybe none), the scene id and the recogniser's latency (ms)."""

    t_frame_s: float
    signs: tuple[SignObservation, ...]
    scene_id: str | None
    latency_ms: float
    reason: str


def check_aerial_database(db) -> None:
    """Refuse a database aerial ranging cannot use, with a clear message: schema 1 (no sizes),
    or no feature with a size, an outline and a coordinate with an altitude."""
    if db.schema_version < 2:
        raise ValueError(f"{db.path}: scene database schema {db.schema_version} has no feature sizes: aerial "
                         "ranging is unavailable for it (rebuild it with this scenefix, from a survey with depth "
                         "or sizes: scenefix-db build --aerial --sizes-from GROUND.sqlite)")
    usable = sum(1 for p in db.photos for f in p.features
                 if f.has_size and f.corners_px is not None and f.has_coordinate and f.alt_m is not None)
    if usable == 0:
        raise ValueError(f"{db.path}: no feature has a size, an outline and a coordinate with altitude: aerial "
                         "ranging is unavailable (build it with scenefix-db build --aerial --sizes-from GROUND.sqlite "
                         "from an aerial survey with corners_px)")
    if db.view != "aerial":
        log.warning("%s: not marked as an aerial database (view %r): UAV frames may not match it", db.path, db.view)


class AerialSignRecogniser:
    """The slow half of aerial ranging (see the module docstring). ``frame_match_max_side_px``
    None = SIFT on the full-resolution frame (small signs need it)."""

    def __init__(self, database: str, geofence_radius_m: float = 150.0,
                 frame_match_max_side_px: int | None = None, detector=None, detector_min_confidence: float = 0.3,
                 min_outline_in_frame_frac: float = 0.9) -> None:
        import dataclasses

        from shared.scenedb.recognise import Recogniser, RecogniserConfig

        cfg = dataclasses.replace(RecogniserConfig(), frame_match_max_side_px=frame_match_max_side_px)
        self.recogniser = Recogniser(database, cfg)
        try:
            check_aerial_database(self.recogniser.db)
        except ValueError:
            self.recogniser.close()
            raise
        self.geofence_radius_m = geofence_radius_m
        self.detector = detector
        self.detector_min_confidence = detector_min_confidence
        self._sign_classes = None
        if detector is not None:
            names = tuple(detector.class_names)
            self._sign_classes = [i for i, n in enumerate(names) if n in ("road_sign", "shop_sign")]
        self.min_in_frame = min_outline_in_frame_frac
        self.counts: Counter = Counter()

    def close(self) -> None:
        self.recogniser.close()

    def _boxes(self, image: np.ndarray):
        if self.detector is None:
            return None
        det = self.detector.detect(image, conf=self.detector_min_confidence)
        keep = np.isin(np.asarray(det.classes), self._sign_classes)
        boxes = np.asarray(det.boxes)[keep]
        if len(boxes) == 0:
            self.counts["detector_no_sign_box"] += 1
            return None  # the recogniser's box-less path
        self.counts["detector_sign_boxes"] += 1
        return [tuple(float(v) for v in b) for b in boxes]

    def measure(self, t_frame_s: float, image: np.ndarray, prior_latlon_deg=None) -> AerialMeasurement:
        """Recognise ``image`` and return the signs it can range (pixels only)."""
        t0 = time.perf_counter()
        self.counts["frames"] += 1
        fence = {}
        if prior_latlon_deg is not None:
            fence = {"prior_lat_deg": prior_latlon_deg[0], "prior_lon_deg": prior_latlon_deg[1],
                     "radius_m": self.geofence_radius_m}
        res = self.recogniser.recognise(image, self._boxes(image), **fence)
        ms = (time.perf_counter() - t0) * 1000.0
        if not res.fix:
            self.counts[f"no_scene_{res.reason}"] += 1
            log.debug("aerial: no scene (%s: %s)", res.reason, res.detail)
            return AerialMeasurement(t_frame_s, (), None, ms, f"no_scene_{res.reason}")
        self.counts["scene_fixes"] += 1
        photo = self.recogniser.db.photos[res.candidates[0].photo_index]
        h, w = image.shape[:2]
        signs = []
        for rec, fm in zip(photo.features, res.features, strict=True):
            if not fm.passed:
                continue
            why = None
            if rec.feature_id is None or not rec.has_size:
                why = "feature_without_size"
            elif rec.corners_px is None:
                why = "feature_without_outline"
            elif not rec.has_coordinate or rec.alt_m is None:
                why = "feature_without_coordinate"
            elif fm.H_query_from_ref is None:
                why = "no_homography"
            if why is not None:
                self.counts[why] += 1
                log.debug("aerial: feature %s skipped (%s)", rec.feature_id, why)
                continue
            c = np.column_stack([np.asarray(rec.corners_px, float), np.ones(4)]) @ fm.H_query_from_ref.T
            if np.any(np.abs(c[:, 2]) < 1e-9) or not np.all(np.isfinite(c)):
                self.counts["degenerate_homography"] += 1
                continue
            q = c[:, :2] / c[:, 2:3]
            inside = np.mean((q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h))
            if inside < self.min_in_frame:
                self.counts["outline_outside_frame"] += 1
                continue
            signs.append(SignObservation(rec.feature_id, q, float(rec.width_m), float(rec.height_m), rec.normal_enu,
                                         float(rec.lat_deg), float(rec.lon_deg), float(rec.alt_m), int(fm.n_inliers),
                                         rec.size_source))
        self.counts["signs_observed"] += len(signs)
        return AerialMeasurement(t_frame_s, tuple(signs), res.scene_id, ms, "ok" if signs else "no_usable_sign")


class AerialWorker:
    """Runs :meth:`AerialSignRecogniser.measure` off the vision thread (``threaded``) or inline.

    ``submit`` never blocks: frames closer than 1 / ``rate_hz`` to the last accepted one are
    skipped; while the worker is busy a newer frame replaces the waiting one (counted). Results
    are read with :meth:`poll` by the control loop. ``prior_latlon_deg`` is set by the control
    loop (an atomic attribute write) and read when a frame is processed."""

    def __init__(self, recogniser: AerialSignRecogniser, rate_hz: float, threaded: bool = False) -> None:
        self.recogniser = recogniser
        self.period_s = 1.0 / rate_hz
        self.prior_latlon_deg: tuple[float, float] | None = None
        self._last_t: float | None = None
        self._in: queue.Queue = queue.Queue(maxsize=1)
        self._out: queue.Queue = queue.Queue(maxsize=8)
        self.replaced = 0
        self.errors = 0
        self._stop = threading.Event()
        self._thread = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="companion-aerial", daemon=True)
            self._thread.start()

    @property
    def counts(self) -> Counter:
        return self.recogniser.counts

    def submit(self, t_frame_s: float, image: np.ndarray) -> None:
        if self._last_t is not None and t_frame_s - self._last_t < self.period_s - 1e-6:
            return
        self._last_t = t_frame_s
        if self._thread is None:
            self._process(t_frame_s, image)
            return
        if put_newest(self._in, (t_frame_s, image)):
            self.replaced += 1

    def _process(self, t_frame_s: float, image: np.ndarray) -> None:
        try:
            m = self.recogniser.measure(t_frame_s, image, self.prior_latlon_deg)
        except Exception:  # a bad frame must not kill the worker: counted, logged
            self.errors += 1
            log.exception("aerial ranging failed on a frame")
            return
        put_newest(self._out, m)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                t_s, image = self._in.get(timeout=0.2)
            except queue.Empty:
                continue
            self._process(t_s, image)

    def poll(self) -> list[AerialMeasurement]:
        out = []
        while True:
            try:
                out.append(self._out.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.recogniser.close()
