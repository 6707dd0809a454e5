"""Health reporting both processes share: a status line at a fixed rate for the log, and the same
facts to the autopilot's ground station as NAMED_VALUE_FLOAT (numbers) and STATUSTEXT (changes),
so an operator sees why a fix is degraded.

Pure: builds field dicts for :meth:`shared.mavlink.link.MavLink.send`; the caller sends them.

NAMED_VALUE_FLOAT names (10 characters at most, MAVLink's limit):

| name | value |
|---|---|
| ``SF_SRC`` | fix source: 0 none, 1 own scene fix, 2 other vehicle, 3 coasting, 4 aerial signs (:data:`SOURCE_CODES`) |
| ``SF_SIGH`` | 1-sigma horizontal position error (m) of what is sent, -1 when nothing is sent |
| ``SF_AGE`` | seconds since the last accepted measurement (scene fix or partner), -1 never |
| ``SF_APAGE`` | seconds since the autopilot's last heartbeat, -1 never |
| ``SF_PTAGE`` | seconds since the partner vehicle's last message, -1 never |
| ``SF_DROP`` | input messages dropped at the boundary (invalid, rejected, foreign) since start |
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from shared.mavlink.autopilot_feed import FixHealth

SOURCE_CODES = {"none": 0, "own_fix": 1, "other_vehicle": 2, "coasting": 3, "aerial_signs": 4}
MAV_SEVERITY = {"error": 3, "warning": 4, "notice": 5, "info": 6}
STATUSTEXT_MAX = 50


EKF3_HDOP_GATE = 2.5
"""ArduPilot EKF3's GPS check refuses an HDOP above 2.5 (EK3_CHECK_SCALE 100 %) before it starts
using a GPS; with GPS_INPUT's HDOP = DRMS / 1 m (``GpsInputConfig.uere_m``) a 3-D fix must claim at
most this DRMS to be taken up. Once in use, EKF3 keeps a 3-D fix of any stated accuracy (measured on
4.7 SITL, :mod:`sitl.firmware_rules`): so we do not send one we would not stand behind."""


@dataclass(frozen=True)
class FixHealthPolicy:
    """One rule for what both processes tell their autopilot (GPS_INPUT fix_type): HEALTHY (3-D) when
    the horizontal accuracy (DRMS) is within ``healthy_max_hacc_m``, a measured fix is at most
    ``healthy_max_fix_age_s`` old and the process's own conditions hold (``trusted``: IMU flowing,
    heading known, start confirmed ...); DEGRADED (2-D: ArduPilot does not fuse it) up to
    ``lost_max_hacc_m`` and ``lost_max_fix_age_s``; LOST beyond. The fix age is that of a
    *measurement* (a scene fix, a look at the other vehicle, an aerial sign): a position propagated
    from an old one does not make it younger."""

    healthy_max_hacc_m: float = EKF3_HDOP_GATE
    lost_max_hacc_m: float = 10.0
    healthy_max_fix_age_s: float = 10.0
    lost_max_fix_age_s: float = math.inf

    def __post_init__(self) -> None:
        for name in ("healthy_max_hacc_m", "lost_max_hacc_m", "healthy_max_fix_age_s", "lost_max_fix_age_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not math.isnan(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if self.healthy_max_hacc_m > 5.0:
            raise ValueError(f"healthy_max_hacc_m must be <= 5 m (EKF3's HDOP gate is {EKF3_HDOP_GATE}: a 3-D fix "
                             f"must be one the autopilot would believe), got {self.healthy_max_hacc_m}")
        if self.lost_max_hacc_m <= self.healthy_max_hacc_m:
            raise ValueError("lost_max_hacc_m must be > healthy_max_hacc_m")
        if self.lost_max_fix_age_s < self.healthy_max_fix_age_s:
            raise ValueError("lost_max_fix_age_s must be >= healthy_max_fix_age_s")

    def classify(self, hacc_m: float, fix_age_s: float, trusted: bool = True) -> FixHealth:
        """The fix type for an estimate of DRMS ``hacc_m`` whose last measurement is ``fix_age_s`` old
        (inf: never, which is LOST unless ``lost_max_fix_age_s`` is inf too; a NaN accuracy is LOST)."""
        if not (hacc_m <= self.lost_max_hacc_m and fix_age_s <= self.lost_max_fix_age_s):
            return FixHealth.LOST
        if trusted and hacc_m <= self.healthy_max_hacc_m and fix_age_s <= self.healthy_max_fix_age_s:
            return FixHealth.HEALTHY
        return FixHealth.DEGRADED


@dataclass(frozen=True)
class HealthSnapshot:
    """What a process knows about itself at ``t_s`` (monotonic)."""

    process: str
    t_s: float
    source: str
    sigma_h_m: float | None
    last_measurement_age_s: float | None
    autopilot_age_s: float | None
    partner_age_s: float | None
    dropped: int = 0
    counters: dict = field(default_factory=dict)
    reason: str = ""
    """Why the fix is what it is (``no scene match: below threshold``), empty when healthy."""

    def __post_init__(self) -> None:
        if self.source not in SOURCE_CODES:
            raise ValueError(f"source must be one of {sorted(SOURCE_CODES)}, got {self.source!r}")


def _age(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}s"


def status_line(h: HealthSnapshot) -> str:
    """One log line: ``ground src=own_fix sig=0.82m meas=0.3s ap=0.1s partner=0.2s drop=0 [rx ...] (reason)``."""
    sig = "-" if h.sigma_h_m is None else f"{h.sigma_h_m:.2f}m"
    extra = " ".join(f"{k}={v}" for k, v in sorted(h.counters.items()))
    line = (f"{h.process} src={h.source} sig={sig} meas={_age(h.last_measurement_age_s)} "
            f"ap={_age(h.autopilot_age_s)} partner={_age(h.partner_age_s)} drop={h.dropped}")
    if extra:
        line += f" {extra}"
    if h.reason:
        line += f" ({h.reason})"
    return line


def _finite_or(x: float | None, default: float = -1.0) -> float:
    return default if x is None or not math.isfinite(x) else float(x)


def named_value_floats(h: HealthSnapshot, t_boot_ms: int) -> list[dict]:
    """NAMED_VALUE_FLOAT field dicts (``time_boot_ms``, ``name`` bytes, ``value``): never NaN."""
    values = {
        "SF_SRC": float(SOURCE_CODES[h.source]),
        "SF_SIGH": _finite_or(h.sigma_h_m),
        "SF_AGE": _finite_or(h.last_measurement_age_s),
        "SF_APAGE": _finite_or(h.autopilot_age_s),
        "SF_PTAGE": _finite_or(h.partner_age_s),
        "SF_DROP": float(h.dropped),
    }
    return [{"time_boot_ms": int(t_boot_ms) & 0xFFFFFFFF, "name": k.encode(), "value": v} for k, v in values.items()]


def statustext(text: str, severity: str = "info") -> dict:
    """STATUSTEXT fields, the text cut to MAVLink's 50 characters (ASCII)."""
    raw = text.encode("ascii", "replace")[:STATUSTEXT_MAX]
    return {"severity": MAV_SEVERITY[severity], "text": raw, "id": 0, "chunk_seq": 0}


