"""Eq. 17-18: the relative position of the ground vehicle seen from the UAV, r = p_target - p_UAV
(NED, m), and its rate, between and across the Eq. 16 looks. One implementation, used by the
companion (:class:`companion.positions.PositionSolver`) and by the geometry tables
(:mod:`sitl.geometry_demo`).

:meth:`RelativeFilter.predict` integrates the relative acceleration (the ground unit's
FOLLOW_TARGET acceleration minus the UAV IMU's, both in NED; Eq. 17's velocity increment, Eq. 18's
position) as a piecewise-constant input with white acceleration noise of a PSD; each look
(:meth:`RelativeFilter.look`) is an update gated by its innovation. The printed Eq. 18 multiplies
a speed by [sin dtheta_y, cos dtheta_y] of a *relative* angle change; the physical content is this
double integral of the world-frame relative acceleration.

The Kalman arithmetic is filterpy's (``KalmanFilter``: the motion model injected as F, B and Q,
each look's H and R given to ``update``, which keeps P symmetric with Joseph's form); what is ours
is the model, the retrodicted look and the gate in front of the update.

Pure numpy/filterpy: no I/O.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from filterpy.kalman import KalmanFilter

from shared.estimation.ins_ekf import chi2_gate
from shared.geometry.motion_models import white_acceleration_q
from shared.geometry.validation import as_vector, require_finite

log = logging.getLogger(__name__)


class RelativeFilter:
    """Constant-acceleration-input Kalman filter of r = p_target - p_UAV and dr/dt (NED)."""

    def __init__(self, accel_noise_mps2_rthz: float = 0.5, target_accel_noise_mps2_rthz: float = 1.0) -> None:
        self.q = accel_noise_mps2_rthz ** 2
        self.q_target = target_accel_noise_mps2_rthz ** 2
        """Added while the ground unit's acceleration is not known (FOLLOW_TARGET without it): the
        target then manoeuvres unseen between looks, and a filter that assumes it does not lags
        it by metres with a covariance of decimetres."""
        self._kf = KalmanFilter(dim_x=6, dim_z=3)
        self._started = False
        self.t_s: float | None = None
        self.t_look_s: float | None = None
        self.n_looks = 0
        """Looks fused since the filter started; it is :attr:`confirmed` from the second, which must
        agree with the first (else the filter restarts from the second): never one look alone."""
        self.restarts = 0
        self.refused = 0
        """Looks refused by the innovation gate since start."""
        self.refused_last = False
        """The last look was refused by the gate (not a restart, not a first-look disagreement)."""
        self._refused: list = []

    CONFIRM_CHI2_3DOF = chi2_gate(0.99, 3)
    GATE_CHI2_3DOF = chi2_gate(0.999, 3)
    REFUSED_RESTART = 3

    @property
    def confirmed(self) -> bool:
        return self.n_looks >= 2

    @property
    def x(self) -> np.ndarray | None:
        """The state [r, dr/dt] (NED, m and m/s); None before the first look."""
        return self._kf.x if self._started else None

    @property
    def P(self) -> np.ndarray:
        """The state's covariance."""
        return self._kf.P

    def predict(self, t_s: float, accel_rel_ned_mps2=None, target_accel_known: bool = True) -> None:
        """Eq. 17-18: integrate the relative acceleration from the last time to ``t_s``;
        ``target_accel_known`` False: it holds the UAV's part only (more process noise)."""
        if self.x is None or self.t_s is None or t_s <= self.t_s:
            return
        dt = t_s - self.t_s
        a = np.zeros(3) if accel_rel_ned_mps2 is None else np.asarray(accel_rel_ned_mps2, float)
        q = self.q if target_accel_known and accel_rel_ned_mps2 is not None else self.q + self.q_target
        if not (math.isfinite(a[0]) and math.isfinite(a[1]) and math.isfinite(a[2])):
            a = np.zeros(3)
            q = self.q + self.q_target
        kf = self._kf
        kf.F[0, 3] = kf.F[1, 4] = kf.F[2, 5] = dt  # F = [[I, I dt], [0, I]]
        kf.B[0, 0] = kf.B[1, 1] = kf.B[2, 2] = 0.5 * dt * dt  # B = [[I dt^2 / 2], [I dt]]
        kf.B[3, 0] = kf.B[4, 1] = kf.B[5, 2] = dt
        # white acceleration noise of PSD q ((m/s^2)^2/Hz): the same covariance growth whatever the
        # IMU rate that drives the steps
        kf.predict(u=a, Q=white_acceleration_q(dt, q, 3))
        self.t_s = t_s

    def look(self, t_s: float, r_ned_m, cov_ne_m2, sigma_down_m: float = 0.5) -> bool:
        """An Eq. 16 look: r measured with its NE covariance. Once confirmed, each look passes an
        innovation gate (chi-square, 3 dof, 99.9 %) first; False = not fused (refused, or a restart)."""
        r = np.asarray(r_ned_m, float)
        R = np.zeros((3, 3))
        R[:2, :2] = cov_ne_m2
        R[2, 2] = sigma_down_m ** 2
        if self.x is None:
            self._start(t_s, r, R)
            return True
        self.predict(t_s)
        H = np.hstack([np.eye(3), np.zeros((3, 3))])
        back_s = self.t_s - t_s
        if back_s > 0.0:
            # The look is older than the state (the IMU moved the filter on while the frame was
            # processed): compare it with the state retrodicted to the frame's time,
            # r(t_look) = r - dr/dt * back_s, and add the process noise of that interval to R.
            # Fusing it as if current would leave the estimate behind by the vision latency times
            # the relative speed, with a covariance that does not know it.
            H = np.hstack([np.eye(3), -np.eye(3) * back_s])
            R = R + white_acceleration_q(back_s, self.q, 3)[:3, :3]  # its position block
        S = H @ self.P @ H.T + R
        innovation = r - H @ self.x
        d2 = float(innovation @ np.linalg.solve(S, innovation))
        if self.n_looks == 1 and d2 > self.CONFIRM_CHI2_3DOF:
            # the first look is not confirmed by the second: start again from the second
            self.restarts += 1
            log.info("relative filter: the second look disagrees with the first (%.1f m): restarted from it",
                     float(np.linalg.norm(innovation)))
            self._start(t_s, r, R)
            return False
        self.refused_last = False
        if self.n_looks >= 2 and d2 > self.GATE_CHI2_3DOF:
            # a look far from a confirmed estimate: a wrong detection, or the filter is wrong; refused,
            # and after REFUSED_RESTART looks in a row that agree with each other, restarted on the last
            self.refused += 1
            self._refused.append((t_s, r, R))
            del self._refused[:-self.REFUSED_RESTART]
            if len(self._refused) == self.REFUSED_RESTART and self._refused_agree():
                self.restarts += 1
                log.warning("relative filter: %d looks in a row refused (last %.1f m off) but agreeing with each "
                            "other: restarted on them", self.REFUSED_RESTART, float(np.linalg.norm(innovation)))
                self._start(t_s, r, R)
                self._refused.clear()
            else:
                self.refused_last = True
                log.info("relative filter: look refused (Mahalanobis^2 %.1f > %.1f, %.1f m off)", d2,
                         self.GATE_CHI2_3DOF, float(np.linalg.norm(innovation)))
            return False
        self._refused.clear()
        self._kf.update(r, R=R, H=H)
        self.t_look_s = t_s
        self.n_looks += 1
        return True

    def _refused_agree(self) -> bool:
        """The refused looks describe one relative position (each consecutive pair within 3 sigma of
        their covariances plus 5 m/s of relative motion between them)."""
        for (t0, r0, R0), (t1, r1, R1) in zip(self._refused, self._refused[1:], strict=False):
            d = np.linalg.norm(r1 - r0)
            if d > 3.0 * math.sqrt(np.trace(R0) + np.trace(R1)) + 5.0 * abs(t1 - t0):
                return False
        return True

    def _start(self, t_s: float, r: np.ndarray, R: np.ndarray) -> None:
        self.start(t_s, r, np.zeros(3), R, np.diag([4.0, 4.0, 1.0]))

    def start(self, t_s: float, r_ned_m, v_rel_ned_mps, cov_r_ned_m2, cov_v_ned_m2ps2) -> None:
        """Start (or restart) at a known relative position and velocity with their covariances;
        counted as one look (the next confirms it)."""
        kf = self._kf
        kf.x = np.concatenate([np.asarray(r_ned_m, float), np.asarray(v_rel_ned_mps, float)])
        kf.P = np.zeros((6, 6))
        kf.P[:3, :3] = np.asarray(cov_r_ned_m2, float)
        kf.P[3:, 3:] = np.asarray(cov_v_ned_m2ps2, float)
        kf.B = np.zeros((6, 3))  # the input: the relative acceleration
        self._started = True
        self.t_s = self.t_look_s = t_s
        self.n_looks = 1

    def relative_ned_m(self) -> np.ndarray | None:
        return None if self.x is None else self.x[:3].copy()

    def relative_velocity_ned_mps(self) -> np.ndarray | None:
        return None if self.x is None else self.x[3:].copy()


