"""To the rover autopilot: GPS_INPUT (ArduPilot GPS1_TYPE = 14), or SET_GPS_GLOBAL_ORIGIN then
VISION_POSITION_ESTIMATE / ODOMETRY (frame 20 / child 12), through the feed both processes share
(:class:`shared.mavlink.autopilot_feed.AutopilotFeed`, the conformance rules), sent with :class:`SafeSender`.

Every field set is checked finite before it reaches the link (no NaN is ever sent); a send that
fails (link down, serial unplugged) is counted and logged once per outage, never raised: the
process keeps estimating and resumes sending when the link is back. The origin is re-announced
when the autopilot reboots (it forgets it).
"""

from __future__ import annotations

import logging
from collections import Counter

from shared.mavlink.autopilot_feed import all_finite

log = logging.getLogger(__name__)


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
            log.info("%s link: sending again", self.name)  # the fault was the ERROR above; this is its end
        self.counts[msg_name] += 1
        return True
