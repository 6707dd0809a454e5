"""A loosely coupled planar INS EKF (the paper's Fig. 13): the IMU drives the prediction, image
fixes replace GPS in the correction. Built on filterpy's ``ExtendedKalmanFilter`` with the motion
model injected (``predict_x``) and every update going through an innovation gate.

Frame and state: local NED tangent plane around an explicit origin, horizontal only (a ground
vehicle or a UAV's horizontal channel; height comes from elsewhere). State vector::

    x = [p_N, p_E (m), v_N, v_E (m/s), yaw (rad, clockwise from North),
         b_fwd, b_right (m/s^2, accelerometer bias, body axes), b_gz (rad/s, gyro z bias)]

IMU input per step: the *levelled* horizontal specific force in the body frame (forward, right;
gravity removed, i.e. the body acceleration measured by the accelerometer after tilt
compensation, see :func:`level_specific_force`) and the gyro's yaw rate about the down axis.
Pure numpy/scipy/filterpy: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from shared.geometry.motion_models import white_acceleration_q
from shared.geometry.rotations import R_ned_from_body_euler
from shared.geometry.units import GRAVITY_MPS2
from shared.geometry.validation import as_vector, require_finite, require_positive

IX_P = slice(0, 2)
IX_V = slice(2, 4)
IX_PV = slice(IX_P.start, IX_V.stop)  # position then velocity: the layout of white_acceleration_q
IX_YAW = 4
IX_BA = slice(5, 7)
IX_BG = 7
DIM_X = 8
MAX_FIX_AGE_S = 2.0
"""A position fix at most this far (s) from the state's time (:meth:`PlanarInsEkf.update_position`):
beyond it the velocity held over the age is no model of where the vehicle was."""


@lru_cache(maxsize=64)
def chi2_gate(probability: float, dof: int) -> float:
    """The Mahalanobis^2 gate: the chi-square quantile at ``probability`` for ``dof`` degrees of
    freedom, computed once per (probability, dof) (``chi2.ppf`` costs ~70 us, every update)."""
    return float(chi2.ppf(probability, df=dof))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def level_specific_force(specific_force_body_mps2, roll_rad: float, pitch_rad: float) -> np.ndarray:
    """Accelerometer specific force (FRD, m/s^2) -> horizontal kinematic acceleration in the
    level (yaw-only) body frame (forward, right), removing gravity with the given tilt."""
    f = as_vector("specific_force_body_mps2", specific_force_body_mps2, 3)
    R_tilt = R_ned_from_body_euler(roll_rad, pitch_rad, 0.0)
    a_level = R_tilt @ f + np.array([0.0, 0.0, GRAVITY_MPS2])
    return a_level[:2]


@dataclass(frozen=True)
class InsNoise:
    """Continuous-time noise densities of the IMU and the bias random walks.

    Defaults are for a D435i's BMI055 on a moving ground vehicle (vibration makes the effective
    accelerometer noise far above the datasheet's 150 µg/sqrt(Hz))."""

    accel_noise_mps2_rthz: float = 0.05
    gyro_noise_rad_s_rthz: float = 1e-3
    accel_bias_rw_mps3_rthz: float = 1e-3
    gyro_bias_rw_rad_s2_rthz: float = 1e-5

    def __post_init__(self) -> None:
        require_positive(accel_noise_mps2_rthz=self.accel_noise_mps2_rthz,
                         gyro_noise_rad_s_rthz=self.gyro_noise_rad_s_rthz,
                         accel_bias_rw_mps3_rthz=self.accel_bias_rw_mps3_rthz,
                         gyro_bias_rw_rad_s2_rthz=self.gyro_bias_rw_rad_s2_rthz)


class CorrelatedStream:
    """How much one measurement of a stream with time-correlated errors is worth.

    ``tau_s`` is the stream's averaging time: the mean of its errors over a long time T has the
    variance sigma^2 tau / T (for a first-order Gauss-Markov error with a 1/e time T_c, tau = 2 T_c;
    measured directly as the variance of block means against white). A stream sampled every ``dt``
    then carries about one independent measurement per tau: fused as white, N = tau / dt samples
    would shrink the covariance N times around an error they share. :meth:`variance_factor` is the
    multiplier for the measurement's variance (N, at least 1) that gives the information of one
    independent sample per averaging time without throwing samples away ("decimation to the
    correlation time", spread over the samples). Keyed: independent sub-streams each have their own
    clock. ``tau_s`` = 0: white (factor 1)."""

    MIN_DT_S = 0.01

    def __init__(self, tau_s: float) -> None:
        if not (math.isfinite(tau_s) and tau_s >= 0):
            raise ValueError(f"tau_s must be finite and >= 0, got {tau_s}")
        self.tau_s = tau_s
        self._last_s: dict = {}

    def variance_factor(self, t_s: float, key=None) -> float:
        """N = tau / (time since this key's previous sample), in [1, tau / 0.01 s]; 1 for the first
        sample, after a pause of at least tau or a clock that jumped back by more than tau; a second
        sample at the same time (or slightly back) is the same error again: the largest factor."""
        last = self._last_s.get(key)
        if last is not None and t_s < last - self.tau_s:  # the clock jumped back (a restart): start again
            last = None
        self._last_s[key] = t_s if last is None else max(t_s, last)
        if len(self._last_s) > 256:
            self._last_s = {k: t for k, t in self._last_s.items() if t_s - t < self.tau_s}
        if self.tau_s <= 0 or last is None:
            return 1.0
        dt = t_s - last
        if dt >= self.tau_s:
            return 1.0
        return max(self.tau_s / max(dt, self.MIN_DT_S), 1.0)


