"""Positions: who positions whom (with hysteresis), Eq. 16 both ways at each gimbal look, Eq. 17-18
between looks, and the UAV's INS EKF.

- :class:`RoleSelector`: ``uav_positions_ground`` while the UAV has its own fix (GPS), else
  ``ground_positions_uav`` (the ground unit's scene fix, received as FOLLOW_TARGET, positions the
  UAV). Switches only after the condition held for the configured time; every switch is logged
  with its reason.
- :class:`shared.estimation.relative_filter.RelativeFilter` (Eq. 17-18, gated looks): r = p_target - p_UAV
  (NED, m) and its rate, predicted between looks with the relative acceleration (the ground unit's
  FOLLOW_TARGET acceleration minus the UAV IMU's, both in NED) and corrected by each Eq. 16 look.
- :class:`PositionSolver`: Eq. 16 fixes through :mod:`shared.estimation.cross_fix` (height from one stated
  datum, freshness checked, horizon refused), the UAV's :class:`~shared.estimation.ins_ekf.PlanarInsEkf`
  (IMU prediction, fixes as updates) and the estimates the output stage sends; and the aerial-sign
  fixes (Eq. 10 range of recognised signs, :mod:`shared.geometry.aerial_ranging`, source ``aerial_signs``):
  :meth:`PositionSolver.on_aerial`.

Pure computation on decoded samples; time is the companion clock (s).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.height import HeightDisagreement, TargetHeight
from shared.estimation.cross_fix import (
    CrossFixNoise,
    StaleInput,
    require_fresh,
    target_from_uav,
    uav_from_target,
)
from shared.estimation.ins_ekf import CorrelatedStream, InsNoise, PlanarInsEkf, level_specific_force
from shared.estimation.relative_filter import RelativeFilter
from shared.geometry.accuracy import floor_cov_per_axis, horizontal_accuracy_m
from shared.geometry.aerial_ranging import (
    AerialNoise,
    NoAerialSolution,
    aerial_range_m_from_outline,
    uav_camera_from_sign,
)
from shared.geometry.camera import yaw_pitch_from_ned
from shared.geometry.conversion import NoGroundIntersection, accel_ned_from_imu
from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_ned, ned_from_enu, ned_from_geodetic
from shared.geometry.motion_models import carry_position
from shared.geometry.rotations import R_ned_from_body_euler
from shared.mavlink.autopilot_feed import ECHO_ALT, ECHO_VEL_DOWN, ECHO_YAW, PositionEstimate
from shared.process.health import FixHealthPolicy
from shared.process.log_once import log_once

log = logging.getLogger(__name__)

UAV_POSITIONS_GROUND = "uav_positions_ground"
GROUND_POSITIONS_UAV = "ground_positions_uav"
UNKNOWN_SPEED_SIGMA_MPS = 10.0
"""Velocity prior (1-sigma per axis) of an EKF started from looks or aerial signs: a flying UAV may
do ~10 m/s (ArduCopter's WPNAV_SPEED default) and the looks do not say yet; a 1 m/s prior around 0
would claim "nearly stationary" and keep pulling the estimate there (issue #20 item 4)."""
MAX_SIGMA_VEL_MPS = 0.7
"""Above this velocity sigma (per axis) the velocity is reported unknown (GPS_INPUT ignore flags):
only fixes spread over time shrink it from the prior (as the ground's ``MAX_SIGMA_VEL_MPS``)."""
LOOK_CORRELATION_S = 5.0
"""Averaging time (s) of the Eq. 16 looks' own error (the relative vector's: gimbal angles, height,
detection; the partner's reported position apart), the default of ``noise.look_correlation_s``.
Measured on the real ArduCopter 4.7 SITL flight (:func:`sitl.ardupilot_copter.look_errors` above 6 m,
5 looks/s, servo gimbal, from 40 m and 30 m, 18 runs; median [quartiles] per axis): autocorrelation 0.9
[0.84-0.94] at 0.5 s, 0.64-0.73 [0.48-0.77] at 2 s, 0.1 [-0.15-0.33] at 5 s; averaging time
(:class:`shared.estimation.ins_ekf.CorrelatedStream`'s tau) 3.6-4.0 s [2.4-4.1] over 5 s blocks, 5.5-5.7 s
[3.0-6.9] over 10 s (one run 0.5-0.9 s). The 25 looks of those 5 s share one error: what the UAV EKF
makes of them is never better than one of them (:func:`shared_look_floor_cov_ne_m2`)."""


def eq16_look_own_cov_ne_m2(look_cov_ne_m2, sigma_partner_m: float) -> np.ndarray:
    """The look's own part of an Eq. 16 UAV fix's NE covariance (m^2): the pitch, yaw and height
    sensitivities of :func:`shared.geometry.conversion.eq16_position_error_m`, i.e. the fix's covariance
    (:func:`shared.estimation.cross_fix.uav_from_target`) minus the partner's reported position,
    ``sigma_partner_m``^2 I, which it adds."""
    return np.asarray(look_cov_ne_m2, float) - np.eye(2) * sigma_partner_m ** 2


def shared_look_floor_cov_ne_m2(own_covs_ne_m2) -> np.ndarray:
    """What the looks of one averaging time are worth together (m^2): their errors are one error, so
    one look's own covariance, their mean (Eq. 16's sensitivities grow as the look flattens: so does
    this). The UAV EKF fuses each look at its own weight (the shared error cancels between looks, which
    is what its velocity is learned from), and fused so 5 looks/s of one error would shrink its
    covariance 25-fold in 5 s; measured on ArduCopter SITL, multiplying each look's covariance by the
    number of looks per averaging time instead (:class:`shared.estimation.ins_ekf.CorrelatedStream`) left the EKF
    coasting on the autopilot's IMU: our error 0.41 -> 0.89 m median, the autopilot's p95 1.40 -> 4.22 m."""
    covs = np.asarray(own_covs_ne_m2, float).reshape(-1, 2, 2)
    return covs.mean(axis=0)


class RoleSelector:
    """Hysteresis on the UAV's own fix: bad for ``lost_s`` -> the ground positions the UAV; good for
    ``back_s`` -> the UAV positions the ground again. ``forced`` pins one role."""

    def __init__(self, forced: str = "auto", lost_s: float = 1.0, back_s: float = 5.0) -> None:
        self.forced = forced
        self.lost_s, self.back_s = lost_s, back_s
        self.role = forced if forced != "auto" else UAV_POSITIONS_GROUND
        self.events: list[str] = []
        self._since: float | None = None
        self.switches = 0

    def update(self, now_s: float, own_fix_ok: bool, reason: str) -> str:
        if self.forced != "auto":
            return self.role
        want_switch = (self.role == UAV_POSITIONS_GROUND and not own_fix_ok) or \
                      (self.role == GROUND_POSITIONS_UAV and own_fix_ok)
        if not want_switch:
            self._since = None
            return self.role
        if self._since is None:
            self._since = now_s
        hold = self.lost_s if self.role == UAV_POSITIONS_GROUND else self.back_s
        if now_s - self._since >= hold:
            new = GROUND_POSITIONS_UAV if self.role == UAV_POSITIONS_GROUND else UAV_POSITIONS_GROUND
            text = f"role: {self.role} -> {new} at t={now_s:.2f} s: {reason} for {now_s - self._since:.1f} s"
            log.info(text)  # a designed hand-over, not a fault: the status line and STATUSTEXT say it too
            self.events.append(text)
            self.role = new
            self.switches += 1
            self._since = None
        return self.role


@dataclass(frozen=True)
class AerialFixRecord:
    """One aerial-sign fix (:class:`shared.geometry.aerial_ranging.AerialFix`) at frame time ``t_s``, the
    sign's id, whether it was fused, and why not (a gate's name) when not."""

    t_s: float
    fix: object
    feature_id: str
    fused: bool
    reason: str


@dataclass(frozen=True)
class Fix:
    """One Eq. 16 fix of ``who`` ("uav" or "ground") at time ``t_s``: local NED (m), NE covariance."""

    who: str
    t_s: float
    pos_ned_m: np.ndarray
    cov_ne_m2: np.ndarray
    lat_deg: float
    lon_deg: float
    range_m: float
    height_m: float = math.nan
    """The height above the target the look used (Eq. 16's h, m)."""
    from_ned_m: np.ndarray | None = None
    """Where the look started from (local NED, m): the partner's reported position for a UAV fix, the
    UAV's own for a ground fix; the fix minus it is the Eq. 16 relative vector."""


class PositionSolver:
    """Eq. 16-18 and the UAV EKF on top of :class:`companion.inputs.VehicleInputs`.
    ``height_max_disagreement_m`` / ``_frac``: how far two height sources may differ and still
    confirm each other (``[height]``, :class:`companion.height.TargetHeight`)."""

    FIRST_LOOK_MAX_GAP_S = 2.0
    CONFIRM_CHI2_2DOF = 9.21  # 99 %

    def __init__(self, inputs, noise: CrossFixNoise, freshness, target_height_m: float,
                 accel_noise_mps2_rthz: float = 0.1, height_max_disagreement_m: float = 5.0,
                 height_max_disagreement_frac: float = 0.15, look_correlation_s: float = LOOK_CORRELATION_S) -> None:
        self.inputs = inputs
        self.height = TargetHeight(inputs, freshness, target_height_m, height_max_disagreement_m,
                                   height_max_disagreement_frac, self._once)
        """The Eq. 16 height and its cross-checks (:mod:`companion.height`)."""
        self._first_look: Fix | None = None
        self.noise = noise
        self.fresh = freshness
        self.target_height_m = target_height_m
        self.origin: GeodeticOrigin | None = None
        self.relative = RelativeFilter()
        self.ekf = PlanarInsEkf(InsNoise(accel_noise_mps2_rthz=accel_noise_mps2_rthz))
        self.counts = {"looks": 0, "uav_fixes": 0, "ground_fixes": 0, "stale": 0, "horizon": 0, "no_partner": 0,
                       "ekf_rejected": 0, "propagated_fixes": 0, "height_disagree": 0, "awaiting_confirmation": 0,
                       "unconfirmed": 0}
        self.last_fix: Fix | None = None
        self.last_uav_fix_t_s: float | None = None
        """Companion time of the last fix fused into the UAV EKF (measured or propagated)."""
        self.last_measured_uav_fix_t_s: float | None = None
        """... of the last *measured* one (a look, an aerial sign): the age the health rule uses."""
        self.last_ground_fix: Fix | None = None
        self._logged: set[str] = set()
        self._last_imu_t_boot_s: float | None = None
        self._last_heading_t_s: float | None = None
        self._heading_stream = CorrelatedStream(self.AUTOPILOT_YAW_CORRELATION_S)
        if not (math.isfinite(look_correlation_s) and look_correlation_s >= 0):
            raise ValueError(f"look_correlation_s must be finite and >= 0, got {look_correlation_s}")
        self.look_correlation_s = look_correlation_s
        """``noise.look_correlation_s``: the looks' own errors are one error within this time
        (:func:`shared_look_floor_cov_ne_m2`); 0 = white (no floor)."""
        self._own_covs: deque = deque(maxlen=512)
        """(look time, own NE covariance) of the looks fused into the UAV EKF, newest last."""
        self._imu_reset()
        self._last_own_pos_update_s: float | None = None
        self.fixes: list[Fix] = []
        self.last_uav_fix_source: str | None = None
        """``other_vehicle`` (Eq. 16-18) or ``aerial_signs`` (Eq. 10): the source of the last fused UAV fix."""
        self.aerial_counts = {"frames": 0, "signs": 0, "fixes": 0, "fused": 0, "no_solution": 0, "stale": 0,
                              "sigma_too_large": 0, "altitude_gate": 0, "ekf_rejected": 0, "not_needed": 0,
                              "no_origin": 0}
        self.aerial_fixes: list[AerialFixRecord] = []
        self._aerial_pending = None

    # --- helpers ---------------------------------------------------------------------------
    def _once(self, key: str, text: str) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1
        log_once(log, self._logged, key, logging.WARNING, "no Eq. 16 fix: %s (logged once per reason; counted as %s)",
                 text, key)

    def _ensure_origin(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        if self.origin is None:
            self.origin = GeodeticOrigin(lat_deg, lon_deg, alt_m)
            log.info("local NED origin at %.7f, %.7f, %.1f m", lat_deg, lon_deg, alt_m)

    def ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        self._ensure_origin(lat_deg, lon_deg, alt_m)
        return ned_from_geodetic(lat_deg, lon_deg, alt_m, self.origin)

    def height_sources_m(self, now_s: float) -> dict[str, float]:
        """The UAV's height above the ground from each fresh source
        (:meth:`companion.height.TargetHeight.sources_m`)."""
        return self.height.sources_m(now_s)

    def height_m(self, now_s: float) -> float:
        """The UAV's height above the target, confirmed by a second source
        (:meth:`companion.height.TargetHeight.above_target_m`)."""
        return self.height.above_target_m(now_s)

    def partner_ned_at(self, t_s: float) -> tuple[np.ndarray, object]:
        """The ground unit's reference point (NED) extrapolated to ``t_s`` with its velocity."""
        ft = self.inputs.get("FOLLOW_TARGET")
        p = self.ned(ft.lat_deg, ft.lon_deg, ft.alt_amsl_m)
        dt = t_s - self.inputs.t_rx("FOLLOW_TARGET")
        if ft.vel_ned_mps is not None:
            p = p + np.asarray(ft.vel_ned_mps) * dt
            if ft.acc_ned_mps2 is not None:
                p = p + 0.5 * np.asarray(ft.acc_ned_mps2) * dt * dt
        return p, ft

    def partner_cue(self, now_s: float) -> tuple[float, float] | None:
        """Earth-frame (yaw, pitch) from the UAV towards the partner's roof, from both positions
        (the UAV's fused GLOBAL_POSITION_INT, the partner's FOLLOW_TARGET), for acquisition."""
        gp, ft = self.inputs.get("GLOBAL_POSITION_INT"), self.inputs.get("FOLLOW_TARGET")
        if gp is None or ft is None or self.inputs.age_s("GLOBAL_POSITION_INT", now_s) > 1.0 \
                or self.inputs.age_s("FOLLOW_TARGET", now_s) > 1.0:
            return None
        p_ground, _ = self.partner_ned_at(now_s)
        d = p_ground + np.array([0.0, 0.0, -self.target_height_m]) - self.ned(gp.lat_deg, gp.lon_deg, gp.alt_amsl_m)
        if np.linalg.norm(d) < 1.0:
            return None
        yaw, pitch = yaw_pitch_from_ned(d)
        return float(yaw), float(pitch)

    # --- IMU (Eq. 17-18 and the EKF prediction) -----------------------------------------------
    imu_predict_period_s = 0.05
    """IMU samples are integrated (mean specific force and yaw rate over the samples, weighted by
    their dt) and both filters predicted once per this period of samples (issue #25: a predict per
    sample cost most of the companion's telemetry CPU); every read of the filters flushes first.
    0 = a predict at every sample (the code path before, kept for the benchmark's baseline)."""

    def _imu_reset(self) -> None:
        self._imu_f_sum = [0.0, 0.0, 0.0]  # sum of specific force * dt (EKF) and of samples (relative)
        self._imu_rel_sum = [0.0, 0.0, 0.0]
        self._imu_n = 0
        self._imu_gz_sum = 0.0
        self._imu_dt = 0.0
        self._imu_now_s: float | None = None
        self._imu_att = None
        self._imu_t0_s: float | None = None

    def on_imu(self, kind: str, imu, now_s: float) -> None:
        att = self.inputs.get("ATTITUDE")
        if att is None or self.inputs.age_s("ATTITUDE", now_s) > self.fresh.attitude_max_age_s:
            return
        if self.imu_predict_period_s <= 0:
            self._on_imu_each(imu, att, now_s)
            return
        f = imu.specific_force_frd_mps2
        dt = None if self._last_imu_t_boot_s is None else imu.t_s - self._last_imu_t_boot_s
        self._last_imu_t_boot_s = imu.t_s
        if not (math.isfinite(f[0]) and math.isfinite(f[1]) and math.isfinite(f[2])):
            self.flush_imu()
            self._on_imu_each(imu, att, now_s, dt)  # the per-sample path counts and drops it
            return
        if dt is not None and 0 < dt <= 0.5:
            fs = self._imu_f_sum
            fs[0] += f[0] * dt
            fs[1] += f[1] * dt
            fs[2] += f[2] * dt
            self._imu_gz_sum += float(imu.gyro_frd_rad_s[2]) * dt
            self._imu_dt += dt
        elif self._imu_dt > 0:  # a gap: what was integrated before it is predicted on its own
            self.flush_imu()
        rs = self._imu_rel_sum
        rs[0] += f[0]
        rs[1] += f[1]
        rs[2] += f[2]
        self._imu_n += 1
        self._imu_now_s = now_s
        self._imu_att = att
        if self._imu_t0_s is None:
            self._imu_t0_s = now_s
        if now_s - self._imu_t0_s >= self.imu_predict_period_s - 1e-9 or self._imu_dt >= self.imu_predict_period_s:
            self.flush_imu()

    def flush_imu(self) -> None:
        """Predict both filters with the IMU samples integrated since the last flush."""
        n = self._imu_n
        if n == 0:
            return
        att, now_s, dt = self._imu_att, self._imu_now_s, self._imu_dt
        rs, fs, gz = self._imu_rel_sum, self._imu_f_sum, self._imu_gz_sum
        self._imu_reset()
        R = R_ned_from_body_euler(att.roll_rad, att.pitch_rad, att.yaw_rad)
        a_uav = accel_ned_from_imu((rs[0] / n, rs[1] / n, rs[2] / n), R)
        self._predict_relative(a_uav, now_s)
        if self.ekf.initialised and dt > 0:
            self.ekf.predict(level_specific_force((fs[0] / dt, fs[1] / dt, fs[2] / dt), att.roll_rad, att.pitch_rad),
                             gz / dt, dt)
            if self._last_heading_t_s is None or now_s - self._last_heading_t_s >= 0.2:
                self._last_heading_t_s = now_s
                self._autopilot_heading(att.yaw_rad, now_s)

    AUTOPILOT_YAW_SIGMA_RAD = math.radians(3.0)
    AUTOPILOT_YAW_CORRELATION_S = 60.0
    """The autopilot's yaw (compass / GSF) is wrong by the same few degrees for minutes: fused every
    0.2 s as white it shrank the EKF's heading sigma to a tenth of a degree around that error. Each
    one is fused as worth one independent look per correlation time
    (:class:`shared.estimation.ins_ekf.CorrelatedStream`): the heading is as good as the autopilot's, not
    better (issue #20)."""

    def _autopilot_heading(self, yaw_rad: float, now_s: float) -> None:
        k = self._heading_stream.variance_factor(now_s)
        self.ekf.update_heading(yaw_rad, self.AUTOPILOT_YAW_SIGMA_RAD * math.sqrt(k))
        # over minutes the updates would still shrink it below the autopilot's own error: a floor
        self.ekf.floor_heading_sigma(self.AUTOPILOT_YAW_SIGMA_RAD)

    def _predict_relative(self, a_uav, now_s: float) -> None:
        """Eq. 17-18 prediction with the UAV's acceleration and the partner's (when fresh)."""
        ft = self.inputs.get("FOLLOW_TARGET")
        a_ground = np.zeros(3)
        known = ft is not None and ft.acc_ned_mps2 is not None and \
            self.inputs.age_s("FOLLOW_TARGET", now_s) <= self.fresh.follow_target_max_age_s
        if known:
            a_ground = np.asarray(ft.acc_ned_mps2)
        self.relative.predict(now_s, a_ground - a_uav, target_accel_known=known)

    def _on_imu_each(self, imu, att, now_s: float, dt: float | None | bool = False) -> None:
        R = R_ned_from_body_euler(att.roll_rad, att.pitch_rad, att.yaw_rad)
        a_uav = accel_ned_from_imu(imu.specific_force_frd_mps2, R)
        self._predict_relative(a_uav, now_s)
        if dt is False:
            dt = None if self._last_imu_t_boot_s is None else imu.t_s - self._last_imu_t_boot_s
            self._last_imu_t_boot_s = imu.t_s
        if self.ekf.initialised and dt is not None and 0 < dt <= 0.5:
            self.ekf.predict(level_specific_force(imu.specific_force_frd_mps2, att.roll_rad, att.pitch_rad),
                             float(imu.gyro_frd_rad_s[2]), dt)
            if self._last_heading_t_s is None or now_s - self._last_heading_t_s >= 0.2:
                self._last_heading_t_s = now_s
                self._autopilot_heading(att.yaw_rad, now_s)

    def on_own_position(self, now_s: float) -> None:
        """While the UAV has its own fix, keep the EKF on it (a smooth hand-over when GPS goes)."""
        gp = self.inputs.get("GLOBAL_POSITION_INT")
        att = self.inputs.get("ATTITUDE")
        if gp is None or att is None:
            return
        if self._last_own_pos_update_s is not None and now_s - self._last_own_pos_update_s < 0.5:
            return
        self._last_own_pos_update_s = now_s
        self.flush_imu()
        p = self.ned(gp.lat_deg, gp.lon_deg, gp.alt_amsl_m)
        if not self.ekf.initialised:
            self.ekf.initialise(p[:2], att.yaw_rad, 2.0, math.radians(5.0), gp.vel_ned_mps[:2], 0.5)
        else:
            self.ekf.update_position(p[:2], np.eye(2) * 1.0)
        self._own_covs.clear()  # the EKF is on the UAV's own fix now: the looks' floor starts again with the next look

    # --- Eq. 16 at a look -------------------------------------------------------------------------
    def on_look(self, look, role: str, now_s: float) -> Fix | None:
        """Eq. 16 for one detection (``look`` from the tracker) in the direction ``role`` says."""
        self.flush_imu()
        self.counts["looks"] += 1
        try:
            require_fresh(look.t_s, self.fresh.attitude_max_age_s, ATTITUDE=self.inputs.t_rx("ATTITUDE"))
            h = self.height_m(look.t_s)
            if role == GROUND_POSITIONS_UAV:
                return self._uav_from_ground(look, h, now_s)
            return self._ground_from_uav(look, h, now_s)
        except StaleInput as exc:
            self._once("stale", str(exc))
        except HeightDisagreement as exc:
            self._once("height_disagree", str(exc))
        except NoGroundIntersection as exc:
            self._once("horizon", str(exc))
        return None

    def _uav_from_ground(self, look, h: float, now_s: float) -> Fix | None:
        if self.inputs.get("FOLLOW_TARGET") is None:
            self._once("no_partner", "no FOLLOW_TARGET from the ground unit yet")
            return None
        require_fresh(look.t_s, self.fresh.follow_target_max_age_s, FOLLOW_TARGET=self.inputs.t_rx("FOLLOW_TARGET"))
        p_ground, ft = self.partner_ned_at(look.t_s)
        ground_alt = ft.alt_amsl_m + self.target_height_m
        lat_g, lon_g, _ = geodetic_from_ned(p_ground, self.origin)
        noise = self._noise_with(ft)
        cf = uav_from_target(float(lat_g), float(lon_g), h, ground_alt, look.los_ned, noise)
        p_uav = self.ned(cf.lat_deg, cf.lon_deg, ground_alt + h)
        fix = Fix("uav", look.t_s, p_uav, cf.cov_ne_m2, cf.lat_deg, cf.lon_deg, cf.range_m, h, p_ground)
        if not self._record(fix, p_ground + np.array([0.0, 0.0, -self.target_height_m]) - p_uav) \
                and self.relative.refused_last:
            # the relative filter's gate refused this look (a wrong detection, or the filter about
            # to restart): not a measurement of the UAV either
            self.counts["relative_refused"] = self.counts.get("relative_refused", 0) + 1
            return fix
        att = self.inputs.get("ATTITUDE")
        if not self.ekf.initialised:
            reason = self._confirm_first_look(fix)
            if reason is not None:
                self.counts[reason] += 1
                return fix
            self.ekf.initialise(p_uav[:2], att.yaw_rad, max(cf.sigma_horizontal_m, 1.0), math.radians(5.0),
                                sigma_vel_mps=UNKNOWN_SPEED_SIGMA_MPS)
            log.info("UAV EKF started from two agreeing looks (%.2f s apart)", fix.t_s - self._first_look.t_s)
            self._first_look = None
        else:
            res = self.ekf.update_position(p_uav[:2], cf.cov_ne_m2)
            if not res.accepted:
                self.counts["ekf_rejected"] += 1
                log.debug("EKF refused a UAV fix: %s", res.reason)
                return fix
        self.last_uav_fix_t_s = now_s
        self.last_measured_uav_fix_t_s = now_s
        self.last_uav_fix_source = "other_vehicle"
        self.counts["uav_fixes"] += 1
        self._own_covs.append((fix.t_s, eq16_look_own_cov_ne_m2(cf.cov_ne_m2, noise.sigma_origin_m)))
        return fix

    def _confirm_first_look(self, fix: Fix) -> str | None:
        """The UAV EKF never starts from one look: the first is held, the next (within
        ``FIRST_LOOK_MAX_GAP_S``, moved on by the autopilot's velocity) must agree with it
        (chi-square, 2 dof, 99 %). None = confirmed; else the count's name."""
        first, self._first_look = self._first_look, fix
        if first is None or not 0.0 < fix.t_s - first.t_s <= self.FIRST_LOOK_MAX_GAP_S:
            return "awaiting_confirmation"
        dt = fix.t_s - first.t_s
        gp = self.inputs.get("GLOBAL_POSITION_INT")
        moved = np.zeros(2) if gp is None else np.asarray(gp.vel_ned_mps[:2], float) * dt
        d = fix.pos_ned_m[:2] - first.pos_ned_m[:2] - moved
        S = first.cov_ne_m2 + fix.cov_ne_m2 + np.eye(2) * (2.0 * dt) ** 2  # 2 m/s of velocity error
        if float(d @ np.linalg.solve(S, d)) > self.CONFIRM_CHI2_2DOF:
            log.info("first UAV fix not confirmed: the next look is %.1f m away; waiting for two that agree",
                     float(np.linalg.norm(d)))
            return "unconfirmed"
        self._first_look = first
        return None

    def propagated_uav_fix(self, now_s: float, min_look_age_s: float = 0.3) -> bool:
        """Eq. 18 between looks (target lost, camera stalled): the UAV at the partner's fresh
        position minus the relative vector propagated since the last look, as an EKF update whose
        covariance grows with the propagation (the relative filter's), at most ``max_propagation_s``
        after the look. Returns True when an update was made."""
        self.flush_imu()
        rel = self.relative
        if rel.t_look_s is None or not rel.confirmed or not self.ekf.initialised \
                or self.inputs.get("FOLLOW_TARGET") is None:
            return False
        age = now_s - rel.t_look_s
        if not min_look_age_s <= age <= self.fresh.max_propagation_s:
            return False
        if self.inputs.age_s("FOLLOW_TARGET", now_s) > self.fresh.follow_target_max_age_s:
            return False
        rel.predict(now_s)
        p_ground, _ = self.partner_ned_at(now_s)
        p_uav = p_ground + np.array([0.0, 0.0, -self.target_height_m]) - rel.relative_ned_m()
        cov = 2.0 * (rel.P[:2, :2] + np.eye(2) * self.noise.sigma_origin_m ** 2)  # x2: the IMU is counted twice
        res = self.ekf.update_position(p_uav[:2], cov)
        if res.accepted:
            self.counts["propagated_fixes"] += 1
            self.last_uav_fix_t_s = now_s
            self.last_uav_fix_source = "other_vehicle"
        return res.accepted

    def _ground_from_uav(self, look, h: float, now_s: float) -> Fix | None:
        require_fresh(look.t_s, self.fresh.position_max_age_s,
                      GLOBAL_POSITION_INT=self.inputs.t_rx("GLOBAL_POSITION_INT"))
        gp = self.inputs.get("GLOBAL_POSITION_INT")
        p_uav = self.ned(gp.lat_deg, gp.lon_deg, gp.alt_amsl_m) + np.asarray(gp.vel_ned_mps) * (
            look.t_s - self.inputs.t_rx("GLOBAL_POSITION_INT"))
        lat_u, lon_u, alt_u = geodetic_from_ned(p_uav, self.origin)
        ground_alt = float(alt_u) - h
        cf = target_from_uav(float(lat_u), float(lon_u), h, ground_alt, look.los_ned, self.noise)
        p_t = self.ned(cf.lat_deg, cf.lon_deg, ground_alt)
        fix = Fix("ground", look.t_s, p_t + np.array([0.0, 0.0, self.target_height_m]), cf.cov_ne_m2, cf.lat_deg,
                  cf.lon_deg, cf.range_m, h, p_uav)
        self._record(fix, p_t - p_uav)
        self.last_ground_fix = fix
        self.counts["ground_fixes"] += 1
        return fix

    def _noise_with(self, ft) -> CrossFixNoise:
        if ft.position_cov_m2 is not None and ft.position_cov_m2[0] > 0:
            sigma = math.sqrt(0.5 * (ft.position_cov_m2[0] + ft.position_cov_m2[1]))
            return CrossFixNoise(self.noise.sigma_pitch_rad, self.noise.sigma_yaw_rad, self.noise.sigma_height_m,
                                 max(sigma, 1e-3))
        return self.noise

    def _record(self, fix: Fix, r_ned: np.ndarray) -> bool:
        """The look into the relative filter; False when its gate refused it."""
        fused = self.relative.look(fix.t_s, r_ned, fix.cov_ne_m2)
        self.last_fix = fix
        self.fixes.append(fix)
        if len(self.fixes) > 5000:
            del self.fixes[:1000]
        return fused

    # --- aerial signs (Eq. 9-10) ----------------------------------------------------------------
    def on_aerial(self, measurement, R_ned_from_cam: np.ndarray | None, intrinsics, noise: AerialNoise, role: str,
                  now_s: float, max_sigma_m: float = 5.0, altitude_gate_m: float = 5.0,
                  min_depression_rad: float = math.radians(2.0), min_facing_cos: float = 0.25) -> list:
        """Aerial-sign fixes of one frame (:class:`companion.aerial_task.AerialMeasurement`): per
        sign, the Eq. 10 range from its outline (foreshortening from its stored normal), the ray
        (Eq. 13-15, the gimbal attitude at the frame's time ``R_ned_from_cam``), camera = sign -
        z * ray. Fused into the UAV's EKF (chi-square gated) while the ground positions the UAV
        (``role``), after the gates: horizontal 1-sigma <= ``max_sigma_m``, height within
        ``altitude_gate_m`` (or 3 sigma) of the autopilot's. Every fix is recorded in
        ``aerial_fixes`` (with whether it was fused); every refusal is counted in ``aerial_counts``."""
        self.flush_imu()
        c = self.aerial_counts
        c["frames"] += 1
        out = []
        if not measurement.signs:
            return out
        if R_ned_from_cam is None:
            c["stale"] += len(measurement.signs)
            self._once("aerial_stale", "gimbal attitude stale at an aerial frame: no aerial-sign fix")
            return out
        if self.origin is None:  # the local frame's tangent point only: the first sign will do
            s0 = measurement.signs[0]
            self._ensure_origin(s0.lat_deg, s0.lon_deg, s0.alt_m)
        for sign in measurement.signs:
            c["signs"] += 1
            try:
                normal = None if sign.normal_enu is None else ned_from_enu(np.asarray(sign.normal_enu, float))
                rng = aerial_range_m_from_outline(sign.outline_px, intrinsics, R_ned_from_cam, sign.width_m,
                                                  sign.height_m, normal, min_depression_rad, min_facing_cos)
                p_sign = ned_from_geodetic(sign.lat_deg, sign.lon_deg, sign.alt_m, self.origin)
                fix = uav_camera_from_sign(p_sign, rng, noise, intrinsics, sign.feature_id)
            except (NoAerialSolution, ValueError) as exc:
                c["no_solution"] += 1
                log.debug("aerial sign %s: no fix (%s)", sign.feature_id, exc)
                continue
            c["fixes"] += 1
            rec = AerialFixRecord(measurement.t_frame_s, fix, sign.feature_id, False, "")
            reason = self._aerial_gate(fix, measurement.t_frame_s, max_sigma_m, altitude_gate_m)
            if reason is None and role != GROUND_POSITIONS_UAV:
                reason = "not_needed"  # the UAV has its own fix: recorded, not fused
            if reason is None:
                reason = self._fuse_aerial(fix, measurement.t_frame_s, now_s)
            if reason is None:
                rec = AerialFixRecord(measurement.t_frame_s, fix, sign.feature_id, True, "")
                c["fused"] += 1
            else:
                c[reason] = c.get(reason, 0) + 1
                rec = AerialFixRecord(measurement.t_frame_s, fix, sign.feature_id, False, reason)
            self.aerial_fixes.append(rec)
            if len(self.aerial_fixes) > 5000:
                del self.aerial_fixes[:1000]
            out.append(rec)
        return out

    def _aerial_gate(self, fix, t_s: float, max_sigma_m: float, altitude_gate_m: float) -> str | None:
        if not fix.sigma_horizontal_m <= max_sigma_m:
            return "sigma_too_large"
        gp = self.inputs.get("GLOBAL_POSITION_INT")
        if gp is not None and self.inputs.age_s("GLOBAL_POSITION_INT", t_s) is not None \
                and abs(self.inputs.age_s("GLOBAL_POSITION_INT", t_s)) <= self.fresh.position_max_age_s:
            down_ap = self.origin.alt_m - gp.alt_amsl_m
            gate = max(altitude_gate_m, 3.0 * math.sqrt(max(float(fix.cov_ned_m2[2, 2]), 0.0)))
            if abs(float(fix.camera_ned_m[2]) - down_ap) > gate:
                return "altitude_gate"
        return None

    def _fuse_aerial(self, fix, t_s: float, now_s: float) -> str | None:
        cov = fix.cov_ned_m2[:2, :2]
        if not self.ekf.initialised:
            # No estimate yet: one fix is not trusted alone (a wrong recognition would start the
            # filter wrong); a second, independent one within 5 s must agree (chi-square, 2 dof, 99 %).
            att = self.inputs.get("ATTITUDE")
            if att is None:
                return "no_solution"
            pend = self._aerial_pending
            self._aerial_pending = (t_s, fix)
            if pend is None or t_s - pend[0] > 5.0 or t_s <= pend[0]:
                return "awaiting_confirmation"
            d = fix.camera_ned_m[:2] - pend[1].camera_ned_m[:2]
            S = cov + pend[1].cov_ned_m2[:2, :2]
            if float(d @ np.linalg.solve(S, d)) > 9.21:
                return "unconfirmed"
            self.ekf.initialise(fix.camera_ned_m[:2], att.yaw_rad, max(fix.sigma_horizontal_m, 1.0),
                                math.radians(5.0), sigma_vel_mps=UNKNOWN_SPEED_SIGMA_MPS)
        else:
            # the frame is older than the state (recognition runs on its own thread, ~1 frame/s):
            # bring the fix to now with the UAV's velocity, and say how uncertain that is
            pos = fix.camera_ned_m[:2]
            lag_s = now_s - t_s
            if 0.0 < lag_s <= 3.0:
                pos, cov = carry_position(pos, cov, self.ekf.velocity_ne_mps, self.ekf.P[2:4, 2:4], lag_s)
            res = self.ekf.update_position(pos, cov)
            if not res.accepted:
                log.debug("EKF refused an aerial-sign fix: %s", res.reason)
                return "ekf_rejected"
        self.last_uav_fix_t_s = now_s
        self.last_measured_uav_fix_t_s = now_s
        self.last_uav_fix_source = "aerial_signs"
        return None

    # --- outputs ---------------------------------------------------------------------------
    def target_estimate(self, now_s: float):
        """(lat, lon, alt, cov_ne, vel_ned, range, cov_vel_ne) of the ground vehicle now: the UAV's own position
        plus the relative vector propagated since the last look (Eq. 17-18); None when too old."""
        self.flush_imu()
        r = self.relative.relative_ned_m()
        gp = self.inputs.get("GLOBAL_POSITION_INT")
        if r is None or gp is None or self.relative.t_look_s is None or self.origin is None \
                or not self.relative.confirmed:
            return None
        if now_s - self.relative.t_look_s > self.fresh.max_propagation_s:
            return None
        if self.inputs.age_s("GLOBAL_POSITION_INT", now_s) > self.fresh.position_max_age_s:
            return None
        p_uav = self.ned(gp.lat_deg, gp.lon_deg, gp.alt_amsl_m)
        p_t = p_uav + r
        lat, lon, alt = geodetic_from_ned(p_t, self.origin)
        v = np.asarray(gp.vel_ned_mps) + self.relative.relative_velocity_ned_mps()
        return (float(lat), float(lon), float(alt), self.relative.P[:2, :2].copy(), v, float(np.linalg.norm(r)),
                self.relative.P[3:5, 3:5].copy())

    def shared_look_floor(self, cov2: np.ndarray) -> np.ndarray:
        """While the looks position the UAV, its covariance is never better than what the looks of the
        last ``look_correlation_s`` before the newest are worth together
        (:func:`shared_look_floor_cov_ne_m2`): per axis, the larger of the two variances (as the ground
        unit's floor of the UAV's cross fixes). The partner's own error is added after, in
        :meth:`uav_estimate`."""
        if self.look_correlation_s <= 0 or not self._own_covs or self.last_uav_fix_source != "other_vehicle":
            return cov2
        t_last = self._own_covs[-1][0]
        recent = [c for t, c in self._own_covs if t >= t_last - self.look_correlation_s]
        return floor_cov_per_axis(cov2, shared_look_floor_cov_ne_m2(recent))

    def uav_estimate(self, now_s: float, t_unix_s: float, health_policy) -> PositionEstimate | None:
        """The EKF's UAV position for GPS_INPUT / VISION_POSITION_ESTIMATE, or None before any fix;
        ``health_policy``: :class:`shared.process.health.FixHealthPolicy` (or the LOST age in s)."""
        self.flush_imu()
        if not self.ekf.initialised or self.last_uav_fix_t_s is None or self.origin is None:
            return None
        pne = self.ekf.position_ne_m
        cov2 = self.shared_look_floor(self.ekf.cov_position_ne_m2)
        ft = self.inputs.get("FOLLOW_TARGET")
        if ft is not None and ft.position_cov_m2 is not None:
            # The ground unit's own error is common to every look: repeated Eq. 16 fixes do not average
            # it away, so what we report can never be better than what the ground reports.
            cov2 = cov2 + np.diag([max(ft.position_cov_m2[0], 0.0), max(ft.position_cov_m2[1], 0.0)])
        gp = self.inputs.get("GLOBAL_POSITION_INT")
        alt = None
        if gp is not None and self.inputs.age_s("GLOBAL_POSITION_INT", now_s) <= self.fresh.position_max_age_s:
            alt = gp.alt_amsl_m
        down = self.origin.alt_m - alt if alt is not None else 0.0
        lat, lon, _ = geodetic_from_ned(np.array([pne[0], pne[1], down]), self.origin)
        cov = np.zeros((3, 3))
        cov[:2, :2] = cov2
        cov[2, 2] = 1.0
        v = self.ekf.velocity_ne_mps
        vd = float(gp.vel_ned_mps[2]) if alt is not None else 0.0
        cov_v = np.diag([*np.diag(self.ekf.P)[2:4], 0.25])
        # the age of a measured fix: an Eq. 18 propagation between looks does not make it younger
        age = now_s - (self.last_measured_uav_fix_t_s if self.last_measured_uav_fix_t_s is not None else -math.inf)
        hacc = horizontal_accuracy_m(cov2)
        if not isinstance(health_policy, FixHealthPolicy):  # a bare number: the LOST age, the rest defaults
            health_policy = FixHealthPolicy(2.5, 10.0, min(1.0, float(health_policy)), float(health_policy))
        health = health_policy.classify(hacc, age)
        att = self.inputs.get("ATTITUDE")
        # What is the autopilot's own and goes back marked so (shared.mavlink.autopilot_feed.gps_input_fields):
        # the altitude and vertical speed (GLOBAL_POSITION_INT) and the yaw (the EKF's heading follows
        # ATTITUDE.yaw). A velocity whose sigma is still the start's prior is no evidence: unknown.
        echoed = {ECHO_YAW} | ({ECHO_ALT, ECHO_VEL_DOWN} if alt is not None else set())
        vel_known = math.sqrt(max(cov_v[0, 0], cov_v[1, 1])) <= MAX_SIGMA_VEL_MPS
        return PositionEstimate(t_unix_s=t_unix_s, t_boot_us=int(round(now_s * 1e6)), lat_deg=float(lat),
                                lon_deg=float(lon), alt_amsl_m=alt, pos_ned_m=(float(pne[0]), float(pne[1]), down),
                                cov_pos_ned_m2=cov, vel_ned_mps=(float(v[0]), float(v[1]), vd) if vel_known else None,
                                cov_vel_ned_m2ps2=cov_v if vel_known else None, roll_rad=att.roll_rad if att else 0.0,
                                pitch_rad=att.pitch_rad if att else 0.0, yaw_rad=self.ekf.yaw_rad,
                                sigma_yaw_rad=self.ekf.sigma_yaw_rad, health=health, echoed=frozenset(echoed))
