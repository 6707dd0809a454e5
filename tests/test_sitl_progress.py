"""Progress of the long simulator steps (issue #24: the demo said nothing for 10 minutes in a log):
a line every few wall seconds with done / total and an ETA, never a flood, nothing when quiet."""

from __future__ import annotations

import io

from sitl.progress import Progress, duration_text, track


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_lines_every_few_seconds_with_the_eta_and_one_at_the_end():
    clock, out = _Clock(), io.StringIO()
    p = Progress("closed loop", 120, "sim s", file=out, every_s=10.0, tty=False, clock=clock)
    for sim_s in range(1, 121):  # 1 simulated second per 0.5 wall s: 60 s of wall time
        clock.t += 0.5
        p.update(sim_s)
    p.close()
    p.close()  # a second close says nothing more
    lines = out.getvalue().splitlines()
    assert len(lines) == 6 + 1  # at 10, 20 ... 60 s of wall time (the last one at 120 / 120), then the end
    assert lines[0] == "closed loop: 20 / 120 sim s (17 %), 10 s so far, ETA 50 s"
    assert lines[2] == "closed loop: 60 / 120 sim s (50 %), 30 s so far, ETA 30 s"
    assert lines[-1] == "closed loop: 120 / 120 sim s (100 %), done in 1 min 00 s"


def test_quiet_says_nothing_and_a_terminal_gets_a_bar_not_lines():
    clock, out = _Clock(), io.StringIO()
    p = Progress("closed loop", 10, "sim s", enabled=False, file=out, tty=False, clock=clock)
    for i in range(10):
        clock.t += 100
        p.update(i + 1)
    p.close()
    assert out.getvalue() == ""
    bar = io.StringIO()
    with Progress("render", 3, "frames", file=bar, tty=True, every_s=0.0, clock=clock) as p:
        p.update(3)
    assert "render" in bar.getvalue() and "frames" in bar.getvalue() and "ETA" not in bar.getvalue()


def test_track_counts_items_and_durations_read_well():
    clock, out = _Clock(), io.StringIO()
    seen = []
    for item in track(iter("abcd"), "scenario render: survey", "views", file=out, tty=False, every_s=1.0,
                      clock=clock):
        clock.t += 0.6
        seen.append(item)
    assert seen == list("abcd")
    assert out.getvalue().splitlines() == [
        "scenario render: survey: 2 / 4 views (50 %), 1 s so far, ETA 1 s",
        "scenario render: survey: 4 / 4 views (100 %), 2 s so far, ETA 0 s",
        "scenario render: survey: 4 / 4 views (100 %), done in 2 s"]
    assert [duration_text(s) for s in (0.4, 59.6, 185, 3725)] == ["0 s", "1 min 00 s", "3 min 05 s", "1 h 02 min"]
