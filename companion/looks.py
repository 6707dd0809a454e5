"""The looks: Eq. 16 both ways at each gimbal look, the relative filter's corrections, the UAV EKF's
first-look confirmation, Eq. 18 between looks and the looks' floor. One job, taken out of
:class:`companion.positions.PositionSolver`, which flushes the IMU (:class:`companion.imu_chain.ImuChain`)
before each call.

- ``uav_positions_ground``: the ground vehicle from the UAV's own position, the look and the height
  (:func:`shared.estimation.cross_fix.target_from_uav`), sent as the target's position;
- ``ground_positions_uav``: the UAV from the ground unit's FOLLOW_TARGET, the look and the height
  (:func:`shared.estimation.cross_fix.uav_from_target`), fused into the UAV's EKF.

Every look goes into :class:`shared.estimation.relative_filter.RelativeFilter` (r = p_target - p_UAV,
NED, m). Pure computation on decoded samples; time is the companion clock (s)."""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.height import HeightDisagreement
from companion.roles import GROUND_POSITIONS_UAV
from companion.uav_track import OTHER_VEHICLE, fixes_agree
from shared.estimation.cross_fix import CrossFixNoise, StaleInput, require_fresh, target_from_uav, uav_from_target
from shared.geometry.accuracy import floor_cov_per_axis
from shared.geometry.conversion import NoGroundIntersection
from shared.geometry.geodesy import geodetic_from_ned

log = logging.getLogger("companion.positions")  # the position stages log under one name, as before the split

LOOK_CORRELATION_S = 5.0
"""Averaging time (s) of the Eq. 16 looks' own error (the relative vector's: gimbal angles, height,
detection; the partner's reported position apart), the default of ``noise.look_correlation_s``.
Measured on the real ArduCopter 4.7 SITL flight (:func:`sitl.ardupilot_copter.look_errors` above 6 m,
5 looks/s, servo gimbal, from 40 m and 30 m, 18 runs; median [quartiles] per axis): autocorrelation 0.9
[0.84-0.94] at 0.5 s, 0.64-0.73 [0.48-0.77] at 2 s, 0.1 [-0.15-0.33] at 5 s; averaging time
(:class:`shared.estimation.ins_ekf.CorrelatedStream`'s tau) 3.6-4.0 s [2.4-4.1] over 5 s blocks, 5.5-5.7 s
[3.0-6.9] over 10 s (one run 0.5-0.9 s). The 25 looks of those 5 s share one error: what the UAV EKF
makes of them is never better than one of them (:func:`shared_look_floor_cov_ne_m2`)."""
KEEP_FIXES = 5000
"""At most this many recent fixes are kept (``Looks.fixes``, the aerial records); a fifth of them
goes at once when full."""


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


