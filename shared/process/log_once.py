"""Say a repeated problem once: the first time a key is seen it is logged, later times only counted
by the caller. Used where one bad input can arrive at 50 Hz (a refused message, a skipped output,
a dropped sample) and a log line per occurrence would bury everything else. Standard library only.
"""

from __future__ import annotations

import logging
from collections.abc import Hashable


def log_once(logger: logging.Logger, seen: set, key: Hashable, level: int, msg: str, *args) -> bool:
    """Log ``msg % args`` on ``logger`` at ``level`` the first time ``key`` is not in ``seen`` (and
    add it); nothing on later calls with the same key. Returns whether it logged. The record names
    the caller's line, as if the caller had logged it."""
    if key in seen:
        return False
    seen.add(key)
    logger.log(level, msg, *args, stacklevel=2)
    return True
