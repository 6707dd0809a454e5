"""Target tracking: detections in the UAV frames -> gimbal rate commands (Eq. 13-15 as a loop).

- :class:`VehicleClassTargetDetector`: the sign detector's ``ground_vehicle`` class instead.
- :class:`MarkerTargetDetector`: the ArUco marker on the ground vehicle's roof
  (:class:`companion.marker.MarkerDetector`) behind the :class:`~companion.ports.TargetDetector`
  port.
- :func:`gimbal_rotation`: GIMBAL_DEVICE_ATTITUDE_STATUS + ATTITUDE -> ``R_ned_from_gimbal`` with
  the configured attitude model (flags honoured: vehicle-frame yaw + vehicle yaw).
- :func:`gimbal_axis_errors`: yaw/pitch joint errors towards a direction, regular near nadir,
  on either Euler branch and through the keyhole behind nadir (in :mod:`shared.estimation.tracking`).
- :class:`TargetTracker`: constant-velocity pixel track between detections (lost after
  ``lost_after_s``), the earth-frame line of sight of each detection (Eq. 13-15), its angular
  velocity for feed-forward, a PI rate controller whose gain is bounded by the measured loop
  delay, a cue from both vehicles' positions to acquire, and a search pattern when lost.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from companion.marker import MarkerDetector
from shared.estimation.tracking import (
    LosVectorRate,
    PiGains,
    PiRateController,
    PixelTrack,
    direction_ned,
    gimbal_axis_errors,
    los_ned_from_pixel,
    los_yaw_pitch_rates,
    max_stable_kp,
    search_pattern,
)
from shared.geometry.camera import CameraIntrinsics, yaw_pitch_from_ned
from shared.mavlink.gimbal_models import R_ned_from_gimbal

log = logging.getLogger(__name__)


class MarkerTargetDetector:
    """ArUco marker centres as the target detector port."""

    def __init__(self, dictionary: str, marker_id: int) -> None:
        self._det = MarkerDetector(dictionary, marker_id)

    def detect(self, image: np.ndarray) -> list[tuple[float, float]]:
        dets = sorted(self._det.detect(image), key=lambda d: -d.side_px)
        return [d.centre_px for d in dets]


class VehicleClassTargetDetector:
    """The sign detector's ``ground_vehicle`` class as the target detector port: the ground
    vehicle's box centre, no roof marker needed (onnxruntime by default; torch is not imported).
    ``model_path`` None = the shipped model."""

    def __init__(self, model_path: str | None = None, class_name: str = "ground_vehicle",
                 min_confidence: float = 0.4) -> None:
        from shared.detector.backends import load_detector

        if not 0.0 < min_confidence < 1.0:
            raise ValueError(f"min_confidence must be in (0, 1), got {min_confidence}")
        self._detector = load_detector(model_path)
        names = tuple(self._detector.class_names)
        if class_name not in names:
            raise ValueError(f"the detector model has no class {class_name!r} (it has {', '.join(names)})")
        self._class_id = names.index(class_name)
        self.min_confidence = min_confidence

    def detect(self, image: np.ndarray) -> list[tuple[float, float]]:
        det = self._detector.detect(image, conf=self.min_confidence)
        keep = np.asarray(det.classes) == self._class_id
        boxes, scores = np.asarray(det.boxes)[keep], np.asarray(det.scores)[keep]
        order = np.argsort(-scores)
        return [(float((boxes[i, 0] + boxes[i, 2]) / 2), float((boxes[i, 1] + boxes[i, 3]) / 2)) for i in order]


def gimbal_rotation(model, gimbal_sample, attitude_sample) -> np.ndarray:
    """``R_ned_from_gimbal`` (gimbal FRD, x = boresight) from decoded samples. The control loop's
    gimbal history and the FOV status read the same sample with the same ATTITUDE: the last few
    rotations are kept (a copy returned; the same bits, the same product)."""
    key = (model, gimbal_sample.q_wxyz, gimbal_sample.flags, attitude_sample.roll_rad, attitude_sample.pitch_rad,
           attitude_sample.yaw_rad)
    try:
        kept = _GIMBAL_R.get(key)
    except TypeError:  # an unhashable field: computed, never kept
        kept = key = None
    if kept is not None:
        return kept.copy()
    R = R_ned_from_gimbal(model, gimbal_sample.q_wxyz, gimbal_sample.flags, attitude_sample.roll_rad,
                          attitude_sample.pitch_rad, attitude_sample.yaw_rad)
    if key is not None:
        if len(_GIMBAL_R) >= 8:
            _GIMBAL_R.clear()
        _GIMBAL_R[key] = R.copy()
    return R


_GIMBAL_R: dict = {}


@dataclass(frozen=True)
class Look:
    """One detection: frame time (s), pixel (u, v), unit LOS (NED) and the gimbal rotation then."""

    t_s: float
    uv_px: tuple
    los_ned: np.ndarray
    R_ned_from_gimbal: np.ndarray


@dataclass(frozen=True)
class RateCommand:
    """Earth-frame yaw rate and pitch rate (rad/s), the tracker state that produced them, and
    the capture time of the newest frame used (for latency measurement)."""

    yaw_rate_rad_s: float
    pitch_rate_rad_s: float
    state: str
    frame_t_s: float | None


class TargetTracker:
    """States: ``waiting`` (no command yet), ``tracking`` (the target in view), ``cued`` (not in
    view, the partner's reported position known: aimed at it), ``searching`` (neither: a widening
    sweep around the last line of sight)."""

    CUE_HOLD_S = 1.0
    """A cue is kept this long after the last one (a late FOLLOW_TARGET does not start a search)."""

    def __init__(self, intrinsics: CameraIntrinsics, gains: PiGains, rate_max_rad_s: float, loop_delay_s: float,
                 lost_after_s: float = 1.0, feed_forward: bool = True, los_rate_tau_s: float = 0.3,
                 search_sweep_rate_rad_s: float = math.radians(15.0),
                 search_half_width_rad: float = math.radians(90.0), search_period_s: float = 6.0,
                 search_kp_per_s: float = 1.5) -> None:
        self.intrinsics = intrinsics
        self.gains = gains
        self.rate_max_rad_s = rate_max_rad_s
        self.min_loop_delay_s = loop_delay_s
        self.controller = PiRateController(gains, rate_max_rad_s, loop_delay_s)
        self.track = PixelTrack(lost_after_s=lost_after_s)
        self.los_rate = LosVectorRate(los_rate_tau_s)
        self.feed_forward = feed_forward
        self.search = (search_sweep_rate_rad_s, search_half_width_rad, search_period_s, search_kp_per_s)
        self.last_los: tuple[float, np.ndarray] | None = None  # t, unit LOS (NED)
        self.lost_since_s: float | None = None
        self.state = "waiting"
        self._cue: tuple[float, tuple[float, float]] | None = None  # (t, cue) last given
        self.events: list[str] = []
        self._last_cmd_t: float | None = None
        self.detections = 0
        self.frames = 0

    def set_loop_delay(self, delay_s: float) -> None:
        """Bound kp by the measured loop delay (never below the configured floor)."""
        d = max(delay_s, self.min_loop_delay_s)
        self.controller.kp = min(self.gains.kp_per_s, max_stable_kp(d))

    def _set_state(self, state: str, now_s: float, why: str) -> None:
        if state != self.state:
            text = f"tracker: {self.state} -> {state}: {why}"
            log.info(text)
            self.events.append(text)
            self.state = state
            if state == "searching":
                self.lost_since_s = now_s
                self.controller.reset()
                self.los_rate.reset()

    def on_frame(self, t_s: float, uv_px, R_ned_from_gimbal_: np.ndarray | None) -> Look | None:
        """One processed frame: ``uv_px`` the detection (None when not seen); the gimbal rotation at
        the frame time (None when the gimbal status is stale: the detection cannot be used)."""
        self.frames += 1
        if uv_px is None or R_ned_from_gimbal_ is None:
            return None
        self.detections += 1
        self.track.update(t_s, uv_px)
        los = los_ned_from_pixel(float(uv_px[0]), float(uv_px[1]), self.intrinsics, R_ned_from_gimbal_)
        if self.state != "tracking":
            self.los_rate.reset()
        self.los_rate.update(t_s, los)
        self.last_los = (t_s, los)
        self._set_state("tracking", t_s, "target detected")
        return Look(t_s, tuple(float(c) for c in uv_px), los, R_ned_from_gimbal_)

    def last_los_angles(self) -> tuple[float, float] | None:
        """Earth-frame (yaw, pitch) of the last detection's line of sight."""
        return None if self.last_los is None else yaw_pitch_from_ned(self.last_los[1])

    def command(self, now_s: float, R_ned_from_gimbal_: np.ndarray | None,
                cue: tuple[float, float] | None = None) -> RateCommand:
        """Rate command for this setpoint tick from the current gimbal rotation. ``cue``: the
        earth-frame (yaw, pitch) towards the partner from both vehicles' positions, used to acquire
        (and to centre the search) when the target is not in view."""
        dt = 0.0 if self._last_cmd_t is None else min(max(now_s - self._last_cmd_t, 0.0), 0.2)
        self._last_cmd_t = now_s
        if R_ned_from_gimbal_ is None:
            return RateCommand(0.0, 0.0, "no_gimbal_status", None)
        R = np.asarray(R_ned_from_gimbal_, float)
        if cue is not None:
            self._cue = (now_s, cue)
        elif self._cue is not None and now_s - self._cue[0] <= self.CUE_HOLD_S:
            cue = self._cue[1]  # a late FOLLOW_TARGET is not a lost partner (no flapping)
        if self.state == "tracking" and self.track.lost(now_s):
            self._set_state("cued" if cue is not None else "searching", now_s,
                            f"no detection for {self.track.lost_after_s:.1f} s"
                            + (": aiming at the partner's reported position" if cue is not None else ""))
        if self.state == "tracking" and self.last_los is not None:
            t0, d0 = self.last_los
            omega = self.los_rate.omega_rad_s if self.feed_forward else np.zeros(3)
            ahead = min(now_s - t0, 0.5)
            d = d0 + np.cross(omega, d0) * ahead  # constant-rate LOS prediction between frames
            d /= math.sqrt(d.dot(d))  # np.linalg.norm's own arithmetic for a vector, without its overhead
            err = gimbal_axis_errors(R, d)
            ff = los_yaw_pitch_rates(d, omega, self.rate_max_rad_s) if self.feed_forward else (0.0, 0.0)
            out = self.controller.step(err, dt, ff)
            return RateCommand(float(out[0]), float(out[1]), "tracking", t0)
        sweep, half, period, kp = self.search
        if cue is not None:
            # nothing in view and the partner's position known: aim at it, whenever it became known
            # (the first FOLLOW_TARGET may arrive after the first ticks)
            self._set_state("cued", now_s, "aiming at the partner's reported position (FOLLOW_TARGET)")
            ty, tp = cue
        else:
            if self.state in ("waiting", "cued"):
                self._set_state("searching", now_s, "no target yet and no cue" if self.state == "waiting"
                                else "the partner's position is no longer known")
            yaw_now, _ = yaw_pitch_from_ned(R[:, 0])
            centre = self.last_los_angles() or (self._cue[1] if self._cue is not None else (yaw_now, -1.05))
            ty, tp = search_pattern(now_s - self.lost_since_s, centre[0], centre[1], sweep, half, period)
        ey, ep = gimbal_axis_errors(R, direction_ned(ty, tp))
        lim = self.rate_max_rad_s
        # np.clip's values without its cost on a scalar
        return RateCommand(float(min(max(kp * ey, -lim), lim)), float(min(max(kp * ep, -lim), lim)), self.state, None)