@dataclass(frozen=True)
class UpdateResult:
    """Outcome of one measurement update: ``accepted``, the squared Mahalanobis distance of the
    innovation, the gate it was compared with, and a human-readable ``reason`` when rejected."""

    accepted: bool
    mahalanobis_sq: float
    gate_sq: float
    reason: str = ""


class _Ekf(ExtendedKalmanFilter):
    """filterpy's EKF with the INS motion model injected."""

    def __init__(self) -> None:
        super().__init__(dim_x=DIM_X, dim_z=2)
        self.u_imu = np.zeros(3)
        self.dt_s = 0.0

    def predict_x(self, u=0):  # noqa: ARG002 - filterpy's signature
        x = self.x[:, 0]
        f = self.u_imu[:2] - x[IX_BA]
        yaw = x[IX_YAW]
        c, s = math.cos(yaw), math.sin(yaw)
        a = np.array([c * f[0] - s * f[1], s * f[0] + c * f[1]])
        dt = self.dt_s
        x_new = x.copy()
        x_new[IX_P] = x[IX_P] + x[IX_V] * dt + 0.5 * a * dt * dt
        x_new[IX_V] = x[IX_V] + a * dt
        x_new[IX_YAW] = _wrap(yaw + (self.u_imu[2] - x[IX_BG]) * dt)
        self.x = x_new.reshape(-1, 1)


