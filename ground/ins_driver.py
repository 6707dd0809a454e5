"""The ground EKF's *predict* side: the IMU steps of :class:`ground.imu_chain.ImuChain` turned into
EKF predictions, the no-sideslip constraint, and coasting over gaps (the camera and its IMU
unplugged, a USB reset), with the camera time the state stands at. One job: move the state along
in time; no fix, no I/O.

An outage is measured in process time, not in the camera's timestamps: a reconnected RealSense
restarts its clock, and the stretch without IMU must still be coasted (and its sigma grown) exactly
once. From ``BLIND_RESTART_S`` of blindness on, the start is in doubt (:meth:`ground.fusion.Trust.blind`).
"""

from __future__ import annotations

import logging
import math
from collections import deque

from ground.fusion import COURSE_RESET_SIGMA_YAW_RAD

log = logging.getLogger(__name__)

BLIND_RESTART_S = 2.0
"""An IMU gap at least this long (camera unplugged) makes the filter provisional again."""
BLIND_TURN_RATE_RAD_S = 0.3
"""How fast the heading may change while no gyro sample arrives (a ground vehicle turning)."""
ACCEL_SMOOTH_S = 0.1
"""Time constant of the levelled specific force's running mean (:attr:`InsDriver.accel_level_smooth_mps2`):
what carries the published velocity to the present, without one sample's noise or vibration."""
BORESIGHT_RATE_KEEP = 512
"""IMU steps of the boresight speed's rate kept (:meth:`InsDriver.boresight_speed_lead_mps`): 2.5 s at the
D435i's 200 Hz, beyond the depth odometer's longest interval (``max_dt_s`` 0.6 s)."""


