"""Who positions whom: ``uav_positions_ground`` while the UAV has its own fix (GPS), else
``ground_positions_uav`` (the ground unit's scene fix, received as FOLLOW_TARGET, positions the UAV),
with hysteresis (:class:`RoleSelector`). Pure: decoded samples in, a role out; time is the companion
clock (s)."""

from __future__ import annotations

import logging

log = logging.getLogger("companion.positions")  # the position stages log under one name, as before the split

UAV_POSITIONS_GROUND = "uav_positions_ground"
GROUND_POSITIONS_UAV = "ground_positions_uav"


class RoleSelector:
    """Hysteresis on the UAV's own fix: bad for ``lost_s`` -> the ground positions the UAV; good for
    ``back_s`` -> the UAV positions the ground again. ``forced`` pins one role. Every switch is
    logged with its reason."""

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
