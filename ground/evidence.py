"""What counts as new evidence for the ground EKF (see :mod:`ground.estimator`'s module notes):
which scene fixes are independent of each other, when a survey photo's heading or position is a
repeat (and what a repeated position is worth, :func:`repeat_covariance`), and when the depth
odometer says the vehicle stands. Bookkeeping only: no filter, no I/O."""

from __future__ import annotations

import math

import numpy as np

REF_HEADING_REPEAT_S = 30.0
"""A survey photo's heading (reference heading + homography) is fused at most once in this time:
consecutive frames matched to one photo share its error (its tag, the parallax of the view), and
fusing each as independent would shrink the heading sigma around a wrong heading."""
STILL_SPEED_MPS = 0.15
"""Standing: every depth-odometer speed within 3 sigma (at least 0.3 m/s) of zero, their mean below this,
and the mean of the last :data:`STILL_RECENT` too."""
STILL_RECENT = 3
"""... readings whose mean must also be below :data:`STILL_SPEED_MPS`: a vehicle braking to a stop and then
creeping back (ArduRover reversing 1.2 m onto its waypoint at 0.2-0.3 m/s, each reading within 3 sigma
of zero) kept the whole window's mean under it (the braking's readings cancelling the creep's), and the
zero-velocity updates held the estimate still, 0.25-0.36 m/s off the truth while claiming 0.11-0.16."""


def fix_key(fix) -> tuple:
    """What makes two scene fixes independent: a different scene or a different survey photo."""
    return (fix.scene_id, getattr(fix, "reference_image", None))


class PhotoHeadingMemory:
    """When each survey photo (a :func:`fix_key`) last gave a fused heading (process time)."""

    def __init__(self, repeat_s: float = REF_HEADING_REPEAT_S, max_keys: int = 256) -> None:
        self.repeat_s = repeat_s
        self.max_keys = max_keys
        self.fused_s: dict = {}

    def remember(self, key, now_s: float) -> None:
        self.fused_s[key] = now_s

    def repeat(self, key, now_s: float | None) -> bool:
        """True when ``key``'s photo already gave a heading within ``repeat_s`` (its error is
        shared: not a new observation); else remembers this one."""
        if key is None or now_s is None:
            return False
        t0 = self.fused_s.get(key)
        if t0 is not None and 0.0 <= now_s - t0 < self.repeat_s:
            return True
        self.fused_s[key] = now_s
        if len(self.fused_s) > self.max_keys:
            self.fused_s = {k: t for k, t in self.fused_s.items() if now_s - t < self.repeat_s}
        return False


SAME_PLACE_M = 0.5
"""A survey photo's position fix is a *repeat* when the filter stands within this of where it was at
that photo's previous fix: the same view from the same place (a stand, a pan of the head, a crawl),
whose error (the scene's coordinate, the ranging, the homography) the earlier fix already carried.
Driving at 2.5 m/s or more, 5 frames/s are further apart than this (each a new viewpoint)."""


class PhotoPositionMemory:
    """Where the filter stood (NE, m) when each survey photo (a :func:`fix_key`) last gave a position
    fix that was fused as a new view (a repeat does not move it: a slow crawl is the same view until
    it has gone ``same_place_m`` from there); :meth:`repeat` says whether a new one is from the same
    place."""

    def __init__(self, same_place_m: float = SAME_PLACE_M, max_keys: int = 256) -> None:
        self.same_place_m = same_place_m
        self.max_keys = max_keys
        self.at_ne_m: dict = {}

    def remember(self, key, pos_ne_m) -> None:
        if key is None:
            return
        self.at_ne_m.pop(key, None)  # most recent last: the oldest go first when full
        self.at_ne_m[key] = np.array(pos_ne_m, dtype=float)
        if len(self.at_ne_m) > self.max_keys:
            del self.at_ne_m[next(iter(self.at_ne_m))]

    def repeat(self, key, pos_ne_m) -> bool:
        at = None if key is None else self.at_ne_m.get(key)
        return at is not None and float(np.hypot(*(np.asarray(pos_ne_m, dtype=float) - at))) < self.same_place_m

    def clear(self) -> None:
        self.at_ne_m.clear()


REPEAT_NOTHING_NEW = 1e6
"""A repeat's variance factor along a direction where the state already knows as much as the view
(in units of the fix's own variance there): it adds nothing there."""