class InsDriver:
    """Drives ``ekf`` (:class:`shared.estimation.ground_ins.GroundInsEkf`) with ``imu``
    (:class:`ground.imu_chain.ImuChain`); ``cfg``: :class:`ground.config.GroundConfig`;
    ``trust``: the :class:`ground.fusion.Trust` a long blind stretch puts in doubt."""

    def __init__(self, cfg, ekf, imu, trust, journal) -> None:
        self.cfg, self.ekf, self.imu, self.clock = cfg, ekf, imu, imu.clock
        self.trust, self.journal, self.counts = trust, journal, journal.counts
        self.t_state_cam_s: float | None = None  # camera time of the EKF state
        self._since_nhc = 0.0
        self._coasted_to_s: float | None = None  # process time up to which an IMU gap was coasted
        self._gap_coasted = False  # this batch's IMU gap was coasted on the process clock already
        self.no_sideslip_held_s = 0.0
        """Camera time the no-side-slip constraint stays off for (:meth:`hold_no_sideslip`)."""
        self.accel_level_smooth_mps2 = None
        """Levelled specific force (forward, right; m/s^2, the accelerometer's bias not removed),
        averaged over the last ~``ACCEL_SMOOTH_S`` of predictions; None before the first."""
        self.imu_steps_since_start = 0
        """IMU samples the EKF predicted over since the last (re)start (:meth:`anchor_state`); a coast
        over a gap is none (its input is the bias itself: the velocity stays as it was)."""
        self._bore_rate = deque(maxlen=BORESIGHT_RATE_KEEP)
        """(camera time at the step's end, dt_s, d(v . boresight)/dt) of each IMU step since the last restart."""

    def anchor_state(self) -> None:
        """A (re)start: the state stands at the chain's last gyro sample, no IMU step taken yet."""
        self.t_state_cam_s = self.imu.last_gyro_t_s
        self.imu_steps_since_start = 0
        self._bore_rate.clear()

    def state_time_s(self, now_s: float) -> float:
        """Process time of the EKF state (``now_s`` while it has none)."""
        return self.clock.to_process(self.t_state_cam_s) if self.t_state_cam_s is not None else now_s

    def imu_gap_s(self, now_s: float) -> float:
        """How late the IMU is: time since the last batch beyond the usual batch spacing."""
        return self.imu.gap_s(now_s)

    def imu_live(self, now_s: float | None) -> bool:
        """The IMU's samples are current (not late by more than ``max_imu_gap_s``)."""
        return now_s is None or self.imu_gap_s(now_s) <= self.cfg.ekf.max_imu_gap_s

    def add_frame_time(self, t_cam_s: float, now_s: float) -> None:
        if self.clock.observe(t_cam_s, now_s):
            self.restart_chain("camera clock jump")

    def restart_chain(self, why: str) -> None:
        self.imu.restart(why)
        self.t_state_cam_s = None
        self.accel_level_smooth_mps2 = None  # what the vehicle did before is not what it does now
        self._bore_rate.clear()

    def add_imu(self, samples, now_s: float, new_batch: bool = True) -> None:
        """Feed the IMU samples that came with a frame (camera time, FRD); a frame's samples may
        come in several calls, the first with ``new_batch`` (see the module notes on outages)."""
        if samples and new_batch:
            self._gap_coasted = False
            last_rx_s = self.imu.last_rx_s
            gap_s = self.imu.begin_batch(now_s)
            if gap_s is not None and gap_s > self.cfg.camera.stall_timeout_s and self.ekf.initialised:
                start = last_rx_s if self._coasted_to_s is None else max(last_rx_s, self._coasted_to_s)
                self.counts["imu_gaps"] += 1
                self._coast(max(now_s - start, 0.0), blind_s=gap_s)
                self._gap_coasted = True  # the batch's own timestamps will show the gap again
            self._coasted_to_s = None
        for step in self.imu.steps(samples, self.cfg.ekf.max_imu_gap_s):
            self._predict(step)

    def _predict(self, step) -> None:
        """One :class:`ground.imu_chain.GyroStep`: the EKF predicted over it (or coasted over a gap)."""
        t_s = step.t_s
        if step.dt_s is None:
            if self.ekf.initialised and self.t_state_cam_s is None:
                self.t_state_cam_s = t_s
            return
        dt = step.dt_s
        if dt > self.cfg.ekf.max_imu_gap_s:
            if self._gap_coasted:  # already coasted on the process clock
                self._gap_coasted = False
                if self.ekf.initialised:
                    self.t_state_cam_s = t_s
                return
            self.counts["imu_gaps"] += 1
            if self.ekf.initialised:
                self._coast(dt)
                self.t_state_cam_s = t_s
            return
        if self.imu.accel_frd_mps2 is None or not self.ekf.initialised:
            return
        if not self.ekf.predict(self.imu.accel_level_mps2, float(step.gyro_frd_rad_s[2]), dt):
            self.counts["imu_dropped"] += 1
            return
        self.t_state_cam_s = t_s
        self.imu_steps_since_start += 1
        self._bore_rate.append((t_s, dt, self._boresight_rate(float(step.gyro_frd_rad_s[2]))))
        a = self.imu.accel_level_mps2
        w = dt / (ACCEL_SMOOTH_S + dt)
        self.accel_level_smooth_mps2 = a.copy() if self.accel_level_smooth_mps2 is None else \
            self.accel_level_smooth_mps2 + w * (a - self.accel_level_smooth_mps2)
        self._since_nhc += dt
        self.no_sideslip_held_s = max(self.no_sideslip_held_s - dt, 0.0)
        if self._since_nhc >= 1.0 / self.cfg.ekf.no_sideslip_rate_hz:
            self._since_nhc = 0.0
            # linearised around a heading that may be off by anything (after a blind interval), the
            # constraint would rotate the velocity onto the wrong axis: wait for a heading first
            if self.no_sideslip_held_s > 0.0:
                self.counts["no_sideslip_held_camera_sideways"] += 1
            elif self.ekf.sigma_yaw_rad <= COURSE_RESET_SIGMA_YAW_RAD:
                self.ekf.update_no_sideslip(self.cfg.ekf.no_sideslip_sigma_mps,
                                            math.radians(self.cfg.camera.mount_yaw_deg))
            else:
                self.counts["no_sideslip_skipped_no_heading"] += 1

    def _boresight_rate(self, gyro_z_rad_s: float) -> float:
        """d(v . b)/dt of the state just predicted, b the boresight (the state's heading): the forward
        specific force less its bias plus the yaw rate times the speed across the boresight
        (d b / dt = yaw rate x the right axis)."""
        x = self.ekf.x
        yaw = float(x[4])
        v_right = -math.sin(yaw) * float(x[2]) + math.cos(yaw) * float(x[3])
        return float(self.imu.accel_level_mps2[0] - x[5]) + (gyro_z_rad_s - float(x[7])) * v_right

    def boresight_speed_lead_mps(self, t0_cam_s: float, t1_cam_s: float) -> float | None:
        """How much the state's speed along the boresight exceeds that speed's mean over camera times
        [``t0_cam_s``, ``t1_cam_s``] (a depth-odometer reading's two frames), by the IMU alone:
        v(t_state) - mean = integral over (t1, t_state] of the rate + (1 / T) integral over [t0, t1] of the rate
        times (s - t0) (constant acceleration a: a T / 2). None when the IMU steps since the last restart
        do not cover ``t0_cam_s`` or the interval is not positive."""
        T = t1_cam_s - t0_cam_s
        if not (math.isfinite(T) and T > 0.0) or not self._bore_rate:
            return None
        first_t, first_dt, _ = self._bore_rate[0]
        if first_t - first_dt > t0_cam_s + 1e-6:
            return None
        lead = 0.0
        for t_end, dt, rate in self._bore_rate:
            s0, s1 = t_end - dt, t_end
            if s1 <= t0_cam_s:
                continue
            after = max(s1 - max(s0, t1_cam_s), 0.0)  # the part past the second frame: all of it counts
            lead += rate * after
            a, b = max(s0, t0_cam_s), min(s1, t1_cam_s)
            if b > a:  # the part inside: weighted by (s - t0) / T at its middle
                lead += rate * (b - a) * ((a + b) / 2.0 - t0_cam_s) / T
        return lead

    def hold_no_sideslip(self, duration_s: float) -> None:
        """The camera moves sideways (the depth odometer says so): its axis is not the vehicle's, and
        the no-side-slip constraint is not applied for the next ``duration_s`` of IMU time."""
        self.no_sideslip_held_s = max(self.no_sideslip_held_s, duration_s)

    def _coast(self, gap_s: float, blind_s: float | None = None) -> None:
        """No IMU for ``gap_s`` (camera unplugged, USB reset): constant velocity and heading (the
        bias-compensated input is zero), and the position / velocity sigmas grown by what the
        vehicle could have done meanwhile (``blind_speed_mps``). ``blind_s``: the whole outage so
        far (it may be coasted in several pieces), which decides whether the filter restarts."""
        self.accel_level_smooth_mps2 = None  # the acceleration before the gap says nothing of after
        blind_s = gap_s if blind_s is None else blind_s
        x = self.ekf.x
        remaining = min(gap_s, 60.0)
        while remaining > 1e-9:
            dt = min(remaining, 1.0)
            self.ekf.predict(x[5:7], float(x[7]), dt)
            remaining -= dt
        grow_m = self.cfg.ekf.blind_speed_mps * gap_s
        self.ekf.inflate_position(grow_m)
        self.ekf.inflate_heading(BLIND_TURN_RATE_RAD_S * gap_s)
        log.warning("IMU gap of %.2f s: coasted at constant velocity, position sigma grown by %.1f m, heading sigma "
                    "by %.0f deg", gap_s, grow_m, math.degrees(min(BLIND_TURN_RATE_RAD_S * gap_s, math.pi)))
        if blind_s >= BLIND_RESTART_S and self.ekf.initialised and not self.trust.after_blind:
            self.trust.blind(blind_s, self.journal)

    def coast_to(self, now_s: float) -> None:
        """Before a fix while the IMU is late: bring the state to ``now_s`` at constant velocity
        (the fix must be compared with where the vehicle could be now, not where it was)."""
        if not self.ekf.initialised or self.t_state_cam_s is None or self.clock.offset_s is None:
            return
        target = self.clock.to_camera(now_s)
        gap = target - self.t_state_cam_s
        # a slow frame (the IMU comes with the frames) is not an outage: only a stall is coasted over
        if gap > self.cfg.camera.stall_timeout_s and self.imu_gap_s(now_s) > 0.0:
            self.counts["imu_gaps"] += 1
            last_rx_s = self.imu.last_rx_s
            blind = now_s - last_rx_s if last_rx_s is not None else gap
            self._coast(gap, blind_s=blind)
            self.t_state_cam_s = target
            self.imu.last_gyro_t_s = target
            self._coasted_to_s = now_s
