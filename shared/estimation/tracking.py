"""Target tracking for the UAV gimbal (Eq. 13-15 as a control loop): a constant-velocity track in
pixel space between detections, the line of sight of a detection turned into yaw/pitch joint errors
that stay regular at nadir, a PI rate controller with feed-forward of the line-of-sight rate whose
gain is bounded by the loop delay, and a search pattern when the target is lost. Pure math (the
pixel track's Kalman arithmetic is filterpy's); angles in rad, time in s. (Differences of reported
Euler angles are singular when the gimbal looks straight down, which a UAV tracking a vehicle below
it does: the forms here avoid them.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from shared.geometry.camera import R_GIMBAL_FROM_CAMERA, CameraIntrinsics, ray_from_pixel
from shared.geometry.units import wrap_pi
from shared.geometry.validation import require_finite, require_positive

PHASE_MARGIN_GAIN_DELAY = 0.8
"""Keep kp * total loop delay below this for ~45 deg of phase margin (integrator plant + delay)."""


class PixelTrack:
    """Constant-velocity Kalman filter of the target's pixel position (u, v) and velocity
    (px/s), independent per axis. ``lost_after_s`` without a detection -> lost."""

    def __init__(self, meas_sigma_px: float = 2.0, accel_sigma_px_s2: float = 400.0,
                 lost_after_s: float = 1.0) -> None:
        require_positive(meas_sigma_px=meas_sigma_px, accel_sigma_px_s2=accel_sigma_px_s2,
                         lost_after_s=lost_after_s)
        self.meas_var = meas_sigma_px ** 2
        self.q = accel_sigma_px_s2 ** 2
        self.lost_after_s = lost_after_s
        self._kf = KalmanFilter(dim_x=4, dim_z=2)  # u, v, du, dv; z = (u, v)
        self._kf.x = np.zeros(4)
        self._kf.H[0, 0] = self._kf.H[1, 1] = 1.0
        self._kf.R = np.eye(2) * self.meas_var
        self.t_s: float | None = None
        self.t_last_detection_s: float | None = None

    @property
    def x(self) -> np.ndarray:
        """(u, v, du/dt, dv/dt), px and px/s."""
        return self._kf.x

    @property
    def P(self) -> np.ndarray:
        return self._kf.P

    def _predict_to(self, t_s: float) -> None:
        dt = t_s - self.t_s
        if dt <= 0:
            return
        kf = self._kf
        kf.F[0, 2] = kf.F[1, 3] = dt
        # piecewise-constant white acceleration of variance q per step, per axis
        G = np.array([[dt * dt / 2, 0], [0, dt * dt / 2], [dt, 0], [0, dt]])
        kf.predict(Q=G @ G.T * self.q)
        self.t_s = t_s

    def update(self, t_s: float, uv_px) -> None:
        """A detection of the target centre at pixel (u, v) at time ``t_s``."""
        require_finite(t_s=t_s, uv_px=uv_px)
        uv = np.asarray(uv_px, dtype=float)
        if self.t_s is None or self.lost(t_s):
            self._kf.x = np.array([uv[0], uv[1], 0.0, 0.0])
            self._kf.P = np.diag([self.meas_var, self.meas_var, 200.0 ** 2, 200.0 ** 2])
            self.t_s = t_s
        else:
            self._predict_to(t_s)
            self._kf.update(uv)
        self.t_last_detection_s = t_s

    def lost(self, t_s: float) -> bool:
        return self.t_last_detection_s is None or t_s - self.t_last_detection_s > self.lost_after_s

    def predict(self, t_s: float) -> np.ndarray | None:
        """Predicted pixel position at ``t_s`` (does not change the state), None when lost."""
        if self.lost(t_s):
            return None
        dt = max(t_s - self.t_s, 0.0)
        return self.x[:2] + self.x[2:] * dt


@dataclass(frozen=True)
class PiGains:
    """PI gains on angle error: ``kp_per_s`` (rad/s per rad), ``ki_per_s2``; the integral term is
    limited to ``i_limit_rad_s``."""

    kp_per_s: float = 2.0
    ki_per_s2: float = 0.5
    i_limit_rad_s: float = math.radians(10.0)


def max_stable_kp(loop_delay_s: float) -> float:
    """Largest proportional gain (1/s) with ~45 deg phase margin for a rate-commanded gimbal
    (an integrator) behind ``loop_delay_s`` of total delay: kp * delay <= 0.8."""
    require_positive(loop_delay_s=loop_delay_s)
    return PHASE_MARGIN_GAIN_DELAY / loop_delay_s


class PiRateController:
    """Yaw/pitch rate commands from angle errors: ``rate = ff + kp * e + ki * integral(e)``,
    with kp bounded by the measured loop delay, the output limited to ``rate_max_rad_s`` and
    conditional integration (no wind-up while saturated)."""

    def __init__(self, gains: PiGains, rate_max_rad_s: float, loop_delay_s: float) -> None:
        require_positive(rate_max_rad_s=rate_max_rad_s)
        self.kp = min(gains.kp_per_s, max_stable_kp(loop_delay_s))
        self.ki = gains.ki_per_s2
        self.i_limit = gains.i_limit_rad_s
        self.rate_max = rate_max_rad_s
        self.integral = np.zeros(2)

    def step(self, error_rad, dt_s: float, feed_forward_rad_s=(0.0, 0.0)) -> np.ndarray:
        """(yaw_rate, pitch_rate) in rad/s for errors (yaw_err, pitch_err) in rad."""
        e = np.asarray(error_rad, dtype=float)
        ff = np.asarray(feed_forward_rad_s, dtype=float)
        require_finite(error_rad=e, dt_s=dt_s, feed_forward_rad_s=ff)
        unsat = ff + self.kp * e + self.ki * self.integral
        saturated = np.abs(unsat) >= self.rate_max
        grow = ~saturated | (np.sign(e) != np.sign(unsat))
        self.integral = np.where(grow, self.integral + e * dt_s, self.integral)
        if self.ki > 0:
            lim = self.i_limit / self.ki
            self.integral = np.clip(self.integral, -lim, lim)
        out = ff + self.kp * e + self.ki * self.integral
        return np.clip(out, -self.rate_max, self.rate_max)

    def reset(self) -> None:
        self.integral = np.zeros(2)


def search_pattern(t_since_lost_s: float, last_yaw_rad: float, last_pitch_rad: float,
                   sweep_rate_rad_s: float = math.radians(15.0), max_half_width_rad: float = math.radians(90.0),
                   period_s: float = 6.0) -> tuple[float, float]:
    """Earth-frame (yaw, pitch) targets of a widening sweep around the last known direction: yaw
    oscillates with an amplitude growing at ``sweep_rate_rad_s`` up to ``max_half_width_rad``,
    pitch nods +/- 10 deg (never above -5 deg, always looking at the ground)."""
    require_finite(t_since_lost_s=t_since_lost_s, last_yaw_rad=last_yaw_rad, last_pitch_rad=last_pitch_rad)
    t = max(t_since_lost_s, 0.0)
    amp = min(math.radians(5.0) + sweep_rate_rad_s * t, max_half_width_rad)
    yaw = last_yaw_rad + amp * math.sin(2 * math.pi * t / period_s)
    pitch = last_pitch_rad + math.radians(10.0) * math.sin(2 * math.pi * t / (2.7 * period_s))
    return float(yaw % (2 * math.pi)), float(min(max(pitch, -math.pi / 2), math.radians(-5.0)))


# --- nadir-safe pointing (yaw/pitch gimbals looking down) ---------------------------------------

def los_ned_from_pixel(u_px: float, v_px: float, intrinsics: CameraIntrinsics, R_ned_from_gimbal_) -> np.ndarray:
    """Eq. 13-15: unit line of sight (NED) through pixel (u, v) of the gimbal camera."""
    ray = np.asarray(R_ned_from_gimbal_) @ R_GIMBAL_FROM_CAMERA @ ray_from_pixel(u_px, v_px, intrinsics)
    return ray / np.linalg.norm(ray)


def direction_ned(yaw_rad: float, pitch_rad: float) -> np.ndarray:
    """Unit NED vector at azimuth ``yaw_rad`` (from North, clockwise) and elevation ``pitch_rad``."""
    c = math.cos(pitch_rad)
    return np.array([c * math.cos(yaw_rad), c * math.sin(yaw_rad), -math.sin(pitch_rad)])


NADIR_DEADBAND = 0.02
"""Targets within ~1.1 deg of straight down need no yaw: their azimuth is noise."""


def azimuth_elevation_ned(v: np.ndarray) -> tuple[float, float, float]:
    """(azimuth from North, elevation from the horizon, horizontal length) of a NED vector; the
    azimuth is meaningless when the horizontal length is ~0 (straight up or down)."""
    h = math.hypot(v[0], v[1])
    return math.atan2(v[1], v[0]), math.atan2(-v[2], h), h


def gimbal_yaw_rad(R_ned_from_gimbal_: np.ndarray) -> float:
    """The yaw joint's earth-frame direction: the azimuth of boresight + camera-up, defined for
    every pitch of a yaw/pitch gimbal including straight down (where the boresight has none)."""
    R = np.asarray(R_ned_from_gimbal_, float)
    f = R[:, 0] - R[:, 2]
    return math.atan2(f[1], f[0])


def gimbal_axis_errors(R_ned_from_gimbal_: np.ndarray, target_ned) -> tuple[float, float]:
    """(yaw, pitch) joint errors (rad) that bring the unit direction ``target_ned`` onto the
    boresight of a yaw (about earth-down) / pitch (from the horizon) gimbal.

    Regular near nadir and on either Euler branch the gimbal may report: the yaw is the joint's
    direction (:func:`gimbal_yaw_rad`), not the boresight's azimuth; a target within
    ``NADIR_DEADBAND`` of straight down needs no yaw; a target behind the nadir (yaw error beyond
    90 deg, the keyhole of a gimbal whose pitch stops at -90 deg) is reached by yawing round while
    the pitch goes to straight down, never by pitching past the limit."""
    R = np.asarray(R_ned_from_gimbal_, float)
    d = np.asarray(target_ned, float)
    d = d / math.sqrt(d.dot(d))  # np.linalg.norm's own arithmetic for a vector, without its overhead
    az_t, el_t, h_t = azimuth_elevation_ned(d)
    _, el_b, _ = azimuth_elevation_ned(R[:, 0])
    yaw_err = 0.0 if h_t < NADIR_DEADBAND else float(wrap_pi(az_t - gimbal_yaw_rad(R)))
    pitch_err = el_t - el_b if abs(yaw_err) <= math.pi / 2 else -math.pi / 2 - el_b
    return yaw_err, pitch_err


class LosVectorRate:
    """Angular velocity (rad/s, NED) of the line of sight from successive unit LOS vectors,
    low-pass filtered (time constant ``tau_s``); regular at nadir, unlike yaw/pitch rates."""

    def __init__(self, tau_s: float) -> None:
        self.tau_s = tau_s
        self.last: tuple[float, np.ndarray] | None = None
        self.omega_rad_s = np.zeros(3)

    def update(self, t_s: float, d_ned: np.ndarray) -> np.ndarray:
        if self.last is not None and t_s > self.last[0]:
            dt = t_s - self.last[0]
            raw = np.cross(self.last[1], d_ned) / dt
            a = dt / (self.tau_s + dt)
            self.omega_rad_s = (1 - a) * self.omega_rad_s + a * raw
        self.last = (t_s, np.asarray(d_ned, float))
        return self.omega_rad_s.copy()

    def reset(self) -> None:
        self.last = None
        self.omega_rad_s = np.zeros(3)


def los_yaw_pitch_rates(d_ned, omega_rad_s, rate_max_rad_s: float, step_s: float = 0.05) -> tuple[float, float]:
    """Feed-forward for a yaw/pitch gimbal: the azimuth and elevation rates (rad/s) of a line of
    sight ``d_ned`` (unit) turning at ``omega_rad_s`` (NED angular velocity, e.g. from
    :class:`LosVectorRate`), each clipped to ``rate_max_rad_s``. Near nadir (within
    5 * NADIR_DEADBAND) the azimuth rate is meaningless and 0 is returned for it."""
    d = np.asarray(d_ned, float)
    w = np.asarray(omega_rad_s, float)
    require_finite(d_ned=d, omega_rad_s=w)
    require_positive(rate_max_rad_s=rate_max_rad_s, step_s=step_s)
    d2 = d + np.cross(w, d) * step_s
    az1, el1, h1 = azimuth_elevation_ned(d)
    az2, el2, _ = azimuth_elevation_ned(d2 / np.linalg.norm(d2))
    yaw_rate = float(wrap_pi(az2 - az1)) / step_s if h1 > 5 * NADIR_DEADBAND else 0.0
    lim = rate_max_rad_s
    return float(np.clip(yaw_rate, -lim, lim)), float(np.clip((el2 - el1) / step_s, -lim, lim))
