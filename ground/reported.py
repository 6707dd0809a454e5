"""What the ground unit's outputs send: the EKF's state brought to the present, with honest
accuracies (grown while blind or without IMU, floored by the UAV's cross fix, widened while the
start is unconfirmed) and the health (GPS_INPUT fix_type) from
:class:`shared.process.health.FixHealthPolicy`; the acceleration and rates for FOLLOW_TARGET,
withheld when stale or misrotated. Reads the filter, changes nothing in it. No I/O."""

from __future__ import annotations

import logging
import math

import numpy as np

from ground.fusion import COURSE_RESET_SIGMA_YAW_RAD, MAX_SIGMA_YAW_RAD
from shared.geometry.accuracy import horizontal_accuracy_m
from shared.geometry.geodesy import geodetic_from_ned
from shared.geometry.motion_models import carry_position
from shared.mavlink.autopilot_feed import PositionEstimate

UNCONFIRMED_SIGMA_M = 6.0
"""Per-axis sigma added to the published position while the start is unconfirmed: the Eq. 8 error
of a heading ~35 deg off at the ~10 m range of a sign (what one photo's homography can do)."""
MAX_SIGMA_VEL_MPS = 0.7
"""Above this velocity sigma the velocity is reported as unknown."""


class ReportedEstimate:
    """Reads ``fusion`` (:class:`ground.fusion.FixFusion`: the EKF, what was fused, the trust),
    ``ins`` (:class:`ground.ins_driver.InsDriver`: the state's time, the IMU), ``uav``
    (:class:`ground.uav_fusion.UavFusion`: the cross fixes' floor) and ``standing`` (``now_s -> bool``:
    :meth:`ground.start_policy.StandingConfirmation.standing`; None: never taken as standing)."""

    def __init__(self, fusion, ins, uav, standing=None) -> None:
        self.fusion, self.ins, self.uav, self.standing = fusion, ins, uav, standing
        self.cfg, self.ekf, self.trust, self.journal = fusion.cfg, fusion.ekf, fusion.trust, fusion.journal
        self.health_policy = self.cfg.ekf.health_policy

    def rates_frd_rad_s(self, now_s: float | None = None) -> tuple | None:
        """The last gyro sample (FRD, rad/s), None while the IMU is silent (a stale one is a lie)."""
        return tuple(float(r) for r in self.ins.imu.gyro_frd_rad_s) if self.ins.imu_live(now_s) else None

    def accel_ned_mps2(self, now_s: float | None = None) -> np.ndarray | None:
        """Horizontal kinematic acceleration (NED, down = 0) from the last levelled IMU sample;
        None while the IMU is silent (``now_s`` given) or the heading that rotates it into NED is
        unknown: the UAV integrates this between looks (Eq. 17-18), and a stale or misrotated one
        drags its estimate of us off."""
        if not self.ins.imu_live(now_s):
            return None
        if not self.ekf.initialised:
            return np.zeros(3)
        if self.ekf.sigma_yaw_rad > COURSE_RESET_SIGMA_YAW_RAD:  # rotated into NED by a heading we do not know
            return None
        return self._level_to_ned(self.ins.imu.accel_level_mps2)

    def _level_to_ned(self, accel_level_mps2) -> np.ndarray:
        """A levelled specific force (forward, right) as kinematic acceleration in NED (down 0): the
        accelerometer's bias state removed, rotated by the heading."""
        x = self.ekf.x
        f = np.asarray(accel_level_mps2, dtype=float) - x[5:7]
        c, s = math.cos(x[4]), math.sin(x[4])
        return np.array([c * f[0] - s * f[1], s * f[0] + c * f[1], 0.0])

    def carried_velocity(self, now_s: float, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The state's velocity carried ``dt_s`` (the state's age) to ``now_s``: (velocity NE m/s,
        its 2x2 covariance, the position's extra NE m for the same stretch). With the IMU's
        acceleration (its running mean, the heading known): v + a dt and 1/2 a dt^2; what the
        acceleration may have become meanwhile (``ekf.max_jerk_mps3``) adds (1/2 J dt^2)^2 per axis.
        Not carried (the state's velocity as it is), the variance still grows so: an IMU gone
        silent leaves the age itself to say how stale it is. The state's velocity 0.25-0.3 s old,
        uncarried, was 0.25-0.38 m/s off while a rover braked at 1.2 m/s^2 and claimed 0.11-0.14."""
        x, P = self.ekf.x, self.ekf.P
        v = np.array(x[2:4], dtype=float)
        extra = np.zeros(2)
        smooth = self.ins.accel_level_smooth_mps2
        if smooth is not None and self.ins.imu_live(now_s) and self.ekf.sigma_yaw_rad <= COURSE_RESET_SIGMA_YAW_RAD:
            a = self._level_to_ned(smooth)[:2]
            v = v + a * dt_s
            extra = 0.5 * a * dt_s * dt_s
        jerk = 0.5 * self.cfg.ekf.max_jerk_mps3 * dt_s * dt_s
        return v, P[2:4, 2:4] + np.eye(2) * jerk ** 2, extra

    def _held_standing(self, now_s: float) -> bool:
        """Standing, and the zero-velocity updates hold the position: then it does not hang on the
        heading, and an uncertain heading does not make it a 2-D fix (the yaw is still sent as unknown).
        In two pair runs (2026-12-22) the head's sweeps at a stop took the heading's sigma past 10 deg,
        the gyro's bias unobserved there: our fix went 2-D for 10.4-10.5 s while claiming 0.31 m, and
        ArduRover's EKF3 dropped our position meanwhile. Moving, the heading's rule holds again."""
        return self.standing is not None and self.cfg.ekf.zupt_sigma_mps > 0.0 and bool(self.standing(now_s))

    def estimate(self, now_s: float, t_unix_s: float, origin) -> PositionEstimate | None:
        """The position to publish at process time ``now_s`` (extrapolated from the EKF state with
        its velocity and the IMU's acceleration, :meth:`carried_velocity`; ``origin``: the EKF's
        :class:`shared.geometry.geodesy.GeodeticOrigin`), with
        honest accuracies and health; None before the first fix."""
        if not self.ekf.initialised or origin is None:
            return None
        e = self.cfg.ekf
        t_state = self.ins.state_time_s(now_s)
        dt = min(max(now_s - t_state, 0.0), 3.0)
        x = self.ekf.x
        P = self.ekf.P
        pos, cov2 = carry_position(x[0:2], P[0:2, 0:2], x[2:4], P[2:4, 2:4], dt)
        v, cov_v2, extra = self.carried_velocity(now_s, dt)
        pos = pos + extra
        gap = self.ins.imu_gap_s(now_s)
        if not self.fusion.has_imu:
            cov2 = cov2 + np.eye(2) * self.fusion.walk_sigma_m(now_s) ** 2
        elif gap > e.max_imu_gap_s:
            blind = e.blind_speed_mps * min(gap, 3600.0)
            cov2 = cov2 + np.eye(2) * blind ** 2
        cov2 = self.uav.floor_cov(cov2)
        confirmed = self.trust.confirmed
        if not confirmed:
            cov2 = cov2 + np.eye(2) * UNCONFIRMED_SIGMA_M ** 2
        hacc = horizontal_accuracy_m(cov2)
        fix_age = self.fusion.health_fix_age_s(now_s)
        trusted = gap <= e.max_imu_gap_s and confirmed and (self.ekf.sigma_yaw_rad <= MAX_SIGMA_YAW_RAD
                                                            or self._held_standing(now_s))
        health = self.health_policy.classify(hacc, fix_age, trusted)
        alt = self.cfg.vehicle.ground_alt_amsl_m
        down = 0.0 if alt is None else origin.alt_m - alt
        lat, lon, _ = geodetic_from_ned(np.array([pos[0], pos[1], down]), origin)
        cov = np.zeros((3, 3))
        cov[:2, :2] = cov2
        cov[2, 2] = 0.5 ** 2
        cov_v = np.zeros((3, 3))
        cov_v[:2, :2] = cov_v2
        cov_v[2, 2] = 0.1 ** 2
        # a velocity we do not know (just started, long blind stretch) is not sent: GPS_INPUT sets its
        # ignore flags instead of asserting one (zeros would say "stationary"); nor the start's prior
        # before anything measured it (exactly 0: the rover's second GPS_INPUT on ArduRover carried it,
        # its sigma 0.69 m/s, the no-side-slip constraint's work); nor before an IMU step has carried the
        # state since the start: the scene thread started the filter between a frame's IMU and its odometer
        # speed, whose zero-velocity update left the start's 0 bit for bit (innovation 0 - 0), and the first
        # GPS_INPUT sent vn = ve = 0 at speed_accuracy 0.17 m/s (ArduRover standing, 1 run in 6), on the wire
        # the start's unmeasured zero; one frame (0.2 s) later the IMU has carried it
        vel_known = math.sqrt(max(cov_v2[0, 0], cov_v2[1, 1])) <= MAX_SIGMA_VEL_MPS and self.fusion.velocity_measured \
            and (self.ins.imu_steps_since_start > 0 or not self.fusion.has_imu)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(cov)) and np.all(np.isfinite(v))):
            self.journal.once("nonfinite_state", "EKF state not finite: nothing published", logging.ERROR)
            return None
        imu = self.ins.imu
        return PositionEstimate(t_unix_s=t_unix_s, t_boot_us=int(round(now_s * 1e6)), lat_deg=float(lat),
                                lon_deg=float(lon), alt_amsl_m=alt, pos_ned_m=(float(pos[0]), float(pos[1]), down),
                                cov_pos_ned_m2=cov,
                                vel_ned_mps=(float(v[0]), float(v[1]), 0.0) if vel_known else None,
                                cov_vel_ned_m2ps2=cov_v if vel_known else None, roll_rad=imu.roll_rad,
                                pitch_rad=imu.pitch_rad,
                                yaw_rad=self.ekf.yaw_rad if self.ekf.sigma_yaw_rad <= MAX_SIGMA_YAW_RAD else None,
                                sigma_yaw_rad=min(self.ekf.sigma_yaw_rad, math.pi),
                                health=health)
