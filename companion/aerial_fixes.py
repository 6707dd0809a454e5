"""Aerial-sign fixes (Eq. 9-10, source ``aerial_signs``): the Eq. 10 range of each recognised sign
below (:mod:`shared.geometry.aerial_ranging`), gated against the autopilot's height and fused into
the UAV's EKF while the ground positions the UAV. One job, taken out of
:class:`companion.positions.PositionSolver`, which flushes the IMU before each call. Pure computation
on decoded samples; time is the companion clock (s)."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from companion.looks import append_bounded
from companion.roles import GROUND_POSITIONS_UAV
from companion.uav_track import AERIAL_SIGNS, fixes_agree
from shared.geometry import aerial_ranging as ar
from shared.geometry.geodesy import ned_from_enu, ned_from_geodetic
from shared.geometry.motion_models import carry_position

log = logging.getLogger("companion.positions")  # the position stages log under one name, as before the split

AERIAL_CONFIRM_MAX_GAP_S = 5.0
"""The second aerial fix that starts the EKF must come within this time of the first (s)."""
COUNTS = ("frames", "signs", "fixes", "fused", "no_solution", "stale", "sigma_too_large", "altitude_gate",
          "ekf_rejected", "not_needed", "no_origin")
"""The counters of ``AerialFusion.counts``: frames and signs seen, fixes made and fused, and each refusal."""
MAX_LAG_S = 3.0
"""A fix up to this old (frame time to now, s) is brought to now with the UAV's velocity."""


@dataclass(frozen=True)
class AerialFixRecord:
    """One aerial-sign fix (:class:`shared.geometry.aerial_ranging.AerialFix`) at frame time ``t_s``, the
    sign's id, whether it was fused, and why not (a gate's name) when not."""

    t_s: float
    fix: object
    feature_id: str
    fused: bool
    reason: str


