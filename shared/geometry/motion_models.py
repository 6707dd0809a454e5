"""Constant-velocity motion in a filter: the process noise of white acceleration, and a position
carried over a lag at a velocity. Pure numpy: no I/O.

One definition each, used by the INS EKF (:mod:`shared.estimation.ins_ekf`), the relative filter of Eq. 17-18
(:mod:`shared.estimation.relative_filter`) and the two processes' fix-lag extrapolation.
"""

from __future__ import annotations

import numpy as np


def white_acceleration_q(dt_s: float, psd: float, n_axes: int) -> np.ndarray:
    """The process noise over ``dt_s`` of positions and velocities driven by white acceleration of
    PSD ``psd`` ((m/s^2)^2/Hz) on each of ``n_axes`` axes, the state ordered [positions, velocities]
    (2 n_axes square): psd dt^3/3 on the positions, psd dt^2/2 between each position and its
    velocity, psd dt on the velocities; the same covariance growth whatever the rate of the steps.
    filterpy's ``Q_continuous_white_noise(dim=2, dt=dt_s, spectral_density=psd, block_size=n_axes,
    order_by_dim=False)`` is this matrix to rounding only: it multiplies in another order, and about
    a third of its entries are one unit in the last place apart; this keeps the filters' own order."""
    q = np.zeros((2 * n_axes, 2 * n_axes))
    pos, cross, vel = psd * dt_s ** 3 / 3.0, psd * dt_s ** 2 / 2.0, psd * dt_s  # in that order, to the bit
    for i in range(n_axes):  # filled in place: np.block of np.eye blocks cost most of a predict
        j = n_axes + i
        q[i, i], q[i, j], q[j, i], q[j, j] = pos, cross, cross, vel
    return q


def carry_position(pos_ne_m, cov_ne_m2, vel_ne_mps, cov_vel_ne_m2ps2, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A horizontal position and its covariance carried ``dt_s`` on at a velocity with its
    covariance: p + v dt and P + P_v dt^2 (the position-velocity correlation left out). What the
    ground unit's publication does from the EKF state's time to now, and what the companion does to
    a late aerial fix; how far to carry (a clamp, a window) is the caller's."""
    return pos_ne_m + vel_ne_mps * dt_s, cov_ne_m2 + cov_vel_ne_m2ps2 * dt_s ** 2
