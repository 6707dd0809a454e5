"""UTC for the GPS time we send (GPS_INPUT ``time_week`` / ``time_week_ms`` / ``time_usec``), on the
host's monotonic clock, from the host's wall clock or the autopilot's SYSTEM_TIME.

Why it matters (ArduPilot source, ``libraries/AP_GPS`` and ``libraries/AP_RTC``): a GPS_INPUT
with fix_type >= 3 and ``time_week`` > 0 sets the autopilot's real-time clock (``AP_GPS::
update_instance`` -> ``AP_RTC::set_utc_usec``), and in ArduPilot 4.x that clock never goes
backwards and, armed, is not set again by a GPS: a wrong week from a companion without RTC or NTP
stays in the autopilot (its logs, MAVLink signing) for the flight. ``time_week`` = 0 is how
GPS_INPUT says "no time": ArduPilot then still takes the fix (``state.status`` is ``fix_type``),
skips only the jitter correction of the timestamp (``AP_GPS_MAV.cpp``: ``fix_type >= 3 &&
time_week > 0``) and does not set its clock (``AP_GPS::time_epoch_usec`` returns 0 for week 0).

The rule (:meth:`UtcClock.now_unix_s`, :attr:`UtcClock.source`):

- the host's wall clock is *plausible* when it reads at least ``floor_unix_s`` (the build floor,
  2024-01-01: a board without RTC boots at 1970, or before this software existed);
- the autopilot's SYSTEM_TIME.time_unix_usec is its RTC (set from its GPS; 0 = it does not know
  either; anything before the floor is treated as 0). Each one gives an offset host-monotonic ->
  UTC; the offset kept is the largest of the last ``window`` (transport delay only ever makes
  a sample late, so the largest is the least delayed), re-anchored on a step of more than
  ``jump_s`` (its clock was set);
- host plausible and within ``max_disagreement_s`` of the autopilot's (or the autopilot has no
  time): the host's; host implausible, or plausible but off the autopilot's by more (a
  Raspberry Pi's fake-hwclock restores the last shutdown time: plausible and days wrong): the
  autopilot's; neither: unknown (None), and the sender marks its time fields unknown.

Every change of source is logged once, with why. A wall-clock step of the host (NTP, RTC) of
more than ``jump_s`` is logged, counted (``host_jumps``) and adopted. Never raises on a time value.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque

log = logging.getLogger(__name__)

BUILD_FLOOR_UNIX_S = 1_704_067_200.0
"""2024-01-01T00:00:00Z: a clock before this is not set (this software did not exist)."""


def _fmt_unix(unix_s: float) -> str:
    import datetime

    try:
        return datetime.datetime.fromtimestamp(unix_s, datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
    except (OverflowError, OSError, ValueError):
        return f"{unix_s:.0f} s"


class UtcClock:
    """``clock``: ``monotonic_s()`` and ``unix_s()`` (:class:`shared.mavlink.link.SystemClock`,
    :class:`shared.mavlink.link.SimClock`). Feed it :meth:`on_system_time`; read :meth:`now_unix_s`."""

    def __init__(self, clock, floor_unix_s: float = BUILD_FLOOR_UNIX_S, max_disagreement_s: float = 2.0,
                 jump_s: float = 1.0, window: int = 16, request_every_s: float = 5.0) -> None:
        if not (math.isfinite(floor_unix_s) and max_disagreement_s > 0 and jump_s > 0 and window >= 1):
            raise ValueError("floor_unix_s must be finite, max_disagreement_s / jump_s > 0, window >= 1")
        self.clock = clock
        self.floor_unix_s = float(floor_unix_s)
        self.max_disagreement_s = float(max_disagreement_s)
        self.jump_s = float(jump_s)
        self.request_every_s = float(request_every_s)
        self.host_offset_s: float | None = None
        self.host_jumps = 0
        self.autopilot_jumps = 0
        self.autopilot_samples = 0
        self._ap_offsets: deque = deque(maxlen=window)
        self._ap_last_rx_s: float | None = None
        self._ap_unknown_count = 0
        self._source: str | None = None
        self._last_request_s: float | None = None
        self._lock = threading.RLock()  # SYSTEM_TIME arrives on the link thread, readings are taken on others

    # --- inputs ----------------------------------------------------------------------------------
    def on_system_time(self, unix_s: float | None, t_rx_s: float) -> None:
        """SYSTEM_TIME from the autopilot: its UTC ``unix_s`` (None or 0 = it has none), received at
        ``t_rx_s`` on our monotonic clock. The same sample given twice counts once."""
        with self._lock:
            self._on_system_time(unix_s, t_rx_s)

    def _on_system_time(self, unix_s: float | None, t_rx_s: float) -> None:
        if t_rx_s == self._ap_last_rx_s:
            return
        self._ap_last_rx_s = t_rx_s
        if unix_s is None or not math.isfinite(unix_s) or not math.isfinite(t_rx_s) or unix_s < self.floor_unix_s:
            self._ap_unknown_count += 1
            return
        off = float(unix_s) - float(t_rx_s)
        best = self.autopilot_offset_s
        if best is not None and abs(off - best) > self.jump_s:
            self.autopilot_jumps += 1
            log.warning("autopilot UTC stepped by %.3f s (its clock was set): re-anchored", off - best)
            self._ap_offsets.clear()
        self._ap_offsets.append(off)
        self.autopilot_samples += 1

    def _host_offset(self) -> float | None:
        """host wall clock - host monotonic clock, both read now (a reading asked for another
        monotonic time is that time plus this offset)."""
        try:
            mono, unix = float(self.clock.monotonic_s()), float(self.clock.unix_s())
        except (OSError, OverflowError, ValueError):
            return None
        if not (math.isfinite(unix) and math.isfinite(mono)):
            return None
        off = unix - mono
        if self.host_offset_s is None:
            self.host_offset_s = off
        elif abs(off - self.host_offset_s) > self.jump_s:
            self.host_jumps += 1
            log.warning("host wall clock stepped by %.3f s: GPS time re-anchored", off - self.host_offset_s)
            self.host_offset_s = off
        return self.host_offset_s

    # --- outputs ---------------------------------------------------------------------------------
    @property
    def autopilot_offset_s(self) -> float | None:
        """host monotonic -> the autopilot's UTC (s), None until a SYSTEM_TIME with a UTC arrived."""
        with self._lock:
            return max(self._ap_offsets) if self._ap_offsets else None

    def _select(self, mono_s: float) -> tuple[float | None, str, float | None, float | None]:
        host_off = self._host_offset()
        ap_off = self.autopilot_offset_s
        host = None if host_off is None else mono_s + host_off
        ap = None if ap_off is None else mono_s + ap_off
        host_ok = host is not None and host >= self.floor_unix_s
        if host_ok and (ap is None or abs(host - ap) <= self.max_disagreement_s):
            return host, "host", host, ap
        if ap is not None:
            return ap, "autopilot", host, ap
        return None, "none", host, ap

    def _why(self, source: str, host: float | None, ap: float | None) -> str:
        if source == "host":
            return "the host clock" + ("" if ap is None else " (it agrees with the autopilot's SYSTEM_TIME)")
        host_txt = "nothing" if host is None else _fmt_unix(host)
        floor_txt = _fmt_unix(self.floor_unix_s)
        if source == "autopilot":
            if host is not None and host >= self.floor_unix_s:
                return (f"the autopilot's SYSTEM_TIME: the host clock is {host - ap:+.1f} s off it (no NTP? a "
                        f"restored fake-hwclock?)")
            return f"the autopilot's SYSTEM_TIME: the host clock reads {host_txt}, before {floor_txt} (not set)"
        ap_txt = ("has sent none yet" if self._ap_last_rx_s is None else
                  "says it has none (time_unix_usec 0: no GPS fix since its boot)")
        return (f"nowhere: no UTC, the host clock reads {host_txt} (before {floor_txt}: not set) and the "
                f"autopilot's SYSTEM_TIME {ap_txt}; GPS_INPUT goes out with its time unknown (time_week 0) "
                f"until one of them knows")

    def reading(self, mono_s: float | None = None) -> tuple[float | None, str, str]:
        """(UTC now or None, source ``host`` / ``autopilot`` / ``none``, why) at ``mono_s`` (default now)."""
        mono = float(self.clock.monotonic_s()) if mono_s is None else float(mono_s)
        with self._lock:
            unix, source, host, ap = self._select(mono)
            return unix, source, self._why(source, host, ap)

    def now_unix_s(self, mono_s: float | None = None) -> float | None:
        """UTC (s) now, or None when neither clock knows it; the first reading and every change of
        source is logged with the reason."""
        mono = float(self.clock.monotonic_s()) if mono_s is None else float(mono_s)
        with self._lock:
            unix, source, host, ap = self._select(mono)
            if source != self._source:
                level = logging.INFO if source == "host" else logging.WARNING
                if self._source is None and source == "host":
                    level = logging.DEBUG
                log.log(level, "GPS time from %s", self._why(source, host, ap))
                self._source = source
        return unix

    @property
    def source(self) -> str | None:
        """``host``, ``autopilot`` or ``none`` as of the last :meth:`now_unix_s` (None before)."""
        return self._source

    def autopilot_time_wanted(self, now_s: float) -> bool:
        """True (at most every ``request_every_s``) while no SYSTEM_TIME has arrived for that long:
        time to ask the autopilot for the stream (its UTC also tells a plausible but wrong host
        clock, and it is the only UTC where the host clock is not set)."""
        if self._ap_last_rx_s is not None and now_s - self._ap_last_rx_s < self.request_every_s:
            return False
        if self._last_request_s is not None and now_s - self._last_request_s < self.request_every_s:
            return False
        self._last_request_s = now_s
        return True
