"""The UAV's cross fixes of the ground vehicle (CAMERA_TRACKING_GEO_STATUS, Eq. 16 on the UAV) fused
into the ground EKF: the start on one while moving (its course gives the heading), the position
brought to the state's time, consecutive fixes' shared error, the velocity (and the heading taken
from the course when it is lost), the confirmation of a provisional start, and the floor on what we
claim while the UAV is what positions us (:meth:`UavFusion.floor_cov`). No I/O."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ground.fusion import COURSE_RESET_SIGMA_YAW_RAD, MAX_SIGMA_YAW_RAD
from shared.estimation.ins_ekf import CorrelatedStream
from shared.geometry.accuracy import floor_cov_per_axis
from shared.geometry.geodesy import ned_from_geodetic

MIN_CONFIRM_SPEED_MPS = 1.5
"""A UAV fix confirms the heading only through its velocity while the vehicle moves this fast (and
starts the filter only then: standing, its course says nothing)."""


@dataclass(frozen=True)
class UavFix:
    """A cross fix from the UAV (CAMERA_TRACKING_GEO_STATUS), SI: position, horizontal accuracy
    (DRMS, m), NED velocity and its accuracy (None when absent), process time of arrival."""

    t_rx_s: float
    lat_deg: float
    lon_deg: float
    h_acc_m: float
    vel_ne_mps: tuple | None
    vel_acc_mps: float | None
    coasting: bool = False
    """The UAV has not seen us for a while (CAMERA_TRACKING_STATUS_FLAGS_COASTING): its position of
    us is propagated with our own FOLLOW_TARGET acceleration, not measured."""


def heading_from_course(vel_ne_mps, sigma_vel_mps: float, mount_yaw_deg: float) -> tuple[float, float]:
    """(heading, sigma), rad, of the camera from the vehicle's course over ground: the velocity's
    direction plus the camera's mount yaw; its sigma from the velocity's sigma against the speed,
    plus 3 deg, at most 45 deg."""
    speed = math.hypot(*vel_ne_mps)
    yaw = math.atan2(vel_ne_mps[1], vel_ne_mps[0]) + math.radians(mount_yaw_deg)
    return yaw, min(math.atan2(sigma_vel_mps, speed) + math.radians(3.0), math.radians(45.0))


class UavFusion:
    """Fuses through ``fusion`` (:class:`ground.fusion.FixFusion`: its EKF, trust, journal and
    config, whose ``partner`` gives the fixes' sigmas and correlation times); ``ins``:
    :class:`ground.ins_driver.InsDriver`; ``ensure_origin(lat_deg, lon_deg)``: the EKF's origin (set
    at the first fix when not configured)."""

    def __init__(self, fusion, ins, ensure_origin) -> None:
        self.fusion, self.ins, self.ensure_origin = fusion, ins, ensure_origin
        self.cfg, self.ekf, self.trust, self.journal = fusion.cfg, fusion.ekf, fusion.trust, fusion.journal
        self.counts = fusion.journal.counts
        self._stream = CorrelatedStream(self.cfg.partner.uav_fix_correlation_s)
        self._vel_stream = CorrelatedStream(self.cfg.partner.uav_velocity_correlation_s)
        self._floor: tuple | None = None
        """(process time, covariance) of the last fused UAV cross fix: see :meth:`floor_cov`."""

    def add(self, fix: UavFix, now_s: float) -> bool:
        """A cross fix from the UAV, brought to the EKF state's time with the estimated velocity."""
        p = self.cfg.partner
        mount_yaw_deg = self.cfg.camera.mount_yaw_deg
        if fix.coasting:
            # our own acceleration integrated by the UAV since its last look: our information coming
            # back, not a measurement (it would refresh the fix age: shared.process.health.FixHealthPolicy)
            self.counts["uav_coasting_skipped"] += 1
            return False
        origin = self.ensure_origin(fix.lat_deg, fix.lon_deg)
        pos = ned_from_geodetic(fix.lat_deg, fix.lon_deg, origin.alt_m, origin)[:2]
        sigma = min(max(fix.h_acc_m / math.sqrt(2.0), p.uav_fix_min_sigma_m), p.uav_fix_max_sigma_m)
        cov = np.eye(2) * sigma ** 2
        if not self.ekf.initialised:
            v = fix.vel_ne_mps
            if v is None or math.hypot(*v) < MIN_CONFIRM_SPEED_MPS:
                self.journal.once("init_uav_still", "UAV fix while the vehicle stands: no heading yet, not starting "
                                                    "the EKF", logging.INFO)
                return False
            s_v = fix.vel_acc_mps / math.sqrt(2.0) if fix.vel_acc_mps else 1.0
            yaw, s_yaw = heading_from_course(v, s_v, mount_yaw_deg)
            self.fusion.initialise(pos, sigma, yaw, s_yaw, now_s, "the UAV's cross fix and course", v, s_v,
                                   kind="uav")
            self._floor = (now_s, cov)
            return True
        self.ins.coast_to(now_s)
        lag = 0.0
        if self.ins.t_state_cam_s is not None:
            lag = now_s - self.ins.state_time_s(now_s)
        if not 0.0 <= lag <= self.cfg.camera.stall_timeout_s:
            lag = 0.0
        v_est = self.ekf.velocity_ne_mps
        pos_at_state = pos - v_est * lag
        cov = cov + np.eye(2) * (0.5 * lag) ** 2
        fix_cov_ne_m2 = cov  # one fix as the UAV claims it, before the correlation factor
        # consecutive cross fixes share their error (see PartnerConfig.uav_fix_correlation_s)
        cov = cov * self._stream.variance_factor(now_s)
        ok = self.fusion.position_update(pos_at_state, cov, now_s, "uav")
        if ok:
            self._floor = (now_s, fix_cov_ne_m2)
        if ok and p.fuse_uav_velocity and fix.vel_ne_mps is not None and fix.vel_acc_mps is not None:
            self._add_velocity(fix, now_s, mount_yaw_deg)
        return ok

    def _add_velocity(self, fix: UavFix, now_s: float, mount_yaw_deg: float) -> None:
        """The fix's velocity, after its position was accepted: the heading from the course when it
        is lost, and the confirmation of a provisional start while moving with the heading known."""
        sv = max(fix.vel_acc_mps / math.sqrt(2.0), 0.2)  # vel_acc is a horizontal DRMS: per axis
        speed = math.hypot(*fix.vel_ne_mps)
        # the gyro is what carries the heading between fixes: while it is silent the course says
        # nothing about where the camera will point when it comes back
        imu_live = self.ins.imu_live(now_s)
        if imu_live and speed >= MIN_CONFIRM_SPEED_MPS and self.ekf.sigma_yaw_rad > COURSE_RESET_SIGMA_YAW_RAD:
            yaw, s_yaw = heading_from_course(fix.vel_ne_mps, sv, mount_yaw_deg)
            self.ekf.reset_heading(yaw, s_yaw)
            self.counts["heading_from_course"] += 1
            self.journal.event(f"heading lost (sigma > {math.degrees(COURSE_RESET_SIGMA_YAW_RAD):.0f} deg): taken "
                               f"from the UAV-measured course, {math.degrees(yaw) % 360:.1f} deg (sigma "
                               f"{math.degrees(s_yaw):.1f})")
        # consecutive velocities share their error too (PartnerConfig.uav_velocity_correlation_s)
        k = self._vel_stream.variance_factor(now_s)
        r = self.ekf.update_velocity(fix.vel_ne_mps, np.eye(2) * sv ** 2 * k)
        self.counts["uav_velocity_accepted" if r.accepted else "uav_velocity_rejected"] += 1
        self.fusion.velocity_measured |= r.accepted
        if r.accepted and not self.trust.confirmed and speed >= MIN_CONFIRM_SPEED_MPS:
            if not imu_live or self.ekf.sigma_yaw_rad > MAX_SIGMA_YAW_RAD:
                # position and velocity agree, but the heading is not known yet: stay provisional
                self.counts["uav_confirm_wait_heading"] += 1
            else:
                self.trust.after_blind = False
                self.trust.confirm(self.journal, "provisional start confirmed by the UAV's fix and velocity")

    def floor_cov(self, cov2: np.ndarray) -> np.ndarray:
        """While the UAV's cross fixes are what positions us (no scene fix fused within their
        correlation time before the last one), what we claim is never better than one cross fix:
        they all carry the UAV's own position error, its gimbal's and its height's, which no number
        of them averages away within that time. Per axis: the larger of the two variances."""
        if self._floor is None:
            return cov2
        t_uav, c = self._floor
        tau = self.cfg.partner.uav_fix_correlation_s
        last_scene_s = self.fusion.last_scene_fix_s
        if last_scene_s is not None and last_scene_s >= t_uav - tau:
            return cov2
        return floor_cov_per_axis(cov2, c)