def propagate_relative_position(r0_ned_m, v_rel0_ned_mps, t_s, accel_rel_ned_mps2) -> tuple[np.ndarray,
                                                                                            np.ndarray]:
    """Eq. 18 from a look through :meth:`RelativeFilter.predict` (the companion's own code path),
    the input between two samples their mean (trapezoidal).

    Args:
        r0_ned_m: relative position at the look time t_s[0] (Eq. 16), NED, m.
        v_rel0_ned_mps: relative velocity v_target - v_UAV at t_s[0], NED, m/s.
        t_s: (N,) sample times, s, strictly increasing, t_s[0] = look time.
        accel_rel_ned_mps2: (N, 3) relative acceleration a_target - a_UAV in NED (m/s^2), i.e.
            both IMUs' specific forces rotated to the world frame (gravity cancels).

    Returns ``(r_ned_m, v_rel_ned_mps)``, each (N, 3).
    """
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"t_s must be a 1-D array of at least 2 samples, got shape {t.shape}")
    require_finite(t_s=t)
    if np.any(np.diff(t) <= 0):
        raise ValueError("t_s must be strictly increasing")
    r0 = as_vector("r0_ned_m", r0_ned_m, 3)
    v0 = as_vector("v_rel0_ned_mps", v_rel0_ned_mps, 3)
    a = np.asarray(accel_rel_ned_mps2, dtype=float)
    if a.shape != (t.size, 3):
        raise ValueError(f"accel_rel_ned_mps2 must have shape ({t.size}, 3), got {a.shape}")
    require_finite(accel_rel_ned_mps2=a)
    f = RelativeFilter()
    f.start(float(t[0]), r0, v0, np.zeros((3, 3)), np.zeros((3, 3)))
    r, v = [r0], [v0]
    for k in range(1, t.size):
        f.predict(float(t[k]), 0.5 * (a[k - 1] + a[k]))
        r.append(f.relative_ned_m())
        v.append(f.relative_velocity_ned_mps())
    return np.array(r), np.array(v)
