"""When the ground EKF may start on scene fixes, and when a provisional start is confirmed or
restarted (the rules are in :mod:`ground.estimator`'s module notes):

- :func:`agree`: two position (+ heading) observations within 3 sigma (+ the motion possible).
- :class:`StartPolicy`: the start on two agreeing fixes (confirmed when they come from two photos
  or scenes, provisional when from one), and an independent fix against a provisional start
  (agreeing: confirmed; disagreeing: restarted on it).
- :class:`StandingConfirmation`: the start's own photo again while the vehicle stands, its views
  following the gyro: confirmed once enough of them agree.

Policy only: the starts and updates themselves are :class:`ground.fusion.FixFusion`'s.
"""

from __future__ import annotations

import logging
import math
from collections import deque

import numpy as np

from ground.evidence import STILL_SPEED_MPS, StillWindow

log = logging.getLogger(__name__)

INIT_CONFIRM_S = 5.0
"""A first scene fix must be confirmed by a second, agreeing one within this time."""
INIT_CANDIDATES = 8
"""Recent first scene fixes kept to find an agreeing (preferably independent) pair."""
STILL_CONFIRM_FIXES = 3
"""Agreeing fixes of the start's own photo, standing, that confirm a provisional start ..."""
STILL_CONFIRM_S = 0.3
"""... spread over at least this long (consecutive frames of one instant are one look) ..."""
STILL_CONFIRM_PAN_RAD = math.radians(8.0)
"""... and over at least this much camera rotation (the gyro's): each view's heading (the photo's
tag + that view's homography) must follow the gyro. A camera that does not turn sees one view: the
same homography every time, whose heading error repetition cannot reveal; it stays provisional."""
STILL_CONFIRM_TRACK_RAD = math.radians(2.0)
"""How closely each view's heading change (from the first view) must equal the gyro's: a wrong
homography decomposition does not follow the gyro (measured on the street scenario: within 0.1 deg
over 11 deg of pan)."""


def agree(pos_a, cov_a, hdg_a, pos_b, cov_b, hdg_b, dt_s: float, max_speed_mps: float) -> tuple[bool, float, float]:
    """Two position (NE, m, with covariance) + heading ((rad, sigma rad) or None) observations within
    3 sigma, plus the motion possible at ``max_speed_mps`` in ``dt_s``: (agree, separation m,
    heading difference rad)."""
    sep = float(np.linalg.norm(np.asarray(pos_a) - np.asarray(pos_b)))
    tol = 3.0 * math.sqrt(np.trace(cov_a) + np.trace(cov_b)) + max_speed_mps * abs(dt_s)
    dh = 0.0
    ok = sep <= tol
    if hdg_a is not None and hdg_b is not None:
        dh = abs(math.remainder(hdg_a[0] - hdg_b[0], 2 * math.pi))
        ok = ok and dh <= 3.0 * math.hypot(hdg_a[1], hdg_b[1])
    return ok, sep, dh