class AerialFusion:
    """Aerial signs on ``inputs`` (:class:`companion.inputs.VehicleInputs`) in ``frame``
    (:class:`companion.uav_track.LocalFrame`) into ``track`` (:class:`companion.uav_track.UavTrack`);
    ``once(key, text)``: the owner's log-once-and-count."""

    def __init__(self, inputs, freshness, frame, track, once) -> None:
        self.inputs = inputs
        self.fresh = freshness
        self.frame = frame
        self.track = track
        self._once = once
        self.counts = dict.fromkeys(COUNTS, 0)
        self.fixes: list[AerialFixRecord] = []
        self._pending = None

    def on_aerial(self, measurement, R_ned_from_cam: np.ndarray | None, intrinsics, noise: ar.AerialNoise, role: str,
                  now_s: float, max_sigma_m: float = 5.0, altitude_gate_m: float = 5.0,
                  min_depression_rad: float = math.radians(2.0), min_facing_cos: float = 0.25) -> list:
        """Aerial-sign fixes of one frame (:class:`companion.aerial_task.AerialMeasurement`): per
        sign, the Eq. 10 range from its outline (foreshortening from its stored normal), the ray
        (Eq. 13-15, the gimbal attitude at the frame's time ``R_ned_from_cam``), camera = sign -
        z * ray. Fused into the UAV's EKF (chi-square gated) while the ground positions the UAV
        (``role``), after the gates: horizontal 1-sigma <= ``max_sigma_m``, height within
        ``altitude_gate_m`` (or 3 sigma) of the autopilot's. Every fix is recorded in
        ``fixes`` (with whether it was fused); every refusal is counted in ``counts``."""
        c = self.counts
        c["frames"] += 1
        out = []
        if not measurement.signs:
            return out
        if R_ned_from_cam is None:
            c["stale"] += len(measurement.signs)
            self._once("aerial_stale", "gimbal attitude stale at an aerial frame: no aerial-sign fix")
            return out
        if self.frame.origin is None:  # the local frame's tangent point only: the first sign will do
            s0 = measurement.signs[0]
            self.frame.ensure_origin(s0.lat_deg, s0.lon_deg, s0.alt_m)
        for sign in measurement.signs:
            c["signs"] += 1
            try:
                normal = None if sign.normal_enu is None else ned_from_enu(np.asarray(sign.normal_enu, float))
                rng = ar.aerial_range_m_from_outline(sign.outline_px, intrinsics, R_ned_from_cam, sign.width_m,
                                                     sign.height_m, normal, min_depression_rad, min_facing_cos)
                p_sign = ned_from_geodetic(sign.lat_deg, sign.lon_deg, sign.alt_m, self.frame.origin)
                fix = ar.uav_camera_from_sign(p_sign, rng, noise, intrinsics, sign.feature_id)
            except (ar.NoAerialSolution, ValueError) as exc:
                c["no_solution"] += 1
                log.debug("aerial sign %s: no fix (%s)", sign.feature_id, exc)
                continue
            c["fixes"] += 1
            reason = self._gate(fix, measurement.t_frame_s, max_sigma_m, altitude_gate_m)
            if reason is None and role != GROUND_POSITIONS_UAV:
                reason = "not_needed"  # the UAV has its own fix: recorded, not fused
            if reason is None:
                reason = self._fuse(fix, measurement.t_frame_s, now_s)
            if reason is None:
                rec = AerialFixRecord(measurement.t_frame_s, fix, sign.feature_id, True, "")
                c["fused"] += 1
            else:
                c[reason] = c.get(reason, 0) + 1
                rec = AerialFixRecord(measurement.t_frame_s, fix, sign.feature_id, False, reason)
            append_bounded(self.fixes, rec)
            out.append(rec)
        return out

    def _gate(self, fix, t_s: float, max_sigma_m: float, altitude_gate_m: float) -> str | None:
        if not fix.sigma_horizontal_m <= max_sigma_m:
            return "sigma_too_large"
        gp = self.inputs.get("GLOBAL_POSITION_INT")
        if gp is not None and self.inputs.age_s("GLOBAL_POSITION_INT", t_s) is not None \
                and abs(self.inputs.age_s("GLOBAL_POSITION_INT", t_s)) <= self.fresh.position_max_age_s:
            down_ap = self.frame.origin.alt_m - gp.alt_amsl_m
            gate = max(altitude_gate_m, 3.0 * math.sqrt(max(float(fix.cov_ned_m2[2, 2]), 0.0)))
            if abs(float(fix.camera_ned_m[2]) - down_ap) > gate:
                return "altitude_gate"
        return None

    def _fuse(self, fix, t_s: float, now_s: float) -> str | None:
        cov = fix.cov_ned_m2[:2, :2]
        ekf = self.track.ekf
        if not ekf.initialised:
            # No estimate yet: one fix is not trusted alone (a wrong recognition would start the
            # filter wrong); a second, independent one within 5 s must agree.
            att = self.inputs.get("ATTITUDE")
            if att is None:
                return "no_solution"
            pend = self._pending
            self._pending = (t_s, fix)
            if pend is None or t_s - pend[0] > AERIAL_CONFIRM_MAX_GAP_S or t_s <= pend[0]:
                return "awaiting_confirmation"
            d = fix.camera_ned_m[:2] - pend[1].camera_ned_m[:2]
            if not fixes_agree(d, cov + pend[1].cov_ned_m2[:2, :2]):
                return "unconfirmed"
            self.track.start(fix.camera_ned_m[:2], att.yaw_rad, fix.sigma_horizontal_m)
        else:
            # the frame is older than the state (recognition runs on its own thread, ~1 frame/s):
            # bring the fix to now with the UAV's velocity, and say how uncertain that is
            pos = fix.camera_ned_m[:2]
            lag_s = now_s - t_s
            if 0.0 < lag_s <= MAX_LAG_S:
                pos, cov = carry_position(pos, cov, ekf.velocity_ne_mps, ekf.P[2:4, 2:4], lag_s)
            res = ekf.update_position(pos, cov)
            if not res.accepted:
                log.debug("EKF refused an aerial-sign fix: %s", res.reason)
                return "ekf_rejected"
        self.track.fixed(now_s, AERIAL_SIGNS)
        return None
