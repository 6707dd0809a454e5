"""The depth odometer's forward speed fused into the ground EKF (:mod:`ground.odometry` measures
it): along the boresight while the heading is known, consecutive speeds' shared error accounted
for, or, while its speeds say the vehicle stands, a zero-velocity update in its place; a slow camera
moving sideways (:data:`SIDEWAYS_MPS`) has its sideways speed replace the no-side-slip constraint for a
while. One job; the
"standing" itself is :class:`ground.start_policy.StandingConfirmation`'s. No I/O."""

from __future__ import annotations

import math

from ground.fusion import COURSE_RESET_SIGMA_YAW_RAD
from shared.estimation.ins_ekf import CorrelatedStream

SIDEWAYS_MPS = 0.2
"""The odometer's sideways speed beyond this (and beyond 2 sigma) says the camera moves across its
own axis: not a wheeled vehicle's forward camera (a panned head, a hand-held one). At 3 sigma (0.375
m/s at the odometer's 0.125 m/s floor) ArduRover's 0.3-0.5 m/s creep back to its waypoint under a
panned head went unseen and the estimate fell 2.6 m behind."""
SIDEWAYS_MAX_FORWARD_MPS = 0.5
"""... read while the boresight speed is at most this: at driving speed the fit's sideways term is
not a measurement (the street scenario, head ahead, no sideways motion: +-0.25-1.6 m/s of it at 2-4 m/s,
in turns and while accelerating), and a camera panned across the motion reads little along it."""
SIDEWAYS_RUN = 2
"""Consecutive such readings that start the hold (one is an outlier as often as not: 35.2 s of the
street scenario, standing, read +0.34 m/s)."""
SIDEWAYS_HOLD_S = 1.0
"""Once started (or extended by another such reading), the no-side-slip constraint stays off this long
(IMU time) and every sideways reading meanwhile is fused in its place."""


