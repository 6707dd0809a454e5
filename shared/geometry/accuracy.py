"""What a position covariance says in one number: the horizontal accuracy (DRMS). Pure numpy.

The one definition, used for GPS_INPUT's ``horiz_accuracy`` and CAMERA_TRACKING_GEO_STATUS's
``h_acc``, the fixes' ``sigma_horizontal_m``, health rules and logs.
"""

from __future__ import annotations

import math

import numpy as np


def horizontal_accuracy_m(cov_pos_m2) -> float:
    """DRMS = sqrt(var_N + var_E) (m) of a 2x2 (N, E) or 3x3 NED position covariance (its first two
    diagonal entries; the same for E, N): a conservative 1-sigma radius (>= the major semi-axis /
    sqrt(2), >= each axis sigma). A trace rounded below zero gives 0, never a ValueError."""
    cov = np.asarray(cov_pos_m2, dtype=float)
    return float(math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0)))


def floor_cov_per_axis(cov_m2, floor_cov_m2) -> np.ndarray:
    """``cov_m2`` with each axis' variance raised to at least ``floor_cov_m2``'s on that axis (its
    diagonal; the off-diagonal terms of ``cov_m2`` kept): a claim that can never be better, axis by
    axis, than a shared error no number of measurements averages away. Same shape as ``cov_m2``."""
    cov = np.asarray(cov_m2, dtype=float)
    return cov + np.diag(np.maximum(np.diag(np.asarray(floor_cov_m2, dtype=float)) - np.diag(cov), 0.0))
