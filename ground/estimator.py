"""The ground unit's state estimate: the INS EKF (:class:`shared.estimation.ground_ins.GroundInsEkf`, the
paper's Fig. 13) driven by the D435i's IMU, corrected by scene fixes and by the UAV's cross fixes,
and the honest estimate the outputs send.

The parts, each one job, composed by :class:`GroundEstimator` (whose methods are what
:class:`ground.app.GroundApp` calls):

- :mod:`ground.imu_chain` (the IMU samples' timing and levelling) and :mod:`ground.ins_driver`
  (predictions, the no-sideslip constraint, coasting over gaps);
- :mod:`ground.fusion` (starts and position updates, what the start stands on) with
  :mod:`ground.relocaliser` (a run of refused, agreeing fixes restarts the filter);
- :mod:`ground.start_policy` (start, provisional check, standing confirmation) on the bookkeeping of
  :mod:`ground.evidence`; :mod:`ground.speed_fusion` (odometer speed or ZUPT);
  :mod:`ground.uav_fusion` (the UAV's cross fixes and their floor); :mod:`ground.late_fix` (a fix of
  an older frame brought to the state's time);
- :mod:`ground.reported` (the estimate, accuracies and health the outputs send);
  :mod:`ground.journal` (the counts and events of them all).

The rules they implement, together:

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
  scene from the same photo while the depth odometer says it stands (``ground.evidence.STILL_SPEED_MPS``) is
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
- The same photo's heading is fused at most once in ``ground.evidence.REF_HEADING_REPEAT_S``: consecutive frames
  matched to it share its error, and fusing each would shrink the heading sigma around it.
- The same photo's position from the same place (within ``ground.evidence.SAME_PLACE_M`` of where
  its previous fix was used: standing, the head panning, a crawl) is a repeat of the same error: it
  brings the position's variance back to that fix's own at most, never below, and when the state
  already knows as much it is only checked against the gate (the fix stays fresh, nothing is fused).
  Fused as new, a rover standing 10 s in front of one sign after its start (50 fixes) claimed
  0.4-0.5 m while 1.2-1.4 m off (the ArduRover-flown runs).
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

from ground.evidence import fix_key
from ground.fusion import FixFusion, Trust
from ground.imu_chain import CameraClock, ImuChain
from ground.ins_driver import InsDriver
from ground.journal import Journal
from ground.late_fix import bring_forward, bring_heading_forward, motion_snapshot
from ground.reported import ReportedEstimate
from ground.speed_fusion import SpeedFusion
from ground.start_policy import StandingConfirmation, StartPolicy
from ground.uav_fusion import UavFix, UavFusion
from shared.estimation.ground_ins import GroundInsEkf
from shared.estimation.ins_ekf import InsNoise
from shared.geometry.geodesy import GeodeticOrigin
from shared.mavlink.autopilot_feed import PositionEstimate

__all__ = ["CameraClock", "GroundEstimator", "UavFix"]

log = logging.getLogger(__name__)


def _part(part: str, name: str, doc: str) -> property:
    """A read-only attribute of the estimator that is ``name`` of its part ``part``."""
    return property(lambda self: getattr(getattr(self, part), name), doc=doc)


class GroundEstimator:
    """The EKF and the parts around it, composed (``cfg``: :class:`ground.config.GroundConfig`):

    - ``imu`` (:class:`ground.imu_chain.ImuChain`) and ``ins`` (:class:`ground.ins_driver.InsDriver`):
      the IMU's samples, the predictions, coasting;
    - ``fusion`` (:class:`ground.fusion.FixFusion`, with its relocaliser): starts and position updates;
      ``trust`` (:class:`ground.fusion.Trust`): what the running start stands on;
    - ``start`` (:class:`ground.start_policy.StartPolicy`) and ``standing_confirmation``
      (:class:`ground.start_policy.StandingConfirmation`): when scene fixes start, confirm or restart it;
    - ``speed`` (:class:`ground.speed_fusion.SpeedFusion`): the depth odometer's speed (or a ZUPT);
    - ``uav`` (:class:`ground.uav_fusion.UavFusion`): the UAV's cross fixes;
    - ``reported`` (:class:`ground.reported.ReportedEstimate`): what the outputs send;
    - ``journal`` (:class:`ground.journal.Journal`): ``counts`` and ``events`` of all of them.

    The methods below are the process's entry points (:class:`ground.app.GroundApp` calls them);
    each hands its input to the part whose job it is."""

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        self.has_imu = cfg.camera.source != "frames"
        """False for a photo folder: a position-only filter (see the module notes)."""
        e = cfg.ekf
        self.noise = InsNoise(e.accel_noise_mps2_rthz, e.gyro_noise_rad_s_rthz, e.accel_bias_rw_mps3_rthz,
                              e.gyro_bias_rw_rad_s2_rthz)
        self.ekf = GroundInsEkf(self.noise, e.gate_probability)
        v = cfg.vehicle
        self.origin: GeodeticOrigin | None = None
        if v.has_origin:
            self.origin = GeodeticOrigin(v.origin_lat_deg, v.origin_lon_deg, v.ground_alt_amsl_m or 0.0)
        self.journal = Journal(log)
        self.counts = self.journal.counts
        self.events = self.journal.events
        self.imu = ImuChain(e.tilt_calibration_s, self.counts, self.journal.once)
        """The IMU samples' timing and levelling (:mod:`ground.imu_chain`)."""
        self.trust = Trust()
        self.ins = InsDriver(cfg, self.ekf, self.imu, self.trust, self.journal)
        self.fusion = FixFusion(cfg, self.ekf, self.has_imu, self.ins, self.trust, self.journal)
        self.start = StartPolicy(self.fusion)
        self.standing_confirmation = StandingConfirmation(self.fusion, self.ins)
        self.speed = SpeedFusion(self.fusion, self.standing_confirmation, self.ins)
        self.uav = UavFusion(self.fusion, self.ins, self.ensure_origin)
        self.reported = ReportedEstimate(self.fusion, self.ins, self.uav, self.standing_confirmation.standing)

    # --- what the parts know -------------------------------------------------------------------
    def ensure_origin(self, lat_deg: float, lon_deg: float) -> GeodeticOrigin:
        if self.origin is None:
            self.origin = GeodeticOrigin(lat_deg, lon_deg, self.cfg.vehicle.ground_alt_amsl_m or 0.0)
            log.info("EKF origin at the first fix: %.7f, %.7f", lat_deg, lon_deg)
        return self.origin

    initialised = _part("ekf", "initialised", "The EKF is running (started on a fix).")
    confirmed = _part("trust", "confirmed", "False while the EKF runs on fixes of one survey photo only "
                                            "(published as DEGRADED).")
    reset_counter = _part("fusion", "reset_counter", "Restarts of a running filter (VISION_POSITION_ESTIMATE).")
    last_fix_s = _part("fusion", "last_fix_s", "Process time of the last fused fix.")
    last_scene_fix_s = _part("fusion", "last_scene_fix_s", "Process time of the last fused scene fix.")
    last_uav_fix_s = _part("fusion", "last_uav_fix_s", "Process time of the last fused UAV cross fix.")
    last_imu_rx_s = _part("imu", "last_rx_s", "Process time of the last IMU batch.")

    def imu_gap_s(self, now_s: float) -> float:
        """How late the IMU is: time since the last batch beyond the usual batch spacing."""
        return self.ins.imu_gap_s(now_s)

    # --- IMU -----------------------------------------------------------------------------------
    def add_frame_time(self, t_cam_s: float, now_s: float) -> None:
        self.ins.add_frame_time(t_cam_s, now_s)

    def add_imu(self, samples, now_s: float, new_batch: bool = True) -> None:
        """Feed the IMU samples that came with a frame (:meth:`ground.ins_driver.InsDriver.add_imu`)."""
        self.ins.add_imu(samples, now_s, new_batch)

    # --- fixes ---------------------------------------------------------------------------------
    def motion_snapshot(self):
        """Where the state is now (a frame's time, its IMU fused): for :meth:`bring_forward`."""
        return motion_snapshot(self.ekf, self.fusion.starts)

    def bring_forward(self, fix, snapshot):
        """A scene fix of an older frame brought to the state's time (:func:`ground.late_fix.bring_forward`)."""
        return bring_forward(fix, snapshot, self.ekf, self.fusion.starts, self.counts)

    def bring_heading_forward(self, heading, snapshot):
        """A reference photo's (heading, sigma) of an older frame at the state's time, or None
        (:func:`ground.late_fix.bring_heading_forward`)."""
        return bring_heading_forward(heading, snapshot, self.ekf, self.fusion.starts, self.counts)

    def add_scene_fix(self, fix, now_s: float) -> bool:
        """A :class:`ground.scene_fix.SceneFix` (at the EKF state's time: its frame's IMU came first)."""
        heading = None if fix.heading_rad is None else (fix.heading_rad, fix.sigma_heading_rad)
        key = fix_key(fix)
        if not self.ekf.initialised:
            return self.start.try_start(fix, heading, key, now_s)
        if not self.trust.confirmed:
            if key not in self.trust.init_keys:
                return self.start.check_provisional(fix, heading, key, now_s)
            # the start's own photo again: the same error again (fused, N such fixes would shrink the
            # covariance around a position biased by a wrong heading): counted, not fused, unless
            # the vehicle stands and they keep agreeing (the standing confirmation)
            if self.standing_confirmation.confirm(fix, heading, now_s):
                return True
            self.counts["provisional_same_photo"] += 1
            return False
        if heading is not None and fix.method != "resection" and self.fusion.photo_heading_repeat(key, now_s):
            heading = None
        return self.fusion.position_update(fix.pos_ne_m, fix.cov_ne_m2, now_s, "scene", heading, key,
                                           getattr(fix, "landmark", None))

    def add_forward_speed(self, speed_mps: float, sigma_mps: float, now_s: float | None = None,
                          lateral_mps: float | None = None, sigma_lateral_mps: float | None = None,
                          interval_cam_s: tuple | None = None) -> bool:
        """The depth odometer's speed along the boresight, and its sideways speed (to the right) where
        measured; ``interval_cam_s``: the camera times (t0, t1) of the two frames whose mean speed it is
        (None: the speed at the frame's time, = the state's); ``now_s``: the frame's arrival (process
        time; default the last IMU batch's)."""
        if now_s is None:
            now_s = self.last_imu_rx_s
        return self.speed.add(speed_mps, sigma_mps, now_s, lateral_mps, sigma_lateral_mps, interval_cam_s)

    def add_heading(self, heading_rad: float, sigma_rad: float, key=None, now_s: float | None = None) -> None:
        """A heading from a reference photo (``key``: its scene and photo) without a position."""
        # not while provisional: a reference heading of unknown photo could be the doubted one again
        if self.ekf.initialised and self.trust.confirmed and sigma_rad < 3.0 * self.ekf.sigma_yaw_rad:
            if self.fusion.photo_heading_repeat(key, now_s):
                return
            r = self.ekf.update_heading(heading_rad, sigma_rad)
            self.counts["ref_heading_accepted" if r.accepted else "ref_heading_rejected"] += 1

    def add_uav_fix(self, fix: UavFix, now_s: float) -> bool:
        """A cross fix from the UAV (:meth:`ground.uav_fusion.UavFusion.add`)."""
        return self.uav.add(fix, now_s)

    # --- outputs -------------------------------------------------------------------------------
    def rates_frd_rad_s(self, now_s: float | None = None) -> tuple | None:
        """The last gyro sample (FRD, rad/s), None while the IMU is silent."""
        return self.reported.rates_frd_rad_s(now_s)

    def accel_ned_mps2(self, now_s: float | None = None):
        """Horizontal kinematic acceleration (NED) for FOLLOW_TARGET, or None
        (:meth:`ground.reported.ReportedEstimate.accel_ned_mps2`)."""
        return self.reported.accel_ned_mps2(now_s)

    def estimate(self, now_s: float, t_unix_s: float) -> PositionEstimate | None:
        """The position to publish at process time ``now_s``, with honest accuracies and health; None
        before the first fix (:meth:`ground.reported.ReportedEstimate.estimate`)."""
        return self.reported.estimate(now_s, t_unix_s, self.origin)