class SpeedFusion:
    """Fuses into ``fusion``'s EKF (:class:`ground.fusion.FixFusion`); ``standing``: the
    :class:`ground.start_policy.StandingConfirmation` each speed goes to first; ``ins``: the
    :class:`ground.ins_driver.InsDriver` whose no-side-slip constraint a sideways camera holds off."""

    def __init__(self, fusion, standing, ins) -> None:
        self.fusion = fusion
        self.cfg, self.ekf, self.counts = fusion.cfg, fusion.ekf, fusion.journal.counts
        self.standing, self.ins = standing, ins
        self._stream = CorrelatedStream(self.cfg.ekf.odometry_correlation_s)
        self._sideways_run = 0

    def add(self, speed_mps: float, sigma_mps: float, now_s: float | None, lateral_mps: float | None = None,
            sigma_lateral_mps: float | None = None, interval_cam_s: tuple | None = None) -> bool:
        """The odometer's speed along the boresight, and its sideways one where measured (``lateral_mps``,
        to the right); ``interval_cam_s``: the camera times (t0, t1) of the frames it spans, whose mean
        speed it is (None or unknown times: taken as the speed at the state's time); ``now_s``: the
        frame's arrival (process time, None if unknown). True when the forward speed (or the standing's
        v = 0) was fused."""
        self.standing.observe_speed(speed_mps, sigma_mps, now_s, lateral_mps, sigma_lateral_mps)
        if not self.ekf.initialised:
            return False
        zupt_sigma = self.cfg.ekf.zupt_sigma_mps
        if zupt_sigma > 0.0 and now_s is not None and self.standing.standing(now_s):
            # standing: v = 0 (on either axis, whatever the heading) instead of the odometer's speed,
            # which reads false motion while the head pans
            r = self.ekf.update_zero_velocity(zupt_sigma)
            self.counts["zupt_accepted" if r.accepted else "zupt_rejected"] += 1
            self._measured(r.accepted, now_s)
            return r.accepted
        if self.ekf.sigma_yaw_rad > COURSE_RESET_SIGMA_YAW_RAD:  # along which axis? (see the constraint)
            self.counts["speed_skipped_no_heading"] += 1
            return False
        # consecutive speeds share their error (see EkfConfig.odometry_correlation_s): each weighs as a share
        # of one independent speed, but is judged by its own noise (widened, 0.12 m/s became ~0.33 m/s at
        # 5 frames/s and the gate let readings 0.5-4 m/s low in: the firmware-flown rover's speed 0.02-0.05 m/s
        # low while driving)
        k = self._stream.variance_factor(now_s) if now_s is not None else 1.0
        r = self.ekf.update_forward_speed(speed_mps + self._lead_mps(interval_cam_s), sigma_mps * math.sqrt(k),
                                          gate_sigma_mps=sigma_mps)
        self.counts["speed_accepted" if r.accepted else "speed_rejected"] += 1
        self._measured(r.accepted, now_s)
        self._sideways(speed_mps, lateral_mps, sigma_lateral_mps, k)
        return r.accepted

    def _lead_mps(self, interval_cam_s: tuple | None) -> float:
        """What carries a mean speed over the reading's frames to the state's time: the IMU's change of the
        boresight speed (:meth:`ground.ins_driver.InsDriver.boresight_speed_lead_mps`; 0 where unknown).
        Fused as the speed at the frame's time, a reading lagged by half its interval times the
        acceleration: the firmware-flown rover's drive-off at 1 m/s^2 and 3-4 frames/s read 0.1-0.2 m/s
        under the truth, the EKF's speed with it, and the estimate fell 1.1 m behind along the track."""
        if interval_cam_s is None or any(t is None or not math.isfinite(t) for t in interval_cam_s):
            return 0.0
        lead = self.ins.boresight_speed_lead_mps(float(interval_cam_s[0]), float(interval_cam_s[1]))
        if lead is None:
            self.counts["speed_interval_uncovered"] += 1
            return 0.0
        return lead

    def _measured(self, accepted: bool, now_s: float | None) -> None:
        """A speed (or v = 0) the EKF took: the velocity is measured, and the odometer carries the
        position (:meth:`ground.fusion.FixFusion.health_fix_age_s`) as of ``now_s``."""
        self.fusion.velocity_measured |= accepted
        if accepted and now_s is not None:
            self.fusion.last_motion_s = now_s

    def _sideways(self, speed_mps: float, lateral_mps: float | None, sigma_lateral_mps: float | None,
                  k: float) -> None:
        """The camera moving across its axis (:data:`SIDEWAYS_RUN` readings in a row beyond
        :data:`SIDEWAYS_MPS`, slow along it): no side-slip does not hold; while it is held off, what
        the odometer measures sideways replaces it (``k``: the stream's variance factor)."""
        if lateral_mps is None or sigma_lateral_mps is None or not (math.isfinite(lateral_mps)
                                                                     and math.isfinite(sigma_lateral_mps)):
            self._sideways_run = 0
            return
        sideways = abs(speed_mps) <= SIDEWAYS_MAX_FORWARD_MPS \
            and abs(lateral_mps) > max(2.0 * sigma_lateral_mps, SIDEWAYS_MPS)
        self._sideways_run = self._sideways_run + 1 if sideways else 0
        if self._sideways_run < SIDEWAYS_RUN and self.ins.no_sideslip_held_s <= 0.0:
            return
        if abs(speed_mps) > SIDEWAYS_MAX_FORWARD_MPS:  # driving on: the sideways term is no measurement
            return
        lat = self.ekf.update_lateral_speed(lateral_mps, sigma_lateral_mps * math.sqrt(k))
        self.counts["lateral_speed_accepted" if lat.accepted else "lateral_speed_rejected"] += 1
        self.fusion.velocity_measured |= lat.accepted
        if lat.accepted and self._sideways_run >= SIDEWAYS_RUN:
            self.ins.hold_no_sideslip(SIDEWAYS_HOLD_S)