class StartPolicy:
    """Scene fixes before the start and against a provisional one, acted on through ``fusion``
    (:class:`ground.fusion.FixFusion`: its EKF, trust and journal)."""

    def __init__(self, fusion) -> None:
        self.fusion = fusion
        self.cfg, self.ekf, self.trust, self.journal = fusion.cfg, fusion.ekf, fusion.trust, fusion.journal
        self.counts = fusion.journal.counts
        self._candidates: deque = deque(maxlen=INIT_CANDIDATES)  # (now_s, fix, heading, key)

    def try_start(self, fix, heading, key, now_s: float) -> bool:
        """One recognition is not trusted to start the filter: a second, agreeing one confirms it. An
        agreeing pair from two photos / scenes starts it confirmed; a pair from one photo, provisional."""
        if heading is None and not self.fusion.has_imu:
            heading = (0.0, math.pi)  # nothing rotates an IMU: the heading may stay unknown
        if heading is None:
            self.journal.once("init_no_heading", "scene fix without a heading: waiting for one (resection, "
                                                 "reference photo or the UAV's course) to start the EKF", logging.INFO)
            return False
        while self._candidates and now_s - self._candidates[0][0] > INIT_CONFIRM_S:
            self._candidates.popleft()
        agreeing, disagree = [], None
        for t0, f0, h0, k0 in self._candidates:
            ok, sep, dh = agree(fix.pos_ne_m, fix.cov_ne_m2, heading, f0.pos_ne_m, f0.cov_ne_m2, h0, now_s - t0,
                                self.cfg.ekf.max_speed_mps)
            if ok:
                agreeing.append(k0)
            elif disagree is None:
                disagree = (sep, dh)
        self._candidates.append((now_s, fix, heading, key))
        if not agreeing:
            if disagree is not None:
                self.counts["init_disagree"] += 1
                log.info("scene fixes disagree (%.1f m, %.0f deg apart): not starting the EKF on them", disagree[0],
                         math.degrees(disagree[1]))
            else:
                self.journal.once("init_wait_confirm", "first scene fix: waiting for a second, agreeing one to start "
                                                       "the EKF", logging.INFO)
            return False
        independent = [k for k in agreeing if k != key]
        self._candidates.clear()
        sigma = math.sqrt(max(np.linalg.eigvalsh(fix.cov_ne_m2)))
        if independent:
            self.fusion.initialise(fix.pos_ne_m, sigma, heading[0], heading[1], now_s,
                                   f"scene {fix.scene_id} ({fix.method}), confirmed by an independent fix "
                                   f"({independent[0][0]}, photo {independent[0][1]})", keys={key, independent[0]},
                                   kind="scene")
        else:
            self.counts["provisional_starts"] += 1
            self.fusion.initialise(fix.pos_ne_m, sigma, heading[0], heading[1], now_s,
                                   f"scene {fix.scene_id} ({fix.method}), two fixes of one photo ({key[1]})",
                                   confirmed=False, keys={key}, kind="scene")
        return True

    def check_provisional(self, fix, heading, key, now_s: float) -> bool:
        """An independent scene fix against a provisional start: agreeing (position and heading with
        the state) confirms it and is fused; disagreeing restarts the filter on it, still provisional."""
        e, fusion = self.ekf, self.fusion
        if self.trust.after_blind and heading is not None:
            self.trust.after_blind = False
            fusion.restart(fix, heading, now_s, ": first fix after a blind interval", {key})
            return True
        if heading is None:  # made with the EKF's own heading: it cannot vouch for it
            return fusion.position_update(fix.pos_ne_m, fix.cov_ne_m2, now_s, "scene", None, key)
        state_hdg = (e.yaw_rad, e.sigma_yaw_rad)
        ok, sep, dh = agree(fix.pos_ne_m, fix.cov_ne_m2, heading, e.position_ne_m, e.P[0:2, 0:2], state_hdg, 0.0,
                            self.cfg.ekf.max_speed_mps)
        if ok and fusion.position_update(fix.pos_ne_m, fix.cov_ne_m2, now_s, "scene", heading, key):
            self.trust.confirm(self.journal, f"provisional start confirmed by an independent fix (scene {key[0]}, "
                                             f"photo {key[1]})")
            return True
        # both photos are now "seen": only a third, agreeing view confirms
        fusion.restart(fix, heading, now_s, f": an independent fix disagreed with the provisional start by "
                                            f"{sep:.1f} m / {math.degrees(dh):.0f} deg", {key} | self.trust.init_keys)
        return True