def repeat_covariance(prior_cov_m2, fix_cov_m2) -> np.ndarray | None:
    """The covariance with which a repeated view's fix (:class:`PhotoPositionMemory`) is fused: in
    each direction it brings the state's position variance back to the fix's own at most, never
    below it (a repeat cannot say more than the view said once), and where the state is already
    surer (from the first time, or from the no-side-slip constraint across the track) it adds
    nothing. With R = L L^T and the prior P whitened by it, L^-1 P L^-T = V diag(mu) V^T: along each
    eigenvector the factor is mu / (mu - 1) (the posterior 1 / (1/mu + (mu-1)/mu) = 1, the fix's own)
    where mu > 1, else :data:`REPEAT_NOTHING_NEW`; the result is L V diag(f) V^T L^T. Round
    covariances: R p / (p - r). None when no direction is left (only a check against the state)."""
    P = np.asarray(prior_cov_m2, dtype=float)
    R = np.asarray(fix_cov_m2, dtype=float)
    if P.shape != (2, 2) or R.shape != (2, 2) or not (np.all(np.isfinite(P)) and np.all(np.isfinite(R))):
        raise ValueError(f"covariances must be finite 2x2, got {P!r}, {R!r}")
    try:
        L = np.linalg.cholesky(0.5 * (R + R.T))
    except np.linalg.LinAlgError:
        raise ValueError(f"the fix's covariance must be positive definite, got {R!r}") from None
    Li = np.linalg.inv(L)
    mu, V = np.linalg.eigh(Li @ (0.5 * (P + P.T)) @ Li.T)
    new = mu > 1.0 + 1e-9
    if not new.any():
        return None
    f = np.where(new, mu / np.where(new, mu - 1.0, 1.0), REPEAT_NOTHING_NEW)
    return L @ V @ np.diag(f) @ V.T @ L.T


class StillWindow:
    """The depth odometer's speeds since it last said "standing" (each within 3 sigma, at least
    ``2 * STILL_SPEED_MPS``, of zero, with a sigma of at most that): along the boresight and, where
    the odometer measures it, sideways. The boresight alone cannot tell a stop from motion across it:
    ArduRover creeping back to its waypoint at 0.7 m/s while the camera head had panned 90 deg read
    as standing, and the zero-velocity updates held the estimate while the rover went 5.6 m."""

    def __init__(self, still_speed_mps: float = STILL_SPEED_MPS, keep: int = 50) -> None:
        self.still_speed_mps = still_speed_mps
        self.keep = keep
        self.since_s: float | None = None
        self.speeds: list = []
        self.lateral: list = []

    def _still_one(self, speed_mps: float, sigma_mps: float) -> bool:
        lim = 2 * self.still_speed_mps
        return abs(speed_mps) <= max(3.0 * sigma_mps, lim) and sigma_mps <= lim

    def observe(self, speed_mps: float, sigma_mps: float, now_s: float | None, lateral_mps: float | None = None,
                sigma_lateral_mps: float | None = None) -> bool:
        """One odometer reading (forward, and sideways when measured: finite ``lateral_mps`` and
        ``sigma_lateral_mps``); False (and the window emptied) when it says the vehicle moves."""
        lateral = lateral_mps is not None and sigma_lateral_mps is not None and math.isfinite(lateral_mps) \
            and math.isfinite(sigma_lateral_mps)
        if self._still_one(speed_mps, sigma_mps) and (not lateral or self._still_one(lateral_mps, sigma_lateral_mps)):
            if self.since_s is None:
                self.since_s, self.speeds, self.lateral = now_s, [], []
            self.speeds.append(speed_mps)
            del self.speeds[:-self.keep]
            if lateral:
                self.lateral.append(lateral_mps)
                del self.lateral[:-self.keep]
            return True
        self.since_s = None
        return False

    def still(self) -> bool:
        """Standing since :attr:`since_s`: the mean of the speeds since then and of the last
        :data:`STILL_RECENT` (each axis) below ``still_speed_mps``."""
        if self.since_s is None:
            return False
        for speeds in (self.speeds, self.lateral):
            if speeds and max(abs(float(np.mean(speeds))), abs(float(np.mean(speeds[-STILL_RECENT:])))) \
                    > self.still_speed_mps:
                return False
        return bool(self.speeds)