def append_bounded(items: list, item) -> None:
    """``item`` onto ``items``, the oldest fifth dropped when :data:`KEEP_FIXES` are held."""
    items.append(item)
    if len(items) > KEEP_FIXES:
        del items[:KEEP_FIXES // 5]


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


class Looks:
    """Eq. 16-18 on ``inputs`` (:class:`companion.inputs.VehicleInputs`) in ``frame``
    (:class:`companion.uav_track.LocalFrame`), into ``relative`` and ``track``
    (:class:`companion.uav_track.UavTrack`); ``height``: :class:`companion.height.TargetHeight`;
    ``counts`` / ``once(key, text)``: the owner's counters and log-once."""

    FIRST_LOOK_MAX_GAP_S = 2.0

    def __init__(self, inputs, noise: CrossFixNoise, freshness, target_height_m: float, frame, relative, track,
                 height, counts: dict, once, look_correlation_s: float = LOOK_CORRELATION_S) -> None:
        if not (math.isfinite(look_correlation_s) and look_correlation_s >= 0):
            raise ValueError(f"look_correlation_s must be finite and >= 0, got {look_correlation_s}")
        self.inputs = inputs
        self.noise = noise
        self.fresh = freshness
        self.target_height_m = target_height_m
        self.frame = frame
        self.relative = relative
        self.track = track
        self.height = height
        self.counts = counts
        self._once = once
        self.look_correlation_s = look_correlation_s
        """``noise.look_correlation_s``: the looks' own errors are one error within this time
        (:func:`shared_look_floor_cov_ne_m2`); 0 = white (no floor)."""
        self._own_covs_ne_m2: deque = deque()
        """(t_s, the look's own NE covariance) of the looks fused into the UAV EKF within
        ``look_correlation_s`` of the newest, newest last (older ones are dropped as each arrives)."""
        self._first_look: Fix | None = None
        self.fixes: list[Fix] = []

    def partner_ned_at(self, t_s: float) -> tuple[np.ndarray, object]:
        """The ground unit's reference point (NED) extrapolated to ``t_s`` with its velocity."""
        ft = self.inputs.get("FOLLOW_TARGET")
        p = self.frame.ned(ft.lat_deg, ft.lon_deg, ft.alt_amsl_m)
        dt = t_s - self.inputs.t_rx("FOLLOW_TARGET")
        if ft.vel_ned_mps is not None:
            p = p + np.asarray(ft.vel_ned_mps) * dt
            if ft.acc_ned_mps2 is not None:
                p = p + 0.5 * np.asarray(ft.acc_ned_mps2) * dt * dt
        return p, ft

    def on_look(self, look, role: str, now_s: float) -> Fix | None:
        """Eq. 16 for one detection (``look`` from the tracker) in the direction ``role`` says."""
        self.counts["looks"] += 1
        try:
            require_fresh(look.t_s, self.fresh.attitude_max_age_s, ATTITUDE=self.inputs.t_rx("ATTITUDE"))
            h = self.height.above_target_m(look.t_s)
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
        lat_g, lon_g, _ = geodetic_from_ned(p_ground, self.frame.origin)
        noise = self._noise_with(ft)
        cf = uav_from_target(float(lat_g), float(lon_g), h, ground_alt, look.los_ned, noise)
        p_uav = self.frame.ned(cf.lat_deg, cf.lon_deg, ground_alt + h)
        fix = Fix("uav", look.t_s, p_uav, cf.cov_ne_m2, cf.lat_deg, cf.lon_deg, cf.range_m, h, p_ground)
        if not self._record(fix, p_ground + np.array([0.0, 0.0, -self.target_height_m]) - p_uav) \
                and self.relative.refused_last:
            # the relative filter's gate refused this look (a wrong detection, or the filter about
            # to restart): not a measurement of the UAV either
            self.counts["relative_refused"] = self.counts.get("relative_refused", 0) + 1
            return fix
        ekf = self.track.ekf
        if not ekf.initialised:
            reason = self._confirm_first_look(fix)
            if reason is not None:
                self.counts[reason] += 1
                return fix
            self.track.start(p_uav[:2], self.inputs.get("ATTITUDE").yaw_rad, cf.sigma_horizontal_m, look.t_s)
            log.info("UAV EKF started from two agreeing looks (%.2f s apart)", fix.t_s - self._first_look.t_s)
            self._first_look = None
        else:
            # the frame was taken before the IMU moved the state on to now: compared with where the state
            # says the UAV was then (on ArduCopter SITL the looks were 0.08 s old median, 0.18 s p95, 0.32 s
            # at most, on a quiet machine; fused as current, 1.1 m behind at the GUIDED leg's 5 m/s)
            res = ekf.update_position(p_uav[:2], cf.cov_ne_m2, age_s=self.track.fix_age_s(look.t_s))
            if not res.accepted:
                self.counts["ekf_rejected"] += 1
                log.debug("EKF refused a UAV fix: %s", res.reason)
                return fix
        self.track.fixed(now_s, OTHER_VEHICLE)
        self.counts["uav_fixes"] += 1
        own = self._own_covs_ne_m2
        own.append((fix.t_s, eq16_look_own_cov_ne_m2(cf.cov_ne_m2, noise.sigma_origin_m)))
        while own[0][0] < fix.t_s - self.look_correlation_s:  # older than the floor's window: no longer in it
            own.popleft()
        return fix

    def _confirm_first_look(self, fix: Fix) -> str | None:
        """The UAV EKF never starts from one look: the first is held, the next (within
        ``FIRST_LOOK_MAX_GAP_S``, moved on by the autopilot's velocity) must agree with it
        (:func:`companion.uav_track.fixes_agree`). None = confirmed; else the count's name."""
        first, self._first_look = self._first_look, fix
        if first is None or not 0.0 < fix.t_s - first.t_s <= self.FIRST_LOOK_MAX_GAP_S:
            return "awaiting_confirmation"
        dt = fix.t_s - first.t_s
        gp = self.inputs.get("GLOBAL_POSITION_INT")
        moved = np.zeros(2) if gp is None else np.asarray(gp.vel_ned_mps[:2], float) * dt
        d = fix.pos_ned_m[:2] - first.pos_ned_m[:2] - moved
        S = first.cov_ne_m2 + fix.cov_ne_m2 + np.eye(2) * (2.0 * dt) ** 2  # 2 m/s of velocity error
        if not fixes_agree(d, S):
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
        rel = self.relative
        if rel.t_look_s is None or not rel.confirmed or not self.track.ekf.initialised \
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
        res = self.track.ekf.update_position(p_uav[:2], cov)
        if res.accepted:
            self.counts["propagated_fixes"] += 1
            self.track.fixed(now_s, OTHER_VEHICLE, measured=False)
        return res.accepted

    def _ground_from_uav(self, look, h: float, now_s: float) -> Fix | None:
        require_fresh(look.t_s, self.fresh.position_max_age_s,
                      GLOBAL_POSITION_INT=self.inputs.t_rx("GLOBAL_POSITION_INT"))
        gp = self.inputs.get("GLOBAL_POSITION_INT")
        p_uav = self.frame.ned(gp.lat_deg, gp.lon_deg, gp.alt_amsl_m) + np.asarray(gp.vel_ned_mps) * (
            look.t_s - self.inputs.t_rx("GLOBAL_POSITION_INT"))
        lat_u, lon_u, alt_u = geodetic_from_ned(p_uav, self.frame.origin)
        ground_alt = float(alt_u) - h
        cf = target_from_uav(float(lat_u), float(lon_u), h, ground_alt, look.los_ned, self.noise)
        p_t = self.frame.ned(cf.lat_deg, cf.lon_deg, ground_alt)
        fix = Fix("ground", look.t_s, p_t + np.array([0.0, 0.0, self.target_height_m]), cf.cov_ne_m2, cf.lat_deg,
                  cf.lon_deg, cf.range_m, h, p_uav)
        self._record(fix, p_t - p_uav)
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
        append_bounded(self.fixes, fix)
        return fused

    def restart_floor(self) -> None:
        """The EKF is on the UAV's own fix: the looks' floor starts again with the next look."""
        self._own_covs_ne_m2.clear()

    def floor(self, cov_ne_m2: np.ndarray) -> np.ndarray:
        """While the looks position the UAV, its covariance is never better than what the looks of the
        last ``look_correlation_s`` before the newest are worth together
        (:func:`shared_look_floor_cov_ne_m2`): per axis, the larger of the two variances (as the ground
        unit's floor of the UAV's cross fixes). The partner's own error is added after, by the output
        (:class:`companion.estimates.Estimates`)."""
        own = self._own_covs_ne_m2
        if self.look_correlation_s <= 0 or not own or self.track.last_source != OTHER_VEHICLE:
            return cov_ne_m2
        return floor_cov_per_axis(cov_ne_m2, shared_look_floor_cov_ne_m2([c for _, c in own]))
