"""The depth odometer's forward speed fused into the ground EKF (:mod:`ground.odometry` measures
it): along the boresight while the heading is known, consecutive speeds' shared error accounted
for, or, while its speeds say the vehicle stands, a zero-velocity update in its place. One job; the
"standing" itself is :class:`ground.start_policy.StandingConfirmation`'s. No I/O."""

from __future__ import annotations

import math

from ground.fusion import COURSE_RESET_SIGMA_YAW_RAD
from shared.estimation.ins_ekf import CorrelatedStream


class SpeedFusion:
    """Fuses into ``fusion``'s EKF (:class:`ground.fusion.FixFusion`); ``standing``: the
    :class:`ground.start_policy.StandingConfirmation` each speed goes to first."""

    def __init__(self, fusion, standing) -> None:
        self.cfg, self.ekf, self.counts = fusion.cfg, fusion.ekf, fusion.journal.counts
        self.standing = standing
        self._stream = CorrelatedStream(self.cfg.ekf.odometry_correlation_s)

    def add(self, speed_mps: float, sigma_mps: float, now_s: float | None) -> bool:
        """The odometer's speed along the boresight, at the frame's time (= the state's); ``now_s``:
        the frame's arrival (process time, None if unknown). True when fused."""
        self.standing.observe_speed(speed_mps, sigma_mps, now_s)
        if not self.ekf.initialised:
            return False
        zupt_sigma = self.cfg.ekf.zupt_sigma_mps
        if zupt_sigma > 0.0 and now_s is not None and self.standing.standing(now_s):
            # standing: v = 0 (on either axis, whatever the heading) instead of the odometer's speed,
            # which reads false motion while the head pans
            r = self.ekf.update_zero_velocity(zupt_sigma)
            self.counts["zupt_accepted" if r.accepted else "zupt_rejected"] += 1
            return r.accepted
        if self.ekf.sigma_yaw_rad > COURSE_RESET_SIGMA_YAW_RAD:  # along which axis? (see the constraint)
            self.counts["speed_skipped_no_heading"] += 1
            return False
        # consecutive speeds share their error (see EkfConfig.odometry_correlation_s)
        k = self._stream.variance_factor(now_s) if now_s is not None else 1.0
        r = self.ekf.update_forward_speed(speed_mps, sigma_mps * math.sqrt(k))
        self.counts["speed_accepted" if r.accepted else "speed_rejected"] += 1
        return r.accepted
