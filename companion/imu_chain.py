"""The UAV's IMU into its two filters: the INS EKF's prediction (:class:`companion.uav_track.UavTrack`)
and the Eq. 17-18 relative filter's (:class:`shared.estimation.relative_filter.RelativeFilter`), with
the autopilot's yaw fused as the EKF's heading. One job, taken out of
:class:`companion.positions.PositionSolver`.

Samples are integrated (dt-weighted mean specific force and yaw rate for the EKF, the plain mean for
the relative filter) and both filters predicted once per ``period_s`` of samples (issue #25: a
predict per sample cost most of the companion's telemetry CPU); whoever reads or updates a filter
calls :meth:`ImuChain.flush` first. Pure: decoded samples in; time is the companion clock (s)."""

from __future__ import annotations

import math

import numpy as np

from shared.estimation.ins_ekf import CorrelatedStream, level_specific_force
from shared.geometry.conversion import accel_ned_from_imu
from shared.geometry.rotations import R_ned_from_body_euler

IMU_PREDICT_PERIOD_S = 0.05
"""The default ``period_s``; 0 = a predict at every sample (the code path before, kept for the
benchmark's baseline)."""
AUTOPILOT_YAW_SIGMA_RAD = math.radians(3.0)
AUTOPILOT_YAW_CORRELATION_S = 60.0
"""The autopilot's yaw (compass / GSF) is wrong by the same few degrees for minutes: fused every
0.2 s as white it shrank the EKF's heading sigma to a tenth of a degree around that error. Each
one is fused as worth one independent look per correlation time
(:class:`shared.estimation.ins_ekf.CorrelatedStream`): the heading is as good as the autopilot's, not
better (issue #20)."""
HEADING_PERIOD_S = 0.2
"""How often the autopilot's yaw is fused (s of predictions)."""


