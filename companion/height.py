"""The UAV's height above the ground vehicle's roof marker for Eq. 16 (the range of every look scales
with it): one job, taken out of :class:`companion.positions.PositionSolver`. Each source is used only
when another confirms it; a wrong datum (the ground unit's altitude left at 0 m AMSL) or a rangefinder
seeing a tree is refused, logged once, and no fix is made."""

from __future__ import annotations

from collections.abc import Callable

from shared.estimation.cross_fix import height_above_target_m, require_fresh
from shared.geometry.conversion import NoGroundIntersection
from shared.geometry.rotations import R_ned_from_body_euler


class HeightDisagreement(ValueError):
    """No source confirms the Eq. 16 height above the target: no fix (a wrong datum, e.g. the ground
    unit's altitude left at 0 m AMSL, would scale the range by the error)."""


class TargetHeight:
    """The height sources on :class:`companion.inputs.VehicleInputs` (``inputs``) with their
    ``freshness`` limits; ``target_height_m``: the marker above the ground vehicle's reference point;
    ``max_disagreement_m`` / ``_frac``: how far two sources may differ and still confirm each other
    (``[height]``); ``once(key, text)``: the owner's log-once-and-count."""

    def __init__(self, inputs, freshness, target_height_m: float, max_disagreement_m: float = 5.0,
                 max_disagreement_frac: float = 0.15, once: Callable[[str, str], None] | None = None) -> None:
        self.inputs = inputs
        self.fresh = freshness
        self.target_height_m = target_height_m
        self.max_disagreement_m = max_disagreement_m
        self.max_disagreement_frac = max_disagreement_frac
        self._once = once or (lambda key, text: None)

    def sources_m(self, now_s: float) -> dict[str, float]:
        """The UAV's height above the ground (m) from each fresh source: ``rangefinder`` (downward
        DISTANCE_SENSOR, tilt-corrected), ``datum`` (GLOBAL_POSITION_INT.alt minus FOLLOW_TARGET.alt:
        the ground unit's ``ground_alt_amsl_m``), ``relative_alt`` (GLOBAL_POSITION_INT, above home)."""
        out: dict[str, float] = {}
        att = self.inputs.get("ATTITUDE")
        rng = self.inputs.get("DISTANCE_SENSOR")
        if rng is not None and att is not None and rng.orientation == 25 \
                and self.inputs.age_s("DISTANCE_SENSOR", now_s) <= self.fresh.height_max_age_s:
            R = R_ned_from_body_euler(att.roll_rad, att.pitch_rad, att.yaw_rad)
            out["rangefinder"] = float(height_above_target_m(0.0, 0.0, rng.distance_m, R))
        gp = self.inputs.get("GLOBAL_POSITION_INT")
        if gp is not None and self.inputs.age_s("GLOBAL_POSITION_INT", now_s) <= self.fresh.position_max_age_s:
            out["relative_alt"] = float(gp.relative_alt_m)
            ft = self.inputs.get("FOLLOW_TARGET")
            if ft is not None and self.inputs.age_s("FOLLOW_TARGET", now_s) <= self.fresh.position_max_age_s:
                out["datum"] = float(gp.alt_amsl_m - ft.alt_amsl_m)
        return out

    def above_target_m(self, now_s: float) -> float:
        """UAV height above the target (the marker on the roof): DISTANCE_SENSOR when fresh, else
        our altitude minus the partner's (its datum), each used only when another source confirms
        it (:meth:`sources_m`, within ``max_disagreement_m`` + ``_frac`` of the height). A
        disagreeing source is logged (once per source) and not used; with none confirmed,
        :class:`HeightDisagreement`."""
        src = self.sources_m(now_s)
        if "rangefinder" not in src and "datum" not in src:
            require_fresh(now_s, self.fresh.position_max_age_s, GLOBAL_POSITION_INT=self.inputs.t_rx(
                "GLOBAL_POSITION_INT"), FOLLOW_TARGET=self.inputs.t_rx("FOLLOW_TARGET"))
        h_ground = None
        for name in ("rangefinder", "datum"):
            if name not in src:
                continue
            h = src[name]
            tol = self.max_disagreement_m + self.max_disagreement_frac * abs(h)
            if any(abs(v - h) <= tol for k, v in src.items() if k != name):
                h_ground = h
                break
            others = ", ".join(f"{k} {v:.1f} m" for k, v in src.items() if k != name) or "nothing else"
            hint = " (is the ground unit's vehicle.ground_alt_amsl_m right?)" if name == "datum" else ""
            self._once(f"height_{name}_unconfirmed", f"height from the {name} {h:.1f} m is not confirmed by "
                       f"{others} (tolerance {tol:.1f} m){hint}: not used")
        if h_ground is None:
            raise HeightDisagreement("no height source confirms another: " +
                                     ", ".join(f"{k} {v:.1f} m" for k, v in src.items()))
        h = h_ground - self.target_height_m
        if h <= 0:
            raise NoGroundIntersection(f"UAV {h_ground:.1f} m above the ground is not above the target")
        return h
