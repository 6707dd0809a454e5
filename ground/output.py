"""To the rover autopilot: GPS_INPUT (ArduPilot GPS1_TYPE = 14), or SET_GPS_GLOBAL_ORIGIN then
VISION_POSITION_ESTIMATE / ODOMETRY (frame 20 / child 12), built by :mod:`shared.autopilot_feed`
(the conformance rules), plus HEARTBEAT as an onboard controller at 1 Hz.

Every field set is checked finite before it reaches the link (no NaN is ever sent); a send that
fails (link down, serial unplugged) is counted and logged once per outage, never raised: the
process keeps estimating and resumes sending when the link is back. The origin is re-announced
when the autopilot reboots (it forgets it).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Callable

from shared.autopilot_feed import (
    GpsInputConfig,
    PositionEstimate,
    gps_input_fields,
    odometry_fields,
    set_gps_global_origin_fields,
    vision_position_estimate_fields,
)

log = logging.getLogger(__name__)


def all_finite(fields: dict) -> bool:
    for v in fields.values():
        for x in v if isinstance(v, (list, tuple)) else [v]:
            if isinstance(x, float) and not math.isfinite(x):
                return False
    return True


class SafeSender:
    """``send(name, fields)`` that never raises: non-finite field sets refused, link errors
    counted (``failed``) and logged once per outage."""

    def __init__(self, link, name: str) -> None:
        self.link = link
        self.name = name
        self.counts: Counter = Counter()
        self._down = False

    def __call__(self, msg_name: str, fields: dict) -> bool:
        if not all_finite(fields):
            self.counts["refused_nonfinite"] += 1
            log.error("%s: %s with a non-finite field not sent: %s", self.name, msg_name, fields)
            return False
        try:
            self.link.send(msg_name, **fields)
        except (OSError, ConnectionError, ValueError) as exc:
            self.counts["failed"] += 1
            if not self._down:
                self._down = True
                log.error("%s link: send failed (%s); estimates continue, retrying every message", self.name, exc)
            return False
        if self._down:
            self._down = False
            log.warning("%s link: sending again", self.name)
        self.counts[msg_name] += 1
        return True


class AutopilotOutput:
    """One estimate per call of :meth:`publish` in the configured mode."""

    def __init__(self, send: Callable[[str, dict], bool], mode: str, target_system: int,
                 satellites_visible: int = 10) -> None:
        self._send = send
        self.mode = mode
        self.target_system = target_system
        self.gps_config = GpsInputConfig(satellites_visible=satellites_visible)
        self.origin_sent = False
        self.sent = 0

    def autopilot_rebooted(self) -> None:
        """Its EKF has no origin any more: announce it again before the next estimate."""
        self.origin_sent = False

    def publish(self, est: PositionEstimate, origin, reset_counter: int) -> None:
        if self.mode == "none":
            return
        if self.mode == "gps_input":
            if self._send("GPS_INPUT", gps_input_fields(est, self.gps_config)):
                self.sent += 1
            return
        if not self.origin_sent:
            self.origin_sent = self._send("SET_GPS_GLOBAL_ORIGIN", set_gps_global_origin_fields(
                self.target_system, origin.lat_deg, origin.lon_deg, origin.alt_m, est.t_boot_us))
            if not self.origin_sent:
                return
        if self.mode == "odometry" and est.vel_ned_mps is not None:
            ok = self._send("ODOMETRY", odometry_fields(est, reset_counter))
        else:
            ok = self._send("VISION_POSITION_ESTIMATE", vision_position_estimate_fields(est, reset_counter))
        self.sent += int(ok)
