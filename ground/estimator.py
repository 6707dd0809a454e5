"""The ground unit's state estimate: the INS EKF (:class:`shared.estimation.ground_ins.GroundInsEkf`, the
paper's Fig. 13) driven by the D435i's IMU, corrected by scene fixes and by the UAV's cross fixes,
and the honest estimate the outputs send.

Time: the EKF runs on the camera's clock (IMU and frame timestamps); the process clock (``now_s``,
monotonic) stamps what goes out. ``CameraClock`` maps one onto the other and notices jumps.

- IMU (:mod:`ground.imu_chain`): accel and gyro samples may arrive separately (a D435i streams them
  at different rates); each gyro sample predicts with the latest accelerometer sample, levelled with
  the camera head's roll/pitch (calibrated while standing at start). NaN / infinite samples are
  dropped and counted; a gap is coasted, a backwards step dropped (counted).
- What counts as new evidence (:mod:`ground.evidence`): which fixes are independent, when a photo's
  heading is a repeat, when the odometer says the vehicle stands.
- Initialisation needs a position *and* a heading (no magnetometer): a scene fix that observed
  the heading (resection, reference photo), or a UAV fix while the vehicle moves (the course over
  ground of the UAV-measured velocity). Until then nothing is published.
- Independence: two fixes matched against the same survey photo are not independent (the same
  homography gives the same heading, right or wrong: in testing two such fixes agreed on a heading
  35-40 deg off). A start on fixes of one photo only is *provisional*: published, but DEGRADED with
  its accuracy widened by ``UNCONFIRMED_SIGMA_M`` until a fix from another photo or scene agrees
  with the state (position and heading), or a UAV fix with its velocity is accepted while moving.
  An independent fix that disagrees with a provisional start restarts the filter on it (still
  provisional; ``reset_counter`` increments).
- Standing still, the start's own photo again: a vehicle that keeps re-recognising the same
  scene from the same photo while the depth odometer says it stands (``STILL_SPEED_MPS``) is
  evidence that the recognition is no one-off false match and that the ranging is consistent, but
  one view's heading error is shared by all of its fixes. The start is confirmed when at least
  ``STILL_CONFIRM_FIXES`` such fixes over ``STILL_CONFIRM_S`` all agree with each other (each
  within 3 sigma of their mean, their ranges within 3 sigma of the depth noise) and their headings
  (tag + each view's own homography) follow the gyro-propagated heading over at least
  ``STILL_CONFIRM_PAN_RAD`` of camera rotation (the head pans at stops), each view's change from
  the first within ``STILL_CONFIRM_TRACK_RAD`` of the gyro's (the homography decomposition is
  right: a wrong one does not follow the gyro); then their mean position is fused once,
  with the covariance of one fix (not N: their errors are shared). Any disagreement or motion
  starts the count again. What repetition cannot reveal (the survey photo's heading tag itself
  wrong) is left to the gate: consistent refused fixes relocalise the filter.
- The same photo's heading is fused at most once in ``REF_HEADING_REPEAT_S``: consecutive frames
  matched to it share its error, and fusing each would shrink the heading sigma around it.
- Blind intervals (camera and its IMU unplugged): measured on the process clock (a reconnected
  RealSense may restart its timestamps) and coasted exactly once; from ``BLIND_RESTART_S`` on the
  filter is provisional again. While blind nothing heading-related is trusted: the UAV's fix and
  velocity confirm it only with the IMU back and the heading known (sigma <= 10 deg); a heading
  lost beyond ``COURSE_RESET_SIGMA_YAW_RAD`` is replaced by the UAV-measured course while moving,
  and the no-sideslip / forward-speed updates wait for it (linearised around an unknown heading
  they rotate the velocity onto the wrong axis). The acceleration and rates sent to the UAV in
  FOLLOW_TARGET are withheld while the IMU is silent or the heading unknown (the UAV integrates
  them between looks, Eq. 17-18).
- Relocalisation: a run of consecutive consistent fixes that the gate keeps refusing means the
  filter is confidently wrong (after a long blind stretch); it restarts at the latest fix and the
  ``reset_counter`` for VISION_POSITION_ESTIMATE / ODOMETRY increments.
- No IMU at all (``camera.source = 'frames'``, a phone walk): nothing predicts; the filter starts
  on two agreeing fixes without a heading (reported unknown), and between fixes its position sigma
  grows by ``blind_speed_mps`` per second (the walker may have gone that far). It is never HEALTHY.
- Health (GPS_INPUT fix_type): HEALTHY when the horizontal accuracy is within the healthy gate,
  a fix was fused within ``max_fix_age_s`` and the IMU is flowing; DEGRADED up to the lost gate;
  LOST beyond. Without IMU the position sigma grows with ``blind_speed_mps``.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from ground.evidence import REF_HEADING_REPEAT_S, STILL_SPEED_MPS, PhotoHeadingMemory, StillWindow, fix_key
from ground.imu_chain import CameraClock, ImuChain
from shared.estimation.ground_ins import GroundInsEkf
from shared.estimation.ins_ekf import CorrelatedStream, InsNoise
from shared.geometry.accuracy import floor_cov_per_axis, horizontal_accuracy_m
from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_ned, ned_from_geodetic
from shared.geometry.motion_models import carry_position
from shared.mavlink.autopilot_feed import PositionEstimate
from shared.process.log_once import log_once

__all__ = ["REF_HEADING_REPEAT_S", "STILL_SPEED_MPS", "CameraClock", "GroundEstimator", "UavFix"]

log = logging.getLogger(__name__)

INIT_CONFIRM_S = 5.0
"""A first scene fix must be confirmed by a second, agreeing one within this time."""
BLIND_RESTART_S = 2.0
"""An IMU gap at least this long (camera unplugged) makes the filter provisional again."""
INIT_CANDIDATES = 8
"""Recent first scene fixes kept to find an agreeing (preferably independent) pair."""
UNCONFIRMED_SIGMA_M = 6.0
"""Per-axis sigma added to the published position while the start is unconfirmed: the Eq. 8 error
of a heading ~35 deg off at the ~10 m range of a sign (what one photo's homography can do)."""
MIN_CONFIRM_SPEED_MPS = 1.5
"""A UAV fix confirms the heading only through its velocity while the vehicle moves this fast."""
MAX_SIGMA_YAW_RAD = math.radians(10.0)
STILL_CONFIRM_FIXES = 3
"""Agreeing fixes of the start's own photo, standing, that confirm a provisional start ..."""
STILL_CONFIRM_S = 0.3
"""... spread over at least this long (consecutive frames of one instant are one look) ..."""
STILL_CONFIRM_PAN_RAD = math.radians(8.0)
"""... and over at least this much camera rotation (the gyro's): each view's heading (the photo's
tag + that view's homography) must follow the gyro. A camera that does not turn sees one view: the
same homography every time, whose heading error repetition cannot reveal; it stays provisional."""
STILL_CONFIRM_TRACK_RAD = math.radians(2.0)
"""How closely each view's heading change (from the first view) must equal the gyro's: a wrong
homography decomposition does not follow the gyro (measured on the street scenario: within 0.1 deg
over 11 deg of pan)."""
COURSE_RESET_SIGMA_YAW_RAD = math.radians(30.0)
"""Heading sigma above which a moving vehicle's course (the UAV's velocity) replaces the heading
outright instead of being linearised around a heading that may be off by anything."""
"""Above this heading sigma the heading is reported as unknown (GPS_INPUT yaw 0)."""
MAX_SIGMA_VEL_MPS = 0.7
"""Above this velocity sigma the velocity is reported as unknown."""
BLIND_TURN_RATE_RAD_S = 0.3
"""How fast the heading may change while no gyro sample arrives (a ground vehicle turning)."""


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


class GroundEstimator:
    """The EKF plus everything around it. ``cfg``: :class:`ground.config.GroundConfig`."""

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        self.has_imu = cfg.camera.source != "frames"
        """False for a photo folder: a position-only filter (see the module notes)."""
        self._walk_t_s: float | None = None  # without IMU: process time up to which the sigma has grown
        e = cfg.ekf
        self.noise = InsNoise(e.accel_noise_mps2_rthz, e.gyro_noise_rad_s_rthz, e.accel_bias_rw_mps3_rthz,
                              e.gyro_bias_rw_rad_s2_rthz)
        self.ekf = GroundInsEkf(self.noise, e.gate_probability)
        v = cfg.vehicle
        self.origin: GeodeticOrigin | None = None
        if v.has_origin:
            self.origin = GeodeticOrigin(v.origin_lat_deg, v.origin_lon_deg, v.ground_alt_amsl_m or 0.0)
        self.counts: Counter = Counter()
        self.imu = ImuChain(e.tilt_calibration_s, self.counts, self._once)
        """The IMU samples' timing and levelling (:mod:`ground.imu_chain`)."""
        self.clock = self.imu.clock
        self.reset_counter = 0
        self.t_state_cam_s: float | None = None  # camera time of the EKF state
        self._since_nhc = 0.0
        self._health_policy = e.health_policy
        self._speed_stream = CorrelatedStream(e.odometry_correlation_s)
        self._uav_stream = CorrelatedStream(cfg.partner.uav_fix_correlation_s)
        self._uav_vel_stream = CorrelatedStream(cfg.partner.uav_velocity_correlation_s)
        self._uav_floor: tuple | None = None
        """(process time, covariance) of the last fused UAV cross fix: see :meth:`_uav_floor_cov`."""
        self._coasted_to_s: float | None = None  # process time up to which an IMU gap was coasted
        self._gap_coasted = False  # this batch's IMU gap was coasted on the process clock already
        self._after_blind = False  # blind (no IMU) for seconds: heading and position in doubt
        self._photo_headings = PhotoHeadingMemory(REF_HEADING_REPEAT_S)
        self.last_fix_s: float | None = None  # process time of the last fused fix
        self.last_scene_fix_s: float | None = None
        self.last_uav_fix_s: float | None = None  # process time of the last fused UAV fix
        self._rejected: deque = deque(maxlen=3)
        self._init_candidates: deque = deque(maxlen=INIT_CANDIDATES)  # (now_s, fix, heading, key)
        self.confirmed = False
        """False while the EKF runs on fixes of one survey photo only (published as DEGRADED)."""
        self._init_keys: set = set()
        self._starts = 0  # initialisations so far (a fix made before one is not brought past it)
        self._still = StillWindow(STILL_SPEED_MPS)  # the odometer's speeds since it last said "standing"
        self._still_fixes: list = []  # standing fixes of the start's photo: (now_s, pos, cov, heading, ranges)
        self.events: list[str] = []
        self._logged: set[str] = set()

    # --- helpers -------------------------------------------------------------------------------
    def _once(self, key: str, text: str, level=logging.WARNING) -> None:
        self.counts[key] += 1
        log_once(log, self._logged, key, level, "%s (logged once; counted)", text)

    def _event(self, text: str, level: int = logging.WARNING) -> None:
        """Kept in ``events``; logged at ``level`` (INFO for normal events, WARNING for faults)."""
        log.log(level, text)
        self.events.append(text)
        del self.events[:-200]

    def _heading_from_course(self, vel_ne_mps, sigma_vel_mps: float) -> tuple[float, float]:
        """(heading, sigma), rad, of the camera from the vehicle's course over ground: the velocity's
        direction plus the camera's mount yaw; its sigma from the velocity's sigma against the speed,
        plus 3 deg, at most 45 deg."""
        speed = math.hypot(*vel_ne_mps)
        yaw = math.atan2(vel_ne_mps[1], vel_ne_mps[0]) + math.radians(self.cfg.camera.mount_yaw_deg)
        return yaw, min(math.atan2(sigma_vel_mps, speed) + math.radians(3.0), math.radians(45.0))

    def ensure_origin(self, lat_deg: float, lon_deg: float) -> GeodeticOrigin:
        if self.origin is None:
            self.origin = GeodeticOrigin(lat_deg, lon_deg, self.cfg.vehicle.ground_alt_amsl_m or 0.0)
            log.info("EKF origin at the first fix: %.7f, %.7f", lat_deg, lon_deg)
        return self.origin

    @property
    def initialised(self) -> bool:
        return self.ekf.initialised

    @property
    def roll_rad(self) -> float:
        """The camera head's roll from the tilt calibration (:class:`ground.imu_chain.ImuChain`)."""
        return self.imu.roll_rad

    @property
    def pitch_rad(self) -> float:
        return self.imu.pitch_rad

    @property
    def last_imu_rx_s(self) -> float | None:
        """Process time of the last IMU batch."""
        return self.imu.last_rx_s

    # --- IMU -----------------------------------------------------------------------------------
    def add_frame_time(self, t_cam_s: float, now_s: float) -> None:
        if self.clock.observe(t_cam_s, now_s):
            self._restart_chain("camera clock jump")

    def _restart_chain(self, why: str) -> None:
        self.imu.restart(why)
        self.t_state_cam_s = None

    def add_imu(self, samples, now_s: float, new_batch: bool = True) -> None:
        """Feed the IMU samples that came with a frame (camera time, FRD); a frame's samples may
        come in several calls, the first with ``new_batch``.

        An outage is measured in process time (``now_s``), not in the camera's timestamps: a
        reconnected RealSense restarts its clock, and the stretch without IMU must still be coasted
        (and its sigma grown) exactly once."""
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
        self._since_nhc += dt
        if self._since_nhc >= 1.0 / self.cfg.ekf.no_sideslip_rate_hz:
            self._since_nhc = 0.0
            # linearised around a heading that may be off by anything (after a blind interval), the
            # constraint would rotate the velocity onto the wrong axis: wait for a heading first
            if self.ekf.sigma_yaw_rad <= COURSE_RESET_SIGMA_YAW_RAD:
                self.ekf.update_no_sideslip(self.cfg.ekf.no_sideslip_sigma_mps,
                                            math.radians(self.cfg.camera.mount_yaw_deg))
            else:
                self.counts["no_sideslip_skipped_no_heading"] += 1

    def _coast(self, gap_s: float, blind_s: float | None = None) -> None:
        """No IMU for ``gap_s`` (camera unplugged, USB reset): constant velocity and heading (the
        bias-compensated input is zero), and the position / velocity sigmas grown by what the
        vehicle could have done meanwhile (``blind_speed_mps``). ``blind_s``: the whole outage so
        far (it may be coasted in several pieces), which decides whether the filter restarts."""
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
        if blind_s >= BLIND_RESTART_S and self.ekf.initialised and not self._after_blind:
            # blind for seconds (camera and its IMU unplugged): the vehicle may have turned or stopped;
            # the state is a guess, so the next scene fix restarts it provisionally and only an
            # independent second fix (or the UAV) makes it healthy again
            self.confirmed = False
            self._after_blind = True
            self._init_keys = set()
            self._event(f"blind for {blind_s:.1f} s: the filter is provisional until an independent fix confirms it")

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
            blind = now_s - self.last_imu_rx_s if self.last_imu_rx_s is not None else gap
            self._coast(gap, blind_s=blind)
            self.t_state_cam_s = target
            self.imu.last_gyro_t_s = target
            self._coasted_to_s = now_s

    # --- fixes ---------------------------------------------------------------------------------
    def _initialise(self, pos_ne, sigma_pos_m: float, yaw_rad: float, sigma_yaw_rad: float, now_s: float,
                    why: str, vel_ne=(0.0, 0.0), sigma_vel_mps: float | None = None, confirmed: bool = True,
                    keys=()) -> None:
        e = self.cfg.ekf
        self.ekf.initialise(pos_ne, yaw_rad, max(sigma_pos_m, 0.1), max(sigma_yaw_rad, math.radians(0.5)), vel_ne,
                            sigma_vel_mps or e.init_sigma_vel_mps, e.init_sigma_accel_bias_mps2,
                            e.init_sigma_gyro_bias_rad_s)
        self.t_state_cam_s = self.imu.last_gyro_t_s
        self.last_fix_s = now_s
        self._walk_t_s = now_s
        self._rejected.clear()
        self._starts += 1
        self.confirmed = confirmed
        self._after_blind = False  # a fresh start: what it stands on is after the blind interval
        self._init_keys = set(keys)
        for k in self._init_keys:  # the start used these photos' headings
            self._photo_headings.remember(k, now_s)
        self._event(f"EKF initialised from {why}: N {pos_ne[0]:.1f} E {pos_ne[1]:.1f} m, heading "
                    f"{math.degrees(yaw_rad) % 360:.1f} deg (sigma {math.degrees(sigma_yaw_rad):.1f})"
                    + ("" if confirmed else "; provisional (one survey photo): DEGRADED until an independent fix "
                                            "agrees"), logging.INFO)

    def motion_snapshot(self):
        """Where the state is now (a frame's time, its IMU fused): for :meth:`bring_forward`."""
        if not self.ekf.initialised:
            return None
        return (self._starts, np.array(self.ekf.position_ne_m, float), float(self.ekf.yaw_rad),
                np.array(self.ekf.P[0:2, 0:2], float))

    def bring_forward(self, fix, snapshot):
        """A scene fix made on an older frame (real time: the scene stages run beside the IMU) moved
        to the state's time by the INS's displacement and heading change since ``snapshot``, its
        covariance grown by what the position covariance grew meanwhile. Unchanged when the filter
        was not running then or restarted since (nothing links the two times)."""
        if snapshot is None or not self.ekf.initialised or snapshot[0] != self._starts:
            self.counts["scene_fix_not_brought_forward"] += 1
            return fix
        from dataclasses import replace

        _, pos0, yaw0, P0 = snapshot
        d = np.array(self.ekf.position_ne_m, float) - pos0
        growth = np.diag(np.maximum(np.diag(np.array(self.ekf.P[0:2, 0:2], float) - P0), 0.0))
        heading = None if fix.heading_rad is None else \
            float(fix.heading_rad + math.remainder(self.ekf.yaw_rad - yaw0, 2 * math.pi))
        self.counts["scene_fix_brought_forward"] += 1
        landmark = getattr(fix, "landmark", None)
        if landmark is not None:
            # L = p_then + R(yaw_then) m = p_now - d + R(yaw_now) R(-dyaw) m: the landmark moves with
            # the displacement, the offset turns back by the heading change
            L, m, c0 = landmark
            dpsi = math.remainder(self.ekf.yaw_rad - yaw0, 2 * math.pi)
            cd, sd = math.cos(dpsi), math.sin(dpsi)
            m2 = np.array([cd * m[0] + sd * m[1], -sd * m[0] + cd * m[1]])
            landmark = (np.asarray(L, float) + d, m2, np.asarray(c0, float) + growth)
        return replace(fix, pos_ne_m=np.asarray(fix.pos_ne_m, float) + d,
                       cov_ne_m2=np.asarray(fix.cov_ne_m2, float) + growth, heading_rad=heading, landmark=landmark)

    def _walk_sigma_m(self, now_s: float) -> float:
        """Without IMU: how far the vehicle may have gone since the sigma last grew."""
        if self.has_imu or self._walk_t_s is None:
            return 0.0
        return self.cfg.ekf.blind_speed_mps * max(now_s - self._walk_t_s, 0.0)

    def _position_update(self, pos_ne, cov, now_s: float, kind: str, heading=None, key=None, landmark=None) -> bool:
        """``landmark``: (L, m, cov) of an Eq. 8 fix made with the EKF's heading, fused as a landmark
        measurement (:meth:`shared.estimation.ins_ekf.PlanarInsEkf.update_landmark`) instead of ``pos_ne``."""
        if self.ekf.initialised and not self.has_imu:
            self.ekf.inflate_position(self._walk_sigma_m(now_s))
            self._walk_t_s = now_s
        if landmark is not None:
            res = self.ekf.update_landmark(*landmark)
        else:
            res = self.ekf.update_position(pos_ne, cov)
        if res.accepted:
            self._rejected.clear()
            self.last_fix_s = now_s
            self.counts[f"{kind}_accepted"] += 1
            if kind == "uav":
                self.last_uav_fix_s = now_s
            if heading is not None:
                h = self.ekf.update_heading(*heading)
                self.counts["heading_accepted" if h.accepted else "heading_rejected"] += 1
            return True
        self.counts[f"{kind}_rejected"] += 1
        log.info("%s fix refused by the gate: %s", kind, res.reason)
        self._rejected.append((now_s, np.asarray(pos_ne, float), np.asarray(cov, float), heading, kind, key))
        self._maybe_relocalise(now_s)
        return False

    def _maybe_relocalise(self, now_s: float) -> None:
        """Three refused fixes within 20 s that agree with each other (within 3 sigma + motion):
        the filter, not the fixes, is wrong -> restart at the latest one."""
        if len(self._rejected) < self._rejected.maxlen:
            return
        t0, p0, _, _, _, _ = self._rejected[0]
        t1, p1, c1, hdg, kind, _ = self._rejected[-1]
        if t1 - t0 > 20.0:
            return
        spread = max(float(np.linalg.norm(p - p1)) for _, p, _, _, _, _ in self._rejected)
        if spread > 3.0 * math.sqrt(np.trace(c1)) + 3.0 * (t1 - t0):
            return
        yaw, s_yaw = (hdg if hdg is not None else (self.ekf.yaw_rad, max(self.ekf.sigma_yaw_rad, math.radians(10))))
        keys = {r[5] for r in self._rejected}
        # three fixes of one photo are one observation: the restart is provisional unless they are independent
        confirmed = kind == "uav" or (None not in keys and len(keys) >= 2)
        self.reset_counter += 1
        self.counts["relocalisations"] += 1
        self._initialise(p1, math.sqrt(max(c1[0, 0], c1[1, 1])), yaw, s_yaw, now_s,
                         f"relocalisation on {len(self._rejected)} consistent refused {kind} fixes "
                         f"(reset_counter {self.reset_counter})", self.ekf.velocity_ne_mps, 1.0, confirmed,
                         keys - {None})

    def _agree(self, pos_a, cov_a, hdg_a, pos_b, cov_b, hdg_b, dt_s: float) -> tuple[bool, float, float]:
        """Two position (+ heading) observations within 3 sigma (+ the motion possible in ``dt_s``)."""
        sep = float(np.linalg.norm(np.asarray(pos_a) - np.asarray(pos_b)))
        tol = 3.0 * math.sqrt(np.trace(cov_a) + np.trace(cov_b)) + self.cfg.ekf.max_speed_mps * abs(dt_s)
        dh = 0.0
        ok = sep <= tol
        if hdg_a is not None and hdg_b is not None:
            dh = abs(math.remainder(hdg_a[0] - hdg_b[0], 2 * math.pi))
            ok = ok and dh <= 3.0 * math.hypot(hdg_a[1], hdg_b[1])
        return ok, sep, dh

    def add_scene_fix(self, fix, now_s: float) -> bool:
        """A :class:`ground.scene_fix.SceneFix` (at the EKF state's time: its frame's IMU came first)."""
        heading = None if fix.heading_rad is None else (fix.heading_rad, fix.sigma_heading_rad)
        key = fix_key(fix)
        if not self.ekf.initialised:
            return self._try_start(fix, heading, key, now_s)
        if not self.confirmed:
            if key not in self._init_keys:
                return self._check_provisional(fix, heading, key, now_s)
            # the start's own photo again: the same error again (fused, N such fixes would shrink the
            # covariance around a position biased by a wrong heading): counted, not fused, unless
            # the vehicle stands and they keep agreeing (the standing confirmation)
            if self._standing_confirm(fix, heading, now_s):
                return True
            self.counts["provisional_same_photo"] += 1
            return False
        if heading is not None and fix.method != "resection" and self._photo_heading_repeat(key, now_s):
            heading = None
        ok = self._position_update(fix.pos_ne_m, fix.cov_ne_m2, now_s, "scene", heading, key,
                                   getattr(fix, "landmark", None))
        if ok:
            self.last_scene_fix_s = now_s
        return ok

    def standing(self, now_s: float) -> bool:
        """The depth odometer has said "standing" for its last readings and the IMU is live."""
        return self._still.still() and self.imu_live(now_s) and not self._after_blind

    def _standing_confirm(self, fix, heading, now_s: float) -> bool:
        """See the module notes: True when this fix completed the standing confirmation."""
        if not self.standing(now_s) or heading is None:
            self._still_fixes.clear()
            return False
        e = self.ekf
        ranges = tuple(fix.ranges_m) if fix.ranges_m else ()
        entry = (now_s, np.asarray(fix.pos_ne_m, float), np.asarray(fix.cov_ne_m2, float), heading, ranges,
                 float(e.yaw_rad))
        dh = abs(math.remainder(heading[0] - e.yaw_rad, 2 * math.pi))
        if dh > 3.0 * math.hypot(heading[1], e.sigma_yaw_rad):
            self.counts["still_confirm_heading_disagrees"] += 1
            self._still_fixes.clear()
            return False
        self._still_fixes = [f for f in self._still_fixes if f[0] >= self._still.since_s] + [entry]
        fixes = list(self._still_fixes)
        if len(fixes) < STILL_CONFIRM_FIXES or fixes[-1][0] - fixes[0][0] < STILL_CONFIRM_S:
            return False
        yaws = np.unwrap([f[5] for f in fixes])
        if float(np.ptp(yaws)) < STILL_CONFIRM_PAN_RAD:
            self.counts["still_confirm_one_view"] += 1
            return False
        for f in fixes[1:]:
            d_photo = math.remainder(f[3][0] - fixes[0][3][0], 2 * math.pi)
            d_gyro = math.remainder(f[5] - fixes[0][5], 2 * math.pi)
            if abs(d_photo - d_gyro) > STILL_CONFIRM_TRACK_RAD:
                self.counts["still_confirm_not_tracking"] += 1
                self._still_fixes = [fixes[-1]]
                return False
        mean = np.mean([f[1] for f in fixes], axis=0)
        for _, p, c, _, _, _ in fixes:
            d = p - mean
            if float(d @ np.linalg.solve(c, d)) > 9.0 * 2:  # chi-square 2 dof, ~3 sigma
                self.counts["still_confirm_spread"] += 1
                self._still_fixes = [fixes[-1]]
                return False
        lens = {len(f[4]) for f in fixes}
        if len(lens) == 1 and lens != {0}:  # the same signs ranged every time: their depth must agree
            z = np.array([f[4] for f in fixes], float)
            sig = np.maximum(self.cfg.scene.depth_sigma_at_1m_m * z.mean(axis=0) ** 2, 0.05)
            if np.any(np.abs(z - z.mean(axis=0)) > 3.0 * sig):
                self.counts["still_confirm_ranges"] += 1
                self._still_fixes = [fixes[-1]]
                return False
        cov = fixes[-1][2]
        if not self._position_update(mean, cov, now_s, "scene"):
            self._still_fixes.clear()
            return False
        self.confirmed = True
        self.counts["confirmed_starts"] += 1
        self.counts["confirmed_standing"] += 1
        self.last_scene_fix_s = now_s
        self._still_fixes = []
        self._event(f"provisional start confirmed standing: {len(fixes)} agreeing fixes of one photo over "
                    f"{fixes[-1][0] - fixes[0][0]:.1f} s, consistent ranges, headings following the gyro over "
                    f"{math.degrees(float(np.ptp(yaws))):.0f} deg of camera rotation", logging.INFO)
        return True

    def _try_start(self, fix, heading, key, now_s: float) -> bool:
        """One recognition is not trusted to start the filter: a second, agreeing one confirms it. An
        agreeing pair from two photos / scenes starts it confirmed; a pair from one photo, provisional."""
        if heading is None and not self.has_imu:
            heading = (0.0, math.pi)  # nothing rotates an IMU: the heading may stay unknown
        if heading is None:
            self._once("init_no_heading", "scene fix without a heading: waiting for one (resection, reference "
                                          "photo or the UAV's course) to start the EKF", logging.INFO)
            return False
        while self._init_candidates and now_s - self._init_candidates[0][0] > INIT_CONFIRM_S:
            self._init_candidates.popleft()
        agreeing, disagree = [], None
        for t0, f0, h0, k0 in self._init_candidates:
            ok, sep, dh = self._agree(fix.pos_ne_m, fix.cov_ne_m2, heading, f0.pos_ne_m, f0.cov_ne_m2, h0, now_s - t0)
            if ok:
                agreeing.append(k0)
            elif disagree is None:
                disagree = (sep, dh)
        self._init_candidates.append((now_s, fix, heading, key))
        if not agreeing:
            if disagree is not None:
                self.counts["init_disagree"] += 1
                log.info("scene fixes disagree (%.1f m, %.0f deg apart): not starting the EKF on them", disagree[0],
                         math.degrees(disagree[1]))
            else:
                self._once("init_wait_confirm", "first scene fix: waiting for a second, agreeing one to start the EKF",
                           logging.INFO)
            return False
        independent = [k for k in agreeing if k != key]
        self._init_candidates.clear()
        sigma = math.sqrt(max(np.linalg.eigvalsh(fix.cov_ne_m2)))
        if independent:
            self._initialise(fix.pos_ne_m, sigma, heading[0], heading[1], now_s,
                             f"scene {fix.scene_id} ({fix.method}), confirmed by an independent fix "
                             f"({independent[0][0]}, photo {independent[0][1]})", keys={key, independent[0]})
        else:
            self.counts["provisional_starts"] += 1
            self._initialise(fix.pos_ne_m, sigma, heading[0], heading[1], now_s,
                             f"scene {fix.scene_id} ({fix.method}), two fixes of one photo ({key[1]})",
                             confirmed=False, keys={key})
        self.last_scene_fix_s = now_s
        return True

    def _check_provisional(self, fix, heading, key, now_s: float) -> bool:
        """An independent scene fix against a provisional start: agreeing (position and heading with
        the state) confirms it and is fused; disagreeing restarts the filter on it, still provisional."""
        e = self.ekf
        if self._after_blind and heading is not None:
            self._after_blind = False
            self.counts["provisional_restarts"] += 1
            self.reset_counter += 1
            self._initialise(fix.pos_ne_m, math.sqrt(max(np.linalg.eigvalsh(fix.cov_ne_m2))), heading[0], heading[1],
                             now_s, f"scene {fix.scene_id} ({fix.method}): first fix after a blind interval "
                                    f"(reset_counter {self.reset_counter})", confirmed=False, keys={key})
            self.last_scene_fix_s = now_s
            return True
        if heading is None:  # made with the EKF's own heading: it cannot vouch for it
            ok = self._position_update(fix.pos_ne_m, fix.cov_ne_m2, now_s, "scene", None, key)
            if ok:
                self.last_scene_fix_s = now_s
            return ok
        state_hdg = (e.yaw_rad, e.sigma_yaw_rad)
        ok, sep, dh = self._agree(fix.pos_ne_m, fix.cov_ne_m2, heading, e.position_ne_m, e.P[0:2, 0:2], state_hdg,
                                  0.0)
        if ok and self._position_update(fix.pos_ne_m, fix.cov_ne_m2, now_s, "scene", heading, key):
            self.confirmed = True
            self.counts["confirmed_starts"] += 1
            self.last_scene_fix_s = now_s
            self._event(f"provisional start confirmed by an independent fix (scene {key[0]}, photo {key[1]})",
                        logging.INFO)
            return True
        self.counts["provisional_restarts"] += 1
        self.reset_counter += 1
        self._initialise(fix.pos_ne_m, math.sqrt(max(np.linalg.eigvalsh(fix.cov_ne_m2))), heading[0], heading[1],
                         now_s, f"scene {fix.scene_id} ({fix.method}): an independent fix disagreed with the "
                                f"provisional start by {sep:.1f} m / {math.degrees(dh):.0f} deg (reset_counter "
                                f"{self.reset_counter})", confirmed=False, keys={key} | self._init_keys)
        # both photos are now "seen": only a third, agreeing view confirms
        self.last_scene_fix_s = now_s
        return True

    def add_forward_speed(self, speed_mps: float, sigma_mps: float, now_s: float | None = None) -> bool:
        """The depth odometer's speed along the boresight, at the frame's time (= the state's);
        ``now_s``: the frame's arrival (process time; default the last IMU batch's)."""
        if now_s is None:
            now_s = self.last_imu_rx_s
        if not self._still.observe(speed_mps, sigma_mps, now_s):
            self._still_fixes.clear()
        if not self.ekf.initialised:
            return False
        zupt_sigma = self.cfg.ekf.zupt_sigma_mps
        if zupt_sigma > 0.0 and now_s is not None and self.standing(now_s):
            # standing: v = 0 (on either axis, whatever the heading) instead of the odometer's speed,
            # which reads false motion while the head pans
            r = self.ekf.update_zero_velocity(zupt_sigma)
            self.counts["zupt_accepted" if r.accepted else "zupt_rejected"] += 1
            return r.accepted
        if self.ekf.sigma_yaw_rad > COURSE_RESET_SIGMA_YAW_RAD:  # along which axis? (see the constraint)
            self.counts["speed_skipped_no_heading"] += 1
            return False
        # consecutive speeds share their error (see EkfConfig.odometry_correlation_s)
        k = self._speed_stream.variance_factor(now_s) if now_s is not None else 1.0
        r = self.ekf.update_forward_speed(speed_mps, sigma_mps * math.sqrt(k))
        self.counts["speed_accepted" if r.accepted else "speed_rejected"] += 1
        return r.accepted

    def _photo_heading_repeat(self, key, now_s: float | None) -> bool:
        """True when ``key``'s photo already gave a heading within ``REF_HEADING_REPEAT_S`` (its
        error is shared: not a new observation); else remembers this one."""
        if self._photo_headings.repeat(key, now_s):
            self.counts["ref_heading_same_photo"] += 1
            return True
        return False

    def add_heading(self, heading_rad: float, sigma_rad: float, key=None, now_s: float | None = None) -> None:
        """A heading from a reference photo (``key``: its scene and photo) without a position."""
        # not while provisional: a reference heading of unknown photo could be the doubted one again
        if self.ekf.initialised and self.confirmed and sigma_rad < 3.0 * self.ekf.sigma_yaw_rad:
            if self._photo_heading_repeat(key, now_s):
                return
            r = self.ekf.update_heading(heading_rad, sigma_rad)
            self.counts["ref_heading_accepted" if r.accepted else "ref_heading_rejected"] += 1

    def add_uav_fix(self, fix: UavFix, now_s: float) -> bool:
        """A cross fix from the UAV, brought to the EKF state's time with the estimated velocity."""
        p = self.cfg.partner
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
            if v is None or math.hypot(*v) < 1.5:
                self._once("init_uav_still", "UAV fix while the vehicle stands: no heading yet, not starting the EKF",
                           logging.INFO)
                return False
            speed = math.hypot(*v)
            s_v = fix.vel_acc_mps / math.sqrt(2.0) if fix.vel_acc_mps else 1.0
            yaw, s_yaw = self._heading_from_course(v, s_v)
            self._initialise(pos, sigma, yaw, s_yaw, now_s, "the UAV's cross fix and course", v, s_v)
            self.last_uav_fix_s = now_s
            self._uav_floor = (now_s, cov)
            return True
        self.coast_to(now_s)
        lag = 0.0
        if self.t_state_cam_s is not None:
            lag = now_s - self.clock.to_process(self.t_state_cam_s)
        if not 0.0 <= lag <= self.cfg.camera.stall_timeout_s:
            lag = 0.0
        v_est = self.ekf.velocity_ne_mps
        pos_at_state = pos - v_est * lag
        cov = cov + np.eye(2) * (0.5 * lag) ** 2
        fix_cov_ne_m2 = cov  # one fix as the UAV claims it, before the correlation factor
        # consecutive cross fixes share their error (see PartnerConfig.uav_fix_correlation_s)
        cov = cov * self._uav_stream.variance_factor(now_s)
        ok = self._position_update(pos_at_state, cov, now_s, "uav")
        if ok:
            self._uav_floor = (now_s, fix_cov_ne_m2)
        if ok and p.fuse_uav_velocity and fix.vel_ne_mps is not None and fix.vel_acc_mps is not None:
            sv = max(fix.vel_acc_mps / math.sqrt(2.0), 0.2)  # vel_acc is a horizontal DRMS: per axis
            speed = math.hypot(*fix.vel_ne_mps)
            # the gyro is what carries the heading between fixes: while it is silent the course says
            # nothing about where the camera will point when it comes back
            imu_live = self.imu_gap_s(now_s) <= self.cfg.ekf.max_imu_gap_s
            if imu_live and speed >= MIN_CONFIRM_SPEED_MPS and self.ekf.sigma_yaw_rad > COURSE_RESET_SIGMA_YAW_RAD:
                yaw, s_yaw = self._heading_from_course(fix.vel_ne_mps, sv)
                self.ekf.reset_heading(yaw, s_yaw)
                self.counts["heading_from_course"] += 1
                self._event(f"heading lost (sigma > {math.degrees(COURSE_RESET_SIGMA_YAW_RAD):.0f} deg): taken from "
                            f"the UAV-measured course, {math.degrees(yaw) % 360:.1f} deg (sigma "
                            f"{math.degrees(s_yaw):.1f})")
            # consecutive velocities share their error too (PartnerConfig.uav_velocity_correlation_s)
            k = self._uav_vel_stream.variance_factor(now_s)
            r = self.ekf.update_velocity(fix.vel_ne_mps, np.eye(2) * sv ** 2 * k)
            self.counts["uav_velocity_accepted" if r.accepted else "uav_velocity_rejected"] += 1
            if r.accepted and not self.confirmed and speed >= MIN_CONFIRM_SPEED_MPS:
                if not imu_live or self.ekf.sigma_yaw_rad > MAX_SIGMA_YAW_RAD:
                    # position and velocity agree, but the heading is not known yet: stay provisional
                    self.counts["uav_confirm_wait_heading"] += 1
                else:
                    self.confirmed = True
                    self._after_blind = False
                    self.counts["confirmed_starts"] += 1
                    self._event("provisional start confirmed by the UAV's fix and velocity", logging.INFO)
        return ok

    # --- outputs -------------------------------------------------------------------------------
    def imu_gap_s(self, now_s: float) -> float:
        """How late the IMU is: time since the last batch beyond the usual batch spacing."""
        return self.imu.gap_s(now_s)

    def imu_live(self, now_s: float | None) -> bool:
        """The IMU's samples are current (not late by more than ``max_imu_gap_s``)."""
        return now_s is None or self.imu_gap_s(now_s) <= self.cfg.ekf.max_imu_gap_s

    def rates_frd_rad_s(self, now_s: float | None = None) -> tuple | None:
        """The last gyro sample (FRD, rad/s), None while the IMU is silent (a stale one is a lie)."""
        return tuple(float(r) for r in self.imu.gyro_frd_rad_s) if self.imu_live(now_s) else None

    def accel_ned_mps2(self, now_s: float | None = None) -> np.ndarray | None:
        """Horizontal kinematic acceleration (NED, down = 0) from the last levelled IMU sample;
        None while the IMU is silent (``now_s`` given) or the heading that rotates it into NED is
        unknown: the UAV integrates this between looks (Eq. 17-18), and a stale or misrotated one
        drags its estimate of us off."""
        if not self.imu_live(now_s):
            return None
        if not self.ekf.initialised:
            return np.zeros(3)
        if self.ekf.sigma_yaw_rad > COURSE_RESET_SIGMA_YAW_RAD:  # rotated into NED by a heading we do not know
            return None
        x = self.ekf.x
        f = self.imu.accel_level_mps2 - x[5:7]
        c, s = math.cos(x[4]), math.sin(x[4])
        return np.array([c * f[0] - s * f[1], s * f[0] + c * f[1], 0.0])

    def _uav_floor_cov(self, cov2: np.ndarray) -> np.ndarray:
        """While the UAV's cross fixes are what positions us (no scene fix fused within their
        correlation time before the last one), what we claim is never better than one cross fix:
        they all carry the UAV's own position error, its gimbal's and its height's, which no number
        of them averages away within that time. Per axis: the larger of the two variances."""
        if self._uav_floor is None:
            return cov2
        t_uav, c = self._uav_floor
        tau = self.cfg.partner.uav_fix_correlation_s
        if self.last_scene_fix_s is not None and self.last_scene_fix_s >= t_uav - tau:
            return cov2
        return floor_cov_per_axis(cov2, c)

    def estimate(self, now_s: float, t_unix_s: float) -> PositionEstimate | None:
        """The position to publish at process time ``now_s`` (extrapolated from the EKF state with
        its velocity), with honest accuracies and health; None before the first fix."""
        if not self.ekf.initialised or self.origin is None:
            return None
        e = self.cfg.ekf
        t_state = self.clock.to_process(self.t_state_cam_s) if self.t_state_cam_s is not None else now_s
        dt = min(max(now_s - t_state, 0.0), 3.0)
        x = self.ekf.x
        P = self.ekf.P
        pos, cov2 = carry_position(x[0:2], P[0:2, 0:2], x[2:4], P[2:4, 2:4], dt)
        gap = self.imu_gap_s(now_s)
        if not self.has_imu:
            cov2 = cov2 + np.eye(2) * self._walk_sigma_m(now_s) ** 2
        elif gap > e.max_imu_gap_s:
            blind = e.blind_speed_mps * min(gap, 3600.0)
            cov2 = cov2 + np.eye(2) * blind ** 2
        cov2 = self._uav_floor_cov(cov2)
        if not self.confirmed:
            cov2 = cov2 + np.eye(2) * UNCONFIRMED_SIGMA_M ** 2
        hacc = horizontal_accuracy_m(cov2)
        fix_age = math.inf if self.last_fix_s is None else now_s - self.last_fix_s
        trusted = gap <= e.max_imu_gap_s and self.ekf.sigma_yaw_rad <= MAX_SIGMA_YAW_RAD and self.confirmed
        health = self._health_policy.classify(hacc, fix_age, trusted)
        alt = self.cfg.vehicle.ground_alt_amsl_m
        down = 0.0 if alt is None else self.origin.alt_m - alt
        lat, lon, _ = geodetic_from_ned(np.array([pos[0], pos[1], down]), self.origin)
        cov = np.zeros((3, 3))
        cov[:2, :2] = cov2
        cov[2, 2] = 0.5 ** 2
        v = x[2:4]
        cov_v = np.diag([P[2, 2], P[3, 3], 0.1 ** 2])
        # a velocity we do not know (just started, long blind stretch) is not sent: GPS_INPUT sets its
        # ignore flags instead of asserting one (zeros would say "stationary")
        vel_known = math.sqrt(max(P[2, 2], P[3, 3])) <= MAX_SIGMA_VEL_MPS
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(cov)) and np.all(np.isfinite(v))):
            self._once("nonfinite_state", "EKF state not finite: nothing published", logging.ERROR)
            return None
        return PositionEstimate(t_unix_s=t_unix_s, t_boot_us=int(round(now_s * 1e6)), lat_deg=float(lat),
                                lon_deg=float(lon), alt_amsl_m=alt, pos_ned_m=(float(pos[0]), float(pos[1]), down),
                                cov_pos_ned_m2=cov,
                                vel_ned_mps=(float(v[0]), float(v[1]), 0.0) if vel_known else None,
                                cov_vel_ned_m2ps2=cov_v if vel_known else None, roll_rad=self.roll_rad,
                                pitch_rad=self.pitch_rad,
                                yaw_rad=self.ekf.yaw_rad if self.ekf.sigma_yaw_rad <= MAX_SIGMA_YAW_RAD else None,
                                sigma_yaw_rad=min(self.ekf.sigma_yaw_rad, math.pi),
                                health=health)
