"""Progress of the simulator's long steps (the scenario render, the closed loop) on stderr.

On a terminal a tqdm bar; anywhere else (a log, CI, a pipe) one plain line every ``every_s``
seconds of wall time and one at the end, with the amount done, the total, the time so far and an
ETA, so that a 10-minute run says where it is without flooding a log with bar redraws. Nothing
when disabled (``-q``). Progress never touches the work: a run's results do not depend on it.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import TextIO, TypeVar

T = TypeVar("T")

LINE_EVERY_S = 10.0
"""Wall seconds between two progress lines when stderr is not a terminal."""


def duration_text(seconds: float) -> str:
    """``42 s``, ``3 min 05 s``, ``1 h 02 min``: a human-readable wall duration."""
    s = max(0, int(round(seconds)))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


class Progress:
    """``update(done)`` with the amount done so far (in ``unit``: simulated seconds, frames), then
    :meth:`close`. ``tty`` None: a bar when ``file`` is a terminal, else lines."""

    def __init__(self, desc: str, total: float, unit: str, enabled: bool = True, file: TextIO | None = None,
                 every_s: float = LINE_EVERY_S, tty: bool | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.desc, self.total, self.unit, self.enabled = desc, float(total), unit, enabled
        self.file = sys.stderr if file is None else file
        self.every_s, self.clock = every_s, clock
        self.done = 0.0
        self._t0 = clock()
        self._last_line = self._t0
        self._bar = None
        if enabled and (self.file.isatty() if tty is None else tty):
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc=desc, unit=unit, file=self.file)

    def update(self, done: float) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(done - self.done)
        self.done = float(done)
        now = self.clock()
        if self._bar is None and now - self._last_line >= self.every_s:
            self._last_line = now
            self._line(now, final=False)

    def _line(self, now: float, final: bool) -> None:
        elapsed = now - self._t0
        share = self.done / self.total if self.total > 0 else 1.0
        amount = f"{self.done:.0f} / {self.total:.0f} {self.unit} ({100 * share:.0f} %)"
        if final:
            tail = f"done in {duration_text(elapsed)}"
        elif self.done > 0:
            eta_s = elapsed / self.done * (self.total - self.done)
            tail = f"{duration_text(elapsed)} so far, ETA {duration_text(eta_s)}"
        else:
            tail = f"{duration_text(elapsed)} so far"
        print(f"{self.desc}: {amount}, {tail}", file=self.file, flush=True)

    def close(self) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.close()
        else:
            self._line(self.clock(), final=True)
        self.enabled = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def track(items: Iterable[T], desc: str, unit: str, enabled: bool = True, total: int | None = None,
          **kw) -> Iterator[T]:
    """``items`` one by one, with :class:`Progress` counting them (``total`` defaults to ``len``)."""
    items = list(items) if total is None and not hasattr(items, "__len__") else items
    n = len(items) if total is None else total  # type: ignore[arg-type]
    with Progress(desc, n, unit, enabled, **kw) as p:
        for i, item in enumerate(items, 1):
            yield item
            p.update(i)
