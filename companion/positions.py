"""Positions: the companion's position stages, composed. :class:`PositionSolver` wires them on one
:class:`companion.inputs.VehicleInputs` and is what the control loop calls; each stage has one job:

- :mod:`companion.roles`: who positions whom (:class:`~companion.roles.RoleSelector`, hysteresis on
  the UAV's own fix);
- :mod:`companion.uav_track`: the local NED frame and the UAV's INS EKF with its fix bookkeeping;
- :mod:`companion.imu_chain`: the IMU into the UAV EKF's and the relative filter's predictions
  (Eq. 17-18 between looks), the autopilot's yaw as the EKF's heading;
- :mod:`companion.height`: the Eq. 16 height above the target, confirmed by a second source;
- :mod:`companion.looks`: Eq. 16 both ways at each gimbal look, the relative filter's corrections
  (:class:`shared.estimation.relative_filter.RelativeFilter`), the first-look confirmation, Eq. 18
  between looks and the looks' floor;
- :mod:`companion.aerial_fixes`: the aerial-sign fixes (Eq. 10, source ``aerial_signs``), gated and
  fused;
- :mod:`companion.estimates`: the UAV's and the ground vehicle's estimates the output stage sends.

Every read or update of the filters flushes the IMU chain first (samples are integrated and
predicted at the filter rate). Pure computation on decoded samples; time is the companion clock (s).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from companion.aerial_fixes import AerialFixRecord, AerialFusion
from companion.estimates import MAX_SIGMA_VEL_MPS, VELOCITY_FLOOR_SIGMA_MPS, Estimates
from companion.height import TargetHeight
from companion.imu_chain import IMU_PREDICT_PERIOD_S, ImuChain
from companion.looks import LOOK_CORRELATION_S, Fix, Looks, eq16_look_own_cov_ne_m2, shared_look_floor_cov_ne_m2
from companion.roles import GROUND_POSITIONS_UAV, UAV_POSITIONS_GROUND, RoleSelector
from companion.uav_track import UNKNOWN_SPEED_SIGMA_MPS, LocalFrame, UavTrack
from shared.estimation.cross_fix import CrossFixNoise
from shared.estimation.ins_ekf import InsNoise, PlanarInsEkf
from shared.estimation.relative_filter import RelativeFilter
from shared.geometry.aerial_ranging import AerialNoise
from shared.geometry.camera import yaw_pitch_from_ned
from shared.mavlink.autopilot_feed import PositionEstimate
from shared.process.log_once import log_once

__all__ = ["GROUND_POSITIONS_UAV", "UAV_POSITIONS_GROUND", "LOOK_CORRELATION_S", "MAX_SIGMA_VEL_MPS",
           "UNKNOWN_SPEED_SIGMA_MPS", "AerialFixRecord", "Fix", "PositionSolver", "RoleSelector",
           "eq16_look_own_cov_ne_m2", "shared_look_floor_cov_ne_m2"]

log = logging.getLogger(__name__)

COUNTS = ("looks", "uav_fixes", "ground_fixes", "stale", "horizon", "no_partner", "ekf_rejected", "propagated_fixes",
          "height_disagree", "awaiting_confirmation", "unconfirmed")


class PositionSolver:
    """Eq. 16-18 and the UAV EKF on top of :class:`companion.inputs.VehicleInputs`, composed of the
    stages of the module docstring. ``height_max_disagreement_m`` / ``_frac``: how far two height
    sources may differ and still confirm each other (``[height]``, :class:`companion.height.TargetHeight`)."""

    imu_predict_period_s = IMU_PREDICT_PERIOD_S
    """The IMU chain's ``period_s`` when built (:class:`companion.imu_chain.ImuChain`); 0 = a predict
    at every sample (the code path before issue #25, kept for the benchmark's baseline)."""

    def __init__(self, inputs, noise: CrossFixNoise, freshness, target_height_m: float,
                 accel_noise_mps2_rthz: float = 0.1, height_max_disagreement_m: float = 5.0,
                 height_max_disagreement_frac: float = 0.15, look_correlation_s: float = LOOK_CORRELATION_S,
                 sigma_velocity_floor_mps: float = VELOCITY_FLOOR_SIGMA_MPS) -> None:
        self.inputs = inputs
        self.target_height_m = target_height_m
        self.counts = dict.fromkeys(COUNTS, 0)
        """Looks and fixes made, and each reason for none (more keys are added as they occur)."""
        self._logged: set[str] = set()
        self._last_own_pos_update_s: float | None = None
        self.frame = LocalFrame()
        self.track = UavTrack(PlanarInsEkf(InsNoise(accel_noise_mps2_rthz=accel_noise_mps2_rthz)))
        self.relative = RelativeFilter()
        self.imu = ImuChain(inputs, freshness, self.track.ekf, self.relative, self.imu_predict_period_s, self.track)
        self.height = TargetHeight(inputs, freshness, target_height_m, height_max_disagreement_m,
                                   height_max_disagreement_frac, self._once)
        """The Eq. 16 height and its cross-checks (:mod:`companion.height`)."""
        self.looks = Looks(inputs, noise, freshness, target_height_m, self.frame, self.relative, self.track,
                           self.height, self.counts, self._once, look_correlation_s)
        self.aerial = AerialFusion(inputs, freshness, self.frame, self.track, self._once)
        self.estimates = Estimates(inputs, freshness, self.frame, self.track, self.relative, self.looks,
                                   sigma_velocity_floor_mps)

    def _once(self, key: str, text: str) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1
        log_once(log, self._logged, key, logging.WARNING, "no Eq. 16 fix: %s (logged once per reason; counted as %s)",
                 text, key)

    # --- what the stages hold, read where it was before the split --------------------------------
    ekf = property(lambda self: self.track.ekf, doc="The UAV's INS EKF (:class:`companion.uav_track.UavTrack`).")
    origin = property(lambda self: self.frame.origin, doc="The local NED frame's tangent point, or None.")
    fixes = property(lambda self: self.looks.fixes, doc="The recent Eq. 16 fixes, oldest first.")
    look_correlation_s = property(lambda self: self.looks.look_correlation_s)
    aerial_counts = property(lambda self: self.aerial.counts)
    aerial_fixes = property(lambda self: self.aerial.fixes)
    last_measured_uav_fix_t_s = property(lambda self: self.track.last_measured_fix_t_s)
    last_uav_fix_source = property(lambda self: self.track.last_source)

    def ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        return self.frame.ned(lat_deg, lon_deg, alt_m)

    def partner_cue(self, now_s: float) -> tuple[float, float] | None:
        """Earth-frame (yaw, pitch) from the UAV towards the partner's roof, from both positions
        (the UAV's fused GLOBAL_POSITION_INT, the partner's FOLLOW_TARGET), for acquisition."""
        gp, ft = self.inputs.get("GLOBAL_POSITION_INT"), self.inputs.get("FOLLOW_TARGET")
        if gp is None or ft is None or self.inputs.age_s("GLOBAL_POSITION_INT", now_s) > 1.0 \
                or self.inputs.age_s("FOLLOW_TARGET", now_s) > 1.0:
            return None
        p_ground, _ = self.looks.partner_ned_at(now_s)
        d = p_ground + np.array([0.0, 0.0, -self.target_height_m]) - self.frame.ned(gp.lat_deg, gp.lon_deg,
                                                                                      gp.alt_amsl_m)
        if np.linalg.norm(d) < 1.0:
            return None
        yaw, pitch = yaw_pitch_from_ned(d)
        return float(yaw), float(pitch)

    # --- the stages, each after the IMU chain's flush ---------------------------------------------
    def on_imu(self, kind: str, imu, now_s: float) -> None:
        """One IMU sample (``inputs.imu_listeners``): :meth:`companion.imu_chain.ImuChain.on_imu`."""
        self.imu.on_imu(kind, imu, now_s)

    def on_own_position(self, now_s: float) -> None:
        """While the UAV has its own fix, keep the EKF on it (a smooth hand-over when GPS goes)."""
        gp = self.inputs.get("GLOBAL_POSITION_INT")
        att = self.inputs.get("ATTITUDE")
        if gp is None or att is None:
            return
        if self._last_own_pos_update_s is not None and now_s - self._last_own_pos_update_s < 0.5:
            return
        self._last_own_pos_update_s = now_s
        self.imu.flush()
        p = self.frame.ned(gp.lat_deg, gp.lon_deg, gp.alt_amsl_m)
        ekf = self.track.ekf
        if not ekf.initialised:
            ekf.initialise(p[:2], att.yaw_rad, 2.0, math.radians(5.0), gp.vel_ned_mps[:2], 0.5)
        else:
            ekf.update_position(p[:2], np.eye(2) * 1.0)
        self.looks.restart_floor()

    def on_look(self, look, role: str, now_s: float) -> Fix | None:
        """Eq. 16 for one detection (``look`` from the tracker) in the direction ``role`` says
        (:meth:`companion.looks.Looks.on_look`)."""
        self.imu.flush()
        return self.looks.on_look(look, role, now_s)

    def propagated_uav_fix(self, now_s: float, min_look_age_s: float = 0.3) -> bool:
        """Eq. 18 between looks (:meth:`companion.looks.Looks.propagated_uav_fix`)."""
        self.imu.flush()
        return self.looks.propagated_uav_fix(now_s, min_look_age_s)

    def on_aerial(self, measurement, R_ned_from_cam: np.ndarray | None, intrinsics, noise: AerialNoise, role: str,
                  now_s: float, max_sigma_m: float = 5.0, altitude_gate_m: float = 5.0,
                  min_depression_rad: float = math.radians(2.0), min_facing_cos: float = 0.25) -> list:
        """Aerial-sign fixes of one frame (:meth:`companion.aerial_fixes.AerialFusion.on_aerial`)."""
        self.imu.flush()
        return self.aerial.on_aerial(measurement, R_ned_from_cam, intrinsics, noise, role, now_s, max_sigma_m,
                                     altitude_gate_m, min_depression_rad, min_facing_cos)

    def target_estimate(self, now_s: float):
        """The ground vehicle now (:meth:`companion.estimates.Estimates.target_estimate`)."""
        self.imu.flush()
        return self.estimates.target_estimate(now_s)

    def shared_look_floor(self, cov_ne_m2: np.ndarray) -> np.ndarray:
        """The looks' floor of the UAV's covariance (:meth:`companion.looks.Looks.floor`)."""
        return self.looks.floor(cov_ne_m2)

    def uav_estimate(self, now_s: float, t_unix_s: float, health_policy) -> PositionEstimate | None:
        """The UAV for the autopilot (:meth:`companion.estimates.Estimates.uav_estimate`)."""
        self.imu.flush()
        return self.estimates.uav_estimate(now_s, t_unix_s, health_policy)