class HealthReporter:
    """Decides what to emit when: every ``period_s`` a status line and the NAMED_VALUE_FLOATs;
    a STATUSTEXT when the fix source changes (at most one per ``min_text_interval_s``; the newest
    change is sent when the interval has passed)."""

    def __init__(self, period_s: float = 1.0, min_text_interval_s: float = 2.0) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.period_s = period_s
        self.min_text_interval_s = min_text_interval_s
        self._next_s: float | None = None
        self._last_source: str | None = None
        self._pending_text: dict | None = None
        self._last_text_s = -math.inf

    def update(self, h: HealthSnapshot, t_boot_ms: int) -> tuple[str | None, list[dict], dict | None]:
        """-> (status line or None, NAMED_VALUE_FLOAT fields list, STATUSTEXT fields or None)."""
        line, nvf, text = None, [], None
        if self._last_source is not None and h.source != self._last_source:
            severity = "warning" if h.source in ("none", "coasting") else "info"
            msg = f"scenefix {h.process}: {self._last_source}->{h.source}"
            if h.reason:
                msg += f" {h.reason}"
            self._pending_text = statustext(msg, severity)
        self._last_source = h.source
        if self._pending_text is not None and h.t_s - self._last_text_s >= self.min_text_interval_s:
            text, self._pending_text, self._last_text_s = self._pending_text, None, h.t_s
        if self._next_s is None or h.t_s + 1e-9 >= self._next_s:
            self._next_s = h.t_s + self.period_s if self._next_s is None else max(self._next_s + self.period_s, h.t_s)
            line, nvf = status_line(h), named_value_floats(h, t_boot_ms)
        return line, nvf, text
