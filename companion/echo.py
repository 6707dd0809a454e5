"""Our own GPS_INPUT coming back as the UAV's "GPS".

ArduPilot takes GPS_INPUT as a GPS instance of type 14 (GPS1) and then reports exactly what we sent
in GPS_RAW_INT (measured on ArduPilot 4.7 SITL, ``../shared/docs/MAVLINK.md``): position, fix type,
satellites. Taken for the UAV's own receiver, that echo would make the companion believe its GPS is
back, fuse GLOBAL_POSITION_INT (derived from our own feed) and hand it to the ground unit as an
independent fix. :class:`EchoDetector` keeps what we sent (:meth:`wrap` around the feed's sender)
and recognises an own-fix report at the position of a GPS_INPUT sent within ``window_s`` before it,
within ``tolerance_m`` (the echo is bit-exact in degE7; an independent receiver lands there only by
chance, and then one sample is skipped, no harm done).
"""

from __future__ import annotations

import math
from collections import deque

from shared.geometry.geodesy import GeodeticOrigin, ned_from_geodetic

__all__ = ["EchoDetector"]


class EchoDetector:
    """What we sent as GPS_INPUT (companion clock, degE7) and whether a report equals one of them."""

    def __init__(self, tolerance_m: float = 0.05, window_s: float = 2.0, max_kept: int = 256) -> None:
        self.tolerance_m = tolerance_m
        self.window_s = window_s
        self.sent: deque = deque(maxlen=max_kept)  # (t_s, lat_degE7, lon_degE7)
        self.echoes = 0
        self.independent = 0

    def record(self, t_s: float, lat_degE7: int, lon_degE7: int) -> None:
        self.sent.append((t_s, int(lat_degE7), int(lon_degE7)))

    def wrap(self, send, clock):
        """``send(name, fields)`` that also records every GPS_INPUT (at ``clock.monotonic_s()``)."""

        def sender(name: str, fields: dict):
            if name == "GPS_INPUT" and int(fields.get("fix_type", 0)) >= 2:
                self.record(clock.monotonic_s(), fields["lat"], fields["lon"])
            return send(name, fields)

        return sender

    def distance_to_sent_m(self, lat_degE7: int, lon_degE7: int, now_s: float) -> float | None:
        """Horizontal distance (m) to the nearest GPS_INPUT sent in the last ``window_s``; None: none sent."""
        best = None
        here = GeodeticOrigin(lat_degE7 * 1e-7, lon_degE7 * 1e-7, 0.0)
        for t, la, lo in self.sent:
            if not 0.0 <= now_s - t <= self.window_s:
                continue
            d_ned = ned_from_geodetic(la * 1e-7, lo * 1e-7, 0.0, here)
            d = math.hypot(float(d_ned[0]), float(d_ned[1]))
            best = d if best is None else min(best, d)
        return best

    def is_echo(self, lat_degE7: int, lon_degE7: int, now_s: float) -> bool:
        """True when the report is at a position we sent ourselves (counted in ``echoes``)."""
        d = self.distance_to_sent_m(lat_degE7, lon_degE7, now_s)
        if d is not None and d <= self.tolerance_m:
            self.echoes += 1
            return True
        self.independent += 1
        return False
