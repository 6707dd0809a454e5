"""What the ground estimator's parts report: one counter of what happened (accepted, refused,
skipped, by key), the recent events in words, and a log-once for problems that repeat at the IMU's
rate. One instance, shared by the parts :class:`ground.estimator.GroundEstimator` composes, so
``GroundEstimator.counts`` and ``events`` say everything in one place. No filter, no I/O."""

from __future__ import annotations

import logging
from collections import Counter

from shared.process.log_once import log_once

MAX_EVENTS = 200
"""Events kept (the newest)."""


class Journal:
    """``counts``: what happened, by key; ``events``: the newest :data:`MAX_EVENTS` events in words.
    ``log``: the logger events and first occurrences go to."""

    def __init__(self, log: logging.Logger) -> None:
        self.log = log
        self.counts: Counter = Counter()
        self.events: list[str] = []
        self._logged: set[str] = set()

    def once(self, key: str, text: str, level: int = logging.WARNING) -> None:
        """Count ``key``; log ``text`` the first time only."""
        self.counts[key] += 1
        log_once(self.log, self._logged, key, level, "%s (logged once; counted)", text)

    def event(self, text: str, level: int = logging.WARNING) -> None:
        """Kept in ``events``; logged at ``level`` (INFO for normal events, WARNING for faults)."""
        self.log.log(level, text)
        self.events.append(text)
        del self.events[:-MAX_EVENTS]