class PlanarInsEkf:
    """INS EKF with scene-fix, heading and velocity updates, each gated by its Mahalanobis
    distance (``gate_probability`` of the chi-square distribution, 99.9 % by default)."""

    def __init__(self, noise: InsNoise = InsNoise(), gate_probability: float = 0.999) -> None:
        if not 0.5 < gate_probability < 1.0:
            raise ValueError(f"gate_probability must be in (0.5, 1), got {gate_probability}")
        self.noise = noise
        self.gate_probability = gate_probability
        self._ekf = _Ekf()
        self.initialised = False
        self.n_predict = 0
        self.n_rejected = 0
        self.n_accepted = 0
        self.n_dropped_imu = 0

    # --- set-up ------------------------------------------------------------------------------
    def initialise(self, pos_ne_m, yaw_rad: float, sigma_pos_m: float, sigma_yaw_rad: float,
                   vel_ne_mps=(0.0, 0.0), sigma_vel_mps: float = 1.0, sigma_accel_bias_mps2: float = 0.2,
                   sigma_gyro_bias_rad_s: float = 0.01) -> None:
        """Start the filter at a first fix (position, heading) with the given 1-sigma spreads."""
        p = as_vector("pos_ne_m", pos_ne_m, 2)
        v = as_vector("vel_ne_mps", vel_ne_mps, 2)
        require_finite(yaw_rad=yaw_rad)
        require_positive(sigma_pos_m=sigma_pos_m, sigma_yaw_rad=sigma_yaw_rad, sigma_vel_mps=sigma_vel_mps,
                         sigma_accel_bias_mps2=sigma_accel_bias_mps2, sigma_gyro_bias_rad_s=sigma_gyro_bias_rad_s)
        x = np.zeros(DIM_X)
        x[IX_P], x[IX_V], x[IX_YAW] = p, v, _wrap(yaw_rad)
        self._ekf.x = x.reshape(-1, 1)
        self._ekf.P = np.diag([sigma_pos_m ** 2] * 2 + [sigma_vel_mps ** 2] * 2 + [sigma_yaw_rad ** 2]
                              + [sigma_accel_bias_mps2 ** 2] * 2 + [sigma_gyro_bias_rad_s ** 2])
        self.initialised = True

    # --- prediction ----------------------------------------------------------------------------
    def predict(self, accel_level_fr_mps2, yaw_rate_rad_s: float, dt_s: float) -> bool:
        """One IMU step. Returns False (sample dropped and counted) for non-finite input or a
        non-positive / over-long dt; the caller logs why."""
        if not self.initialised:
            raise RuntimeError("PlanarInsEkf.predict before initialise")
        a = np.asarray(accel_level_fr_mps2, dtype=float)
        if a.shape != (2,) or not (math.isfinite(a[0]) and math.isfinite(a[1])) or not math.isfinite(yaw_rate_rad_s) \
                or not math.isfinite(dt_s) or not 0.0 < dt_s <= 1.0:
            self.n_dropped_imu += 1
            return False
        ekf = self._ekf
        x = ekf.x[:, 0]
        f = a - x[IX_BA]
        yaw = x[IX_YAW]
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s], [s, c]])
        dR = np.array([[-s, -c], [c, -s]])
        da_dyaw = dR @ f
        F = np.eye(DIM_X)
        F[0, 2] = F[1, 3] = dt_s  # F[IX_P, IX_V] = I dt
        F[IX_P, IX_YAW] = 0.5 * dt_s * dt_s * da_dyaw
        F[IX_P, IX_BA] = -0.5 * dt_s * dt_s * R
        F[IX_V, IX_YAW] = dt_s * da_dyaw
        F[IX_V, IX_BA] = -dt_s * R
        F[IX_YAW, IX_BG] = -dt_s
        n = self.noise
        qa = n.accel_noise_mps2_rthz ** 2
        Q = np.zeros((DIM_X, DIM_X))
        Q[IX_PV, IX_PV] = white_acceleration_q(dt_s, qa, 2)
        Q[IX_YAW, IX_YAW] = n.gyro_noise_rad_s_rthz ** 2 * dt_s
        Q[5, 5] = Q[6, 6] = n.accel_bias_rw_mps3_rthz ** 2 * dt_s  # Q[IX_BA, IX_BA] = I q_ba dt
        Q[IX_BG, IX_BG] = n.gyro_bias_rw_rad_s2_rthz ** 2 * dt_s
        ekf.F, ekf.Q = F, Q
        ekf.u_imu = np.array([a[0], a[1], yaw_rate_rad_s])
        ekf.dt_s = dt_s
        ekf.predict()
        self.n_predict += 1
        return True

    # --- updates -------------------------------------------------------------------------------
    def _update(self, z, H: np.ndarray, R: np.ndarray, residual, R_gate: np.ndarray | None = None) -> UpdateResult:
        """The gated EKF update; ``R_gate``: the noise the gate judges the innovation by, where it is not the
        noise the measurement is weighted with (a correlated stream's reading weighs less than it is noisy)."""
        if not self.initialised:
            raise RuntimeError("PlanarInsEkf update before initialise")
        ekf = self._ekf
        z = np.asarray(z, dtype=float).reshape(-1, 1)
        hx = H @ ekf.x
        y = residual(z, hx)
        S = H @ ekf.P @ H.T + (R if R_gate is None else R_gate)
        d2 = float((y.T @ np.linalg.solve(S, y)).item())
        gate = chi2_gate(self.gate_probability, z.shape[0])
        if not math.isfinite(d2) or d2 > gate:
            self.n_rejected += 1
            return UpdateResult(False, d2, gate, f"innovation Mahalanobis^2 {d2:.1f} > gate {gate:.1f}")
        ekf.update(z, HJacobian=lambda _x: H, Hx=lambda x: H @ x, R=R, residual=residual)
        ekf.x[IX_YAW, 0] = _wrap(ekf.x[IX_YAW, 0])
        self.n_accepted += 1
        return UpdateResult(True, d2, gate)

    def update_position(self, pos_ne_m, cov_ne_m2, age_s: float = 0.0) -> UpdateResult:
        """A scene fix: horizontal position (N, E) in m with its 2x2 covariance (m^2), of where the
        vehicle was ``age_s`` before the state's time (a camera frame processed after the IMU has
        moved the state on).

        h(x) = p - v age (the velocity held over the age), H = [I, -age I] on (p, v): the fix is
        compared with where the state says the vehicle was then, and what it says about the
        position now goes through the filter's position-velocity covariance. Fused as if current, a
        fix 0.18 s old (p95 of the companion's looks on ArduCopter SITL) is 0.9 m behind a UAV at
        5 m/s. The acceleration over the age is left out (1/2 a age^2: 0.05 m at 3 m/s^2 and 0.18 s)."""
        z = as_vector("pos_ne_m", pos_ne_m, 2)
        R = np.asarray(cov_ne_m2, dtype=float)
        if R.shape != (2, 2):
            raise ValueError(f"cov_ne_m2 must be 2x2, got shape {R.shape}")
        require_finite(cov_ne_m2=R)
        if not (math.isfinite(age_s) and abs(age_s) <= MAX_FIX_AGE_S):
            raise ValueError(f"age_s must be finite and within {MAX_FIX_AGE_S} s of the state, got {age_s}")
        H = np.zeros((2, DIM_X))
        H[0, 0] = H[1, 1] = 1.0
        H[0, 2] = H[1, 3] = -float(age_s)
        return self._update(z, H, R, lambda a, b: a - b)

    def update_landmark(self, landmark_ne_m, offset_fr_m, cov_ne_m2) -> UpdateResult:
        """Eq. 8 as a measurement of position *and* heading: a landmark at ``landmark_ne_m`` (N, E)
        seen at ``offset_fr_m`` (forward, right; m) from the camera in its level frame, with the
        2x2 NE covariance of landmark + offset errors (no heading term: the heading is the state's).

        h(x) = p + R(yaw) m, R(yaw) m = (f cos - r sin, f sin + r cos); the Jacobian has
        dh/dyaw = (-f sin - r cos, f cos - r sin), and the innovation uses the exact h(x). An Eq. 8
        fix computed with the filter's own heading and fused as an independent position (its
        covariance holding the heading's share) counts the heading's error as if it were new each
        time; this form lets the filter know the fix moves with its own heading."""
        L = as_vector("landmark_ne_m", landmark_ne_m, 2)
        m = as_vector("offset_fr_m", offset_fr_m, 2)
        R = np.asarray(cov_ne_m2, dtype=float)
        if R.shape != (2, 2):
            raise ValueError(f"cov_ne_m2 must be 2x2, got shape {R.shape}")
        require_finite(cov_ne_m2=R)
        x = self.x
        s, c = math.sin(float(x[IX_YAW])), math.cos(float(x[IX_YAW]))
        f, r = float(m[0]), float(m[1])
        h_x = x[IX_P] + np.array([f * c - r * s, f * s + r * c])
        H = np.zeros((2, DIM_X))
        H[0, 0] = H[1, 1] = 1.0
        H[0, IX_YAW] = -f * s - r * c
        H[1, IX_YAW] = f * c - r * s

        def residual(z, _hx):
            return z - h_x.reshape(-1, 1)

        return self._update(L, H, R, residual)

    def update_heading(self, yaw_rad: float, sigma_rad: float) -> UpdateResult:
        """A heading observation (e.g. the matched scene's photo heading + feature bearing)."""
        require_finite(yaw_rad=yaw_rad)
        require_positive(sigma_rad=sigma_rad)
        H = np.zeros((1, DIM_X))
        H[0, IX_YAW] = 1.0

        def residual(a, b):
            return np.array([[_wrap(float(a[0, 0] - b[0, 0]))]])

        return self._update([yaw_rad], H, np.array([[sigma_rad ** 2]]), residual)

    def update_velocity(self, vel_ne_mps, cov_ne_m2ps2) -> UpdateResult:
        """A velocity observation (N, E), e.g. a zero-velocity update while stopped."""
        z = as_vector("vel_ne_mps", vel_ne_mps, 2)
        R = np.asarray(cov_ne_m2ps2, dtype=float)
        require_finite(cov_ne_m2ps2=R)
        H = np.zeros((2, DIM_X))
        H[0, 2] = H[1, 3] = 1.0
        return self._update(z, H, R, lambda a, b: a - b)

    def floor_heading_sigma(self, sigma_rad: float) -> None:
        """Raise the heading sigma to at least ``sigma_rad`` (its correlations scaled with it): for a
        heading known only from a source whose own error it cannot average away."""
        require_positive(sigma_rad=sigma_rad)
        P = self._ekf.P
        var = P[IX_YAW, IX_YAW]
        if var >= sigma_rad ** 2 or var <= 0:
            return
        k = sigma_rad / math.sqrt(var)
        P[IX_YAW, :] *= k
        P[:, IX_YAW] *= k

    # --- outputs -------------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        return self._ekf.x[:, 0].copy()

    @property
    def P(self) -> np.ndarray:
        return self._ekf.P.copy()

    @property
    def position_ne_m(self) -> np.ndarray:
        return self._ekf.x[IX_P, 0].copy()

    @property
    def velocity_ne_mps(self) -> np.ndarray:
        return self._ekf.x[IX_V, 0].copy()

    @property
    def yaw_rad(self) -> float:
        return float(self._ekf.x[IX_YAW, 0]) % (2 * math.pi)

    @property
    def cov_position_ne_m2(self) -> np.ndarray:
        return self._ekf.P[IX_P, IX_P].copy()

    @property
    def sigma_yaw_rad(self) -> float:
        return float(math.sqrt(self._ekf.P[IX_YAW, IX_YAW]))