class ImuChain:
    """HIGHRES_IMU / SCALED_IMU samples of ``inputs`` (:class:`companion.inputs.VehicleInputs`, with
    its ATTITUDE and FOLLOW_TARGET; ``freshness``: their age limits) into ``ekf``
    (:class:`shared.estimation.ins_ekf.PlanarInsEkf`) and ``relative``."""

    def __init__(self, inputs, freshness, ekf, relative, period_s: float = IMU_PREDICT_PERIOD_S, track=None) -> None:
        self.inputs = inputs
        self.track = track
        """:class:`companion.uav_track.UavTrack` of ``ekf``, whose ``state_t_s`` each predict moves on (or None)."""
        self.fresh = freshness
        self.ekf = ekf
        self.relative = relative
        self.period_s = period_s
        self._last_imu_t_boot_s: float | None = None
        self._last_heading_t_s: float | None = None
        self._heading_stream = CorrelatedStream(AUTOPILOT_YAW_CORRELATION_S)
        self._reset()

    def _reset(self) -> None:
        self._f_sum = [0.0, 0.0, 0.0]  # sum of specific force * dt (EKF) and of samples (relative)
        self._rel_sum = [0.0, 0.0, 0.0]
        self._n = 0
        self._gz_sum = 0.0
        self._dt = 0.0
        self._now_s: float | None = None
        self._att = None
        self._t0_s: float | None = None

    def on_imu(self, kind: str, imu, now_s: float) -> None:
        """One IMU sample (``inputs.imu_listeners``' signature); dropped without a fresh ATTITUDE."""
        att = self.inputs.get("ATTITUDE")
        if att is None or self.inputs.age_s("ATTITUDE", now_s) > self.fresh.attitude_max_age_s:
            return
        if self.period_s <= 0:
            self._on_imu_each(imu, att, now_s)
            return
        f = imu.specific_force_frd_mps2
        dt = None if self._last_imu_t_boot_s is None else imu.t_s - self._last_imu_t_boot_s
        self._last_imu_t_boot_s = imu.t_s
        if not (math.isfinite(f[0]) and math.isfinite(f[1]) and math.isfinite(f[2])):
            self.flush()
            self._on_imu_each(imu, att, now_s, dt)  # the per-sample path counts and drops it
            return
        if dt is not None and 0 < dt <= 0.5:
            fs = self._f_sum
            fs[0] += f[0] * dt
            fs[1] += f[1] * dt
            fs[2] += f[2] * dt
            self._gz_sum += float(imu.gyro_frd_rad_s[2]) * dt
            self._dt += dt
        elif self._dt > 0:  # a gap: what was integrated before it is predicted on its own
            self.flush()
        rs = self._rel_sum
        rs[0] += f[0]
        rs[1] += f[1]
        rs[2] += f[2]
        self._n += 1
        self._now_s = now_s
        self._att = att
        if self._t0_s is None:
            self._t0_s = now_s
        if now_s - self._t0_s >= self.period_s - 1e-9 or self._dt >= self.period_s:
            self.flush()

    def flush(self) -> None:
        """Predict both filters with the IMU samples integrated since the last flush."""
        n = self._n
        if n == 0:
            return
        att, now_s, dt = self._att, self._now_s, self._dt
        rs, fs, gz = self._rel_sum, self._f_sum, self._gz_sum
        self._reset()
        if self.relative.x is not None:  # before its first look it has nothing to predict (nor uses a_uav)
            R = R_ned_from_body_euler(att.roll_rad, att.pitch_rad, att.yaw_rad)
            a_uav = accel_ned_from_imu((rs[0] / n, rs[1] / n, rs[2] / n), R)
            self._predict_relative(a_uav, now_s)
        if self.ekf.initialised and dt > 0:
            self._predict_ekf((fs[0] / dt, fs[1] / dt, fs[2] / dt), gz / dt, dt, att, now_s)

    def _on_imu_each(self, imu, att, now_s: float, dt: float | None | bool = False) -> None:
        R = R_ned_from_body_euler(att.roll_rad, att.pitch_rad, att.yaw_rad)
        a_uav = accel_ned_from_imu(imu.specific_force_frd_mps2, R)
        self._predict_relative(a_uav, now_s)
        if dt is False:
            dt = None if self._last_imu_t_boot_s is None else imu.t_s - self._last_imu_t_boot_s
            self._last_imu_t_boot_s = imu.t_s
        if self.ekf.initialised and dt is not None and 0 < dt <= 0.5:
            self._predict_ekf(imu.specific_force_frd_mps2, float(imu.gyro_frd_rad_s[2]), dt, att, now_s)

    def _predict_ekf(self, f_frd_mps2, yaw_rate_rad_s: float, dt: float, att, now_s: float) -> None:
        """The EKF's predict over ``dt`` (s) with the mean specific force (FRD) and yaw rate, and every
        :data:`HEADING_PERIOD_S` the autopilot's yaw."""
        if self.ekf.predict(level_specific_force(f_frd_mps2, att.roll_rad, att.pitch_rad), yaw_rate_rad_s, dt) \
                and self.track is not None:
            self.track.state_t_s = now_s
        if self._last_heading_t_s is None or now_s - self._last_heading_t_s >= HEADING_PERIOD_S:
            self._last_heading_t_s = now_s
            self.autopilot_heading(att.yaw_rad, now_s)

    def autopilot_heading(self, yaw_rad: float, now_s: float) -> None:
        """The autopilot's yaw as the EKF's heading, worth one look per correlation time
        (:data:`AUTOPILOT_YAW_CORRELATION_S`), never below its own error."""
        k = self._heading_stream.variance_factor(now_s)
        self.ekf.update_heading(yaw_rad, AUTOPILOT_YAW_SIGMA_RAD * math.sqrt(k))
        # over minutes the updates would still shrink it below the autopilot's own error: a floor
        self.ekf.floor_heading_sigma(AUTOPILOT_YAW_SIGMA_RAD)

    def _predict_relative(self, a_uav, now_s: float) -> None:
        """Eq. 17-18 prediction with the UAV's acceleration and the partner's (when fresh)."""
        ft = self.inputs.get("FOLLOW_TARGET")
        a_ground = np.zeros(3)
        known = ft is not None and ft.acc_ned_mps2 is not None and \
            self.inputs.age_s("FOLLOW_TARGET", now_s) <= self.fresh.follow_target_max_age_s
        if known:
            a_ground = np.asarray(ft.acc_ned_mps2)
        self.relative.predict(now_s, a_ground - a_uav, target_accel_known=known)
