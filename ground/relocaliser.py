"""Relocalisation of the ground EKF: a run of consecutive consistent fixes that the innovation gate
keeps refusing means the filter, not the fixes, is wrong (confidently wrong after a long blind
stretch). One job: remember the refused fixes and say when, and where, to restart. The restart
itself is :meth:`ground.fusion.FixFusion.initialise`'s. No filter, no I/O."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

RELOCALISE_FIXES = 3
"""Refused fixes in a row that must agree with each other ..."""
RELOCALISE_WITHIN_S = 20.0
"""... within this time."""


@dataclass(frozen=True)
class Relocalisation:
    """Where to restart: the latest refused fix's position (NE, m) and per-axis sigma (m), its
    heading (rad, sigma rad; None: the fix had none, keep the filter's), the kind of the fixes,
    how many, the survey photos they came from and whether they confirm the restart."""

    pos_ne_m: np.ndarray
    sigma_m: float
    heading: tuple | None
    kind: str
    n_fixes: int
    keys: set
    confirmed: bool


class Relocaliser:
    """The last :data:`RELOCALISE_FIXES` refused fixes (cleared by any accepted one and by a start)."""

    def __init__(self) -> None:
        self._rejected: deque = deque(maxlen=RELOCALISE_FIXES)

    def clear(self) -> None:
        self._rejected.clear()

    def refused(self, now_s: float, pos_ne, cov, heading, kind: str, key) -> Relocalisation | None:
        """One fix refused by the gate (``key``: its :func:`ground.evidence.fix_key`, None for a UAV
        fix). A :class:`Relocalisation` when the refused fixes within :data:`RELOCALISE_WITHIN_S`
        agree with each other (within 3 sigma + the motion possible meanwhile), else None."""
        self._rejected.append((now_s, np.asarray(pos_ne, float), np.asarray(cov, float), heading, kind, key))
        if len(self._rejected) < self._rejected.maxlen:
            return None
        t0, p0, _, _, _, _ = self._rejected[0]
        t1, p1, c1, hdg, kind, _ = self._rejected[-1]
        if t1 - t0 > RELOCALISE_WITHIN_S:
            return None
        spread = max(float(np.linalg.norm(p - p1)) for _, p, _, _, _, _ in self._rejected)
        if spread > 3.0 * math.sqrt(np.trace(c1)) + 3.0 * (t1 - t0):
            return None
        keys = {r[5] for r in self._rejected}
        # three fixes of one photo are one observation: the restart is provisional unless they are independent
        confirmed = kind == "uav" or (None not in keys and len(keys) >= 2)
        return Relocalisation(p1, math.sqrt(max(c1[0, 0], c1[1, 1])), hdg, kind, len(self._rejected), keys - {None},
                              confirmed)