class StandingConfirmation:
    """The standing confirmation of a provisional start (see the module notes of
    :mod:`ground.estimator`): the odometer's "standing" (:class:`ground.evidence.StillWindow`) and
    the standing fixes of the start's photo; fused through ``fusion``
    (:class:`ground.fusion.FixFusion`); ``ins``: :class:`ground.ins_driver.InsDriver` (is the IMU live)."""

    def __init__(self, fusion, ins) -> None:
        self.fusion, self.ins = fusion, ins
        self.cfg, self.ekf, self.trust, self.journal = fusion.cfg, fusion.ekf, fusion.trust, fusion.journal
        self.counts = fusion.journal.counts
        self._still = StillWindow(STILL_SPEED_MPS)  # the odometer's speeds since it last said "standing"
        self._fixes: list = []  # standing fixes of the start's photo: (now_s, pos, cov, heading, ranges, yaw)

    def observe_speed(self, speed_mps: float, sigma_mps: float, now_s: float | None, lateral_mps: float | None = None,
                      sigma_lateral_mps: float | None = None) -> None:
        """One depth-odometer reading (forward, and sideways where measured); motion starts the count
        of standing fixes again."""
        if not self._still.observe(speed_mps, sigma_mps, now_s, lateral_mps, sigma_lateral_mps):
            self._fixes.clear()

    def standing(self, now_s: float) -> bool:
        """The depth odometer has said "standing" for its last readings and the IMU is live."""
        return self._still.still() and self.ins.imu_live(now_s) and not self.trust.after_blind

    def confirm(self, fix, heading, now_s: float) -> bool:
        """One fix of the start's own photo: True when it completed the standing confirmation."""
        if not self.standing(now_s) or heading is None:
            self._fixes.clear()
            return False
        e = self.ekf
        ranges = tuple(fix.ranges_m) if fix.ranges_m else ()
        entry = (now_s, np.asarray(fix.pos_ne_m, float), np.asarray(fix.cov_ne_m2, float), heading, ranges,
                 float(e.yaw_rad))
        dh = abs(math.remainder(heading[0] - e.yaw_rad, 2 * math.pi))
        if dh > 3.0 * math.hypot(heading[1], e.sigma_yaw_rad):
            self.counts["still_confirm_heading_disagrees"] += 1
            self._fixes.clear()
            return False
        self._fixes = [f for f in self._fixes if f[0] >= self._still.since_s] + [entry]
        fixes = list(self._fixes)
        if len(fixes) < STILL_CONFIRM_FIXES or fixes[-1][0] - fixes[0][0] < STILL_CONFIRM_S:
            return False
        yaws = np.unwrap([f[5] for f in fixes])
        if float(np.ptp(yaws)) < STILL_CONFIRM_PAN_RAD:
            self.counts["still_confirm_one_view"] += 1
            return False
        for f in fixes[1:]:
            d_photo = math.remainder(f[3][0] - fixes[0][3][0], 2 * math.pi)
            d_gyro = math.remainder(f[5] - fixes[0][5], 2 * math.pi)
            if abs(d_photo - d_gyro) > STILL_CONFIRM_TRACK_RAD:
                self.counts["still_confirm_not_tracking"] += 1
                self._fixes = [fixes[-1]]
                return False
        mean = np.mean([f[1] for f in fixes], axis=0)
        for _, p, c, _, _, _ in fixes:
            d = p - mean
            if float(d @ np.linalg.solve(c, d)) > 9.0 * 2:  # chi-square 2 dof, ~3 sigma
                self.counts["still_confirm_spread"] += 1
                self._fixes = [fixes[-1]]
                return False
        lens = {len(f[4]) for f in fixes}
        if len(lens) == 1 and lens != {0}:  # the same signs ranged every time: their depth must agree
            z = np.array([f[4] for f in fixes], float)
            sig = np.maximum(self.cfg.scene.depth_sigma_at_1m_m * z.mean(axis=0) ** 2, 0.05)
            if np.any(np.abs(z - z.mean(axis=0)) > 3.0 * sig):
                self.counts["still_confirm_ranges"] += 1
                self._fixes = [fixes[-1]]
                return False
        cov = fixes[-1][2]
        if not self.fusion.position_update(mean, cov, now_s, "scene"):
            self._fixes.clear()
            return False
        self.trust.confirm(self.journal, f"provisional start confirmed standing: {len(fixes)} agreeing fixes of one "
                                         f"photo over {fixes[-1][0] - fixes[0][0]:.1f} s, consistent ranges, headings "
                                         f"following the gyro over {math.degrees(float(np.ptp(yaws))):.0f} deg of "
                                         f"camera rotation")
        self.counts["confirmed_standing"] += 1
        self._fixes = []
        return True
