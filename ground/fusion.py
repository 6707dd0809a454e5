"""The ground EKF's *fuse* stage: starting the filter and fusing a position fix into it (through the
innovation gate, relocalising on a run of refused ones), with the bookkeeping of what was fused and
what the running filter stands on (:class:`Trust`). The policies that decide *when* to start, confirm
or restart (:mod:`ground.start_policy`, :mod:`ground.uav_fusion`) call it; see
:mod:`ground.estimator`'s module notes for the rules. No I/O."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from ground.evidence import REF_HEADING_REPEAT_S, PhotoHeadingMemory, PhotoPositionMemory, repeat_covariance
from ground.relocaliser import Relocaliser
from shared.estimation.ins_ekf import chi2_gate

log = logging.getLogger(__name__)

MAX_SIGMA_YAW_RAD = math.radians(10.0)
"""Above this heading sigma the heading is reported as unknown (GPS_INPUT yaw 0) and does not count
as known (the UAV's velocity confirms a start only below it)."""
COURSE_RESET_SIGMA_YAW_RAD = math.radians(30.0)
"""Heading sigma above which a moving vehicle's course (the UAV's velocity) replaces the heading
outright instead of being linearised around a heading that may be off by anything; above it the
no-sideslip and forward-speed updates, and the acceleration sent to the UAV, wait for a heading."""
ODOMETRY_LIVE_S = 1.0
"""The depth odometer counts as carrying the position while its last fused speed (or zero-velocity
update) is at most this old (s): 5 readings at 5 frames/s, 2-3 where frames are dropped."""


@dataclass
class Trust:
    """What the running filter's start stands on: ``confirmed`` (False while it runs on fixes of one
    survey photo only, published as DEGRADED), ``after_blind`` (blind for seconds: heading and
    position in doubt) and ``init_keys`` (the survey photos the start used)."""

    confirmed: bool = False
    after_blind: bool = False
    init_keys: set = field(default_factory=set)

    def blind(self, blind_s: float, journal) -> None:
        """Blind for seconds (camera and its IMU unplugged): the vehicle may have turned or stopped;
        the state is a guess, so the next scene fix restarts it provisionally and only an
        independent second fix (or the UAV) makes it healthy again."""
        self.confirmed = False
        self.after_blind = True
        self.init_keys = set()
        journal.event(f"blind for {blind_s:.1f} s: the filter is provisional until an independent fix confirms it")

    def confirm(self, journal, text: str) -> None:
        """A provisional start confirmed (``text``: by what)."""
        self.confirmed = True
        journal.counts["confirmed_starts"] += 1
        journal.event(text, logging.INFO)


class FixFusion:
    """Starts (:meth:`initialise`) and position updates (:meth:`position_update`) of ``ekf``
    (:class:`shared.estimation.ground_ins.GroundInsEkf`); ``ins``: the
    :class:`ground.ins_driver.InsDriver` whose state time a start anchors; ``cfg``:
    :class:`ground.config.GroundConfig`; ``has_imu``: False for a photo folder (between fixes the
    position sigma grows by ``blind_speed_mps``)."""

    def __init__(self, cfg, ekf, has_imu: bool, ins, trust: Trust, journal) -> None:
        self.cfg, self.ekf, self.has_imu, self.ins = cfg, ekf, has_imu, ins
        self.trust, self.journal, self.counts = trust, journal, journal.counts
        self.relocaliser = Relocaliser()
        self.photo_headings = PhotoHeadingMemory(REF_HEADING_REPEAT_S)
        self.photo_positions = PhotoPositionMemory()
        self.reset_counter = 0
        """Restarts of a running filter, for VISION_POSITION_ESTIMATE / ODOMETRY."""
        self.starts = 0  # initialisations so far (a fix made before one is not brought past it)
        self.last_fix_s: float | None = None  # process time of the last fused fix
        self.last_scene_fix_s: float | None = None
        self.last_uav_fix_s: float | None = None  # process time of the last fused UAV fix
        self._walk_t_s: float | None = None  # without IMU: process time up to which the sigma has grown
        self.last_motion_s: float | None = None
        """Process time of the last odometer speed (or zero-velocity update) the EKF took: while they keep
        coming the position's growth since the last fix is measured, not only the IMU's prediction
        (:meth:`health_fix_age_s`)."""
        self.velocity_measured = False
        """A velocity measurement (the odometer's speed, a zero-velocity update, the UAV's velocity) fused
        since the filter (re)started: before it the state's velocity is the start's prior (exactly 0),
        and published it would say the vehicle stands (``ground.reported``)."""

    def initialise(self, pos_ne, sigma_pos_m: float, yaw_rad: float, sigma_yaw_rad: float, now_s: float,
                   why: str, vel_ne=(0.0, 0.0), sigma_vel_mps: float | None = None, confirmed: bool = True,
                   keys=(), kind: str | None = None) -> None:
        """(Re)start the filter at ``pos_ne`` with heading ``yaw_rad`` (``why``: for the event);
        ``confirmed`` False: a provisional start; ``keys``: the survey photos it used; ``kind``
        ("scene", "uav"): the fix it starts on, counted as that kind's last fix (None: a
        relocalisation on refused fixes, not one)."""
        e = self.cfg.ekf
        self.ekf.initialise(pos_ne, yaw_rad, max(sigma_pos_m, 0.1), max(sigma_yaw_rad, math.radians(0.5)), vel_ne,
                            sigma_vel_mps or e.init_sigma_vel_mps, e.init_sigma_accel_bias_mps2,
                            e.init_sigma_gyro_bias_rad_s)
        self.ins.anchor_state()
        self.last_fix_s = now_s
        self.velocity_measured = sigma_vel_mps is not None  # a start with a measured velocity (the UAV's)
        if kind is not None:
            self._fused(kind, now_s)
        self._walk_t_s = now_s
        self.relocaliser.clear()
        self.starts += 1
        t = self.trust
        t.confirmed = confirmed
        t.after_blind = False  # a fresh start: what it stands on is after the blind interval
        t.init_keys = set(keys)
        self.photo_positions.clear()  # a new start: what the old state knew is gone
        for k in t.init_keys:  # the start used these photos' headings
            self.photo_headings.remember(k, now_s)
        self.journal.event(f"EKF initialised from {why}: N {pos_ne[0]:.1f} E {pos_ne[1]:.1f} m, heading "
                           f"{math.degrees(yaw_rad) % 360:.1f} deg (sigma {math.degrees(sigma_yaw_rad):.1f})"
                           + ("" if confirmed else "; provisional (one survey photo): DEGRADED until an independent "
                                                   "fix agrees"), logging.INFO)

    def restart(self, fix, heading, now_s: float, why: str, keys) -> None:
        """A running filter restarted, provisionally, on scene fix ``fix`` with ``heading`` (rad,
        sigma rad); ``why``: what happened, for the event; counted as a provisional restart."""
        self.counts["provisional_restarts"] += 1
        self.reset_counter += 1
        self.initialise(fix.pos_ne_m, math.sqrt(max(np.linalg.eigvalsh(fix.cov_ne_m2))), heading[0], heading[1],
                        now_s, f"scene {fix.scene_id} ({fix.method}){why} (reset_counter {self.reset_counter})",
                        confirmed=False, keys=keys, kind="scene")

    def _repeat_checked(self, pos_ne, cov, now_s: float) -> bool:
        """A repeated view (:class:`ground.evidence.PhotoPositionMemory`) that can add nothing: through
        the gate with its own covariance, it says the state still holds (the fix is fresh: True)
        without being fused, its heading neither (the same view's)."""
        d = np.asarray(pos_ne, dtype=float) - self.ekf.position_ne_m
        d2 = float(d @ np.linalg.solve(self.ekf.cov_position_ne_m2 + np.asarray(cov, dtype=float), d))
        if math.isfinite(d2) and d2 <= chi2_gate(self.ekf.gate_probability, 2):
            self.relocaliser.clear()
            self.last_fix_s = now_s
            self.counts["scene_same_place_checked"] += 1  # not "scene_accepted": nothing fused
            self._fused("scene", now_s)
            return True
        return False

    def _fused(self, kind: str, now_s: float) -> None:
        """``kind``'s fix fused (or started on) at ``now_s``: its last-fix time."""
        if kind == "scene":
            self.last_scene_fix_s = now_s
        elif kind == "uav":
            self.last_uav_fix_s = now_s

    def health_fix_age_s(self, now_s: float) -> float:
        """The age the fix-type rule judges (:class:`shared.process.health.FixHealthPolicy`): the last
        scene or UAV fix's; while the depth odometer is fused (its last speed or zero-velocity update at
        most :data:`ODOMETRY_LIVE_S` old) and that fix at most ``ekf.max_odometry_coast_s`` old, the
        odometer's, so that the horizontal accuracy alone ends a 3-D fix while the odometer carries it.
        Measured on the firmware-flown ArduRover (2026-12-21, four drives of 52-75 m with no scene after
        the start's stop, one alone, three with the jammed UAV): coasting on the odometer the position ended
        1.3, 1.6, 2.8 and 7.5 m off, claiming 3.7, 5.9, 5.5 and 6.5 m (the heading at the drive's start
        decides it); error / claim at most 1.47, at the drive-off (the claim not grown yet), 0.2-1.2 after.
        ``max_fix_age_s`` (10 s) had ended the fix 8 s into one of them at 1.1 m off claiming 1.3 m. inf
        before any fix."""
        if self.last_fix_s is None:
            return math.inf
        age = now_s - self.last_fix_s
        coast_s = self.cfg.ekf.max_odometry_coast_s
        motion = self.last_motion_s
        if motion is not None and age <= coast_s and now_s - motion <= ODOMETRY_LIVE_S:
            return min(age, max(now_s - motion, 0.0))
        return age

    def walk_sigma_m(self, now_s: float) -> float:
        """Without IMU: how far the vehicle may have gone since the sigma last grew."""
        if self.has_imu or self._walk_t_s is None:
            return 0.0
        return self.cfg.ekf.blind_speed_mps * max(now_s - self._walk_t_s, 0.0)

    def photo_heading_repeat(self, key, now_s: float | None) -> bool:
        """True when ``key``'s photo already gave a heading within ``REF_HEADING_REPEAT_S`` (its
        error is shared: not a new observation); else remembers this one."""
        if self.photo_headings.repeat(key, now_s):
            self.counts["ref_heading_same_photo"] += 1
            return True
        return False

    def position_update(self, pos_ne, cov, now_s: float, kind: str, heading=None, key=None, landmark=None) -> bool:
        """One position fix of ``kind`` ("scene", "uav") through the gate, with its ``heading``
        (rad, sigma rad) fused after it when accepted. ``landmark``: (L, m, cov) of an Eq. 8 fix made
        with the EKF's heading, fused as a landmark measurement
        (:meth:`shared.estimation.ins_ekf.PlanarInsEkf.update_landmark`) instead of ``pos_ne``. A
        refused one goes to the :class:`ground.relocaliser.Relocaliser`. A scene fix of ``key``'s photo
        from where its previous one was used (:class:`ground.evidence.PhotoPositionMemory`) is a
        repeat: fused at most to the fix's own covariance in each direction
        (:func:`ground.evidence.repeat_covariance`), or, when the state already knows as much in
        every direction, only checked against it."""
        if self.ekf.initialised and not self.has_imu:
            self.ekf.inflate_position(self.walk_sigma_m(now_s))
            self._walk_t_s = now_s
        repeat_cov = None
        if kind == "scene" and self.photo_positions.repeat(key, self.ekf.position_ne_m):
            repeat_cov = repeat_covariance(self.ekf.cov_position_ne_m2, cov)
            if repeat_cov is None:  # nothing new: checked against the state (fresh), not fused
                if self._repeat_checked(pos_ne, cov, now_s):
                    return True
                # refused: on through the gate as any fix (the relocaliser counts it)
            else:
                self.counts["scene_same_place_deweighted"] += 1
        if repeat_cov is not None:  # as a plain position (its covariance holds the heading's share)
            res = self.ekf.update_position(pos_ne, repeat_cov)
        elif landmark is not None:
            res = self.ekf.update_landmark(*landmark)
        else:
            res = self.ekf.update_position(pos_ne, cov)
        if res.accepted and kind == "scene" and repeat_cov is None:  # a new view: where it was used
            self.photo_positions.remember(key, self.ekf.position_ne_m)
        if res.accepted:
            self.relocaliser.clear()
            self.last_fix_s = now_s
            self.counts[f"{kind}_accepted"] += 1
            self._fused(kind, now_s)
            if heading is not None:
                h = self.ekf.update_heading(*heading)
                self.counts["heading_accepted" if h.accepted else "heading_rejected"] += 1
            return True
        self.counts[f"{kind}_rejected"] += 1
        log.info("%s fix refused by the gate: %s", kind, res.reason)
        r = self.relocaliser.refused(now_s, pos_ne, cov, heading, kind, key)
        if r is not None:
            yaw, s_yaw = (r.heading if r.heading is not None
                          else (self.ekf.yaw_rad, max(self.ekf.sigma_yaw_rad, math.radians(10))))
            self.reset_counter += 1
            self.counts["relocalisations"] += 1
            self.initialise(r.pos_ne_m, r.sigma_m, yaw, s_yaw, now_s,
                            f"relocalisation on {r.n_fixes} consistent refused {r.kind} fixes "
                            f"(reset_counter {self.reset_counter})", self.ekf.velocity_ne_mps, 1.0, r.confirmed,
                            r.keys)
        return False
