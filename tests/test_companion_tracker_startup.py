"""Issue #21 item 4: tracker start-up. On ArduCopter SITL the tracker went "waiting" ->
"searching: no target yet and no cue" 10 ms after taking control, before the first FOLLOW_TARGET
arrived, and never aimed at it again (17 m median miss on the ground). Now: whenever the
partner's reported position is known and nothing is detected, the gimbal is aimed at it."""

from __future__ import annotations

import math

import numpy as np

from companion.tracking_task import TargetTracker
from shared.estimation.tracking import PiGains, direction_ned
from shared.geometry.camera import CameraIntrinsics
from shared.geometry.rotations import R_ned_from_body_euler


def _tracker():
    intr = CameraIntrinsics.from_hfov(640, 360, math.radians(70))
    return TargetTracker(intr, PiGains(2.0, 0.0), math.radians(60), 0.1)


def _fly(tr, cue_from_s: float, cue, t_end_s: float = 12.0, dt: float = 0.04, cue_until_s: float = 1e9):
    """A yaw/pitch gimbal (earth-frame angles, integrating the rate commands) at 25 Hz; the cue
    (earth-frame yaw, pitch) is given only from ``cue_from_s``. Returns (t, angle to the cue)."""
    yaw, pitch = 0.0, math.radians(-45.0)
    out = []
    for k in range(int(t_end_s / dt)):
        t = k * dt
        R = R_ned_from_body_euler(0.0, pitch, yaw)
        c = cue if cue_from_s <= t <= cue_until_s else None
        cmd = tr.command(t, R, c)
        yaw += cmd.yaw_rate_rad_s * dt
        pitch = min(max(pitch + cmd.pitch_rate_rad_s * dt, -math.pi / 2), math.radians(20))
        err = math.degrees(math.acos(np.clip(np.dot(R[:, 0], direction_ned(*cue)), -1.0, 1.0)))
        out.append((t, err, cmd.state))
    return out


def test_follow_target_arriving_after_the_first_ticks_is_aimed_at():
    tr = _tracker()
    cue = (math.radians(120.0), math.radians(-30.0))  # where FOLLOW_TARGET says the partner is
    run = _fly(tr, 0.5, cue)  # the first 12 ticks have no cue: the tracker starts searching
    assert run[0][2] == "searching"
    assert any("no target yet and no cue" in e for e in tr.events)
    late = [err for t, err, _ in run if t >= 6.0]
    # aimed at it (the old tracker kept sweeping +/- 90 deg around it: never within 1 deg for long)
    assert max(late) < 1.0, max(late)
    assert run[-1][2] == "cued" and any("searching -> cued" in e for e in tr.events)


def test_cue_is_aimed_at_after_a_lost_track_and_search_resumes_when_it_goes():
    tr = _tracker()
    R = R_ned_from_body_euler(0.0, math.radians(-45), 0.0)
    intr = tr.intrinsics
    tr.on_frame(0.0, (intr.cx_px + 20, intr.cy_px), R)
    assert tr.state == "tracking"
    cue = (math.radians(-60.0), math.radians(-40.0))
    run = _fly(tr, 0.0, cue, t_end_s=8.0, cue_until_s=5.0)
    assert any("tracking -> cued" in e for e in tr.events)
    assert max(err for t, err, _ in run if 4.5 <= t <= 5.0) < 1.0
    # the cue gone for longer than the hold: a search (around the last known direction)
    assert run[-1][2] == "searching" and any("cued -> searching" in e for e in tr.events)


def test_a_cue_missing_for_one_tick_does_not_flap():
    tr = _tracker()
    cue = (0.5, -0.6)
    R = R_ned_from_body_euler(0.0, -0.6, 0.5)
    for k in range(50):
        tr.command(k * 0.04, R, cue if k % 10 else None)  # every 10th tick without a cue
    assert tr.state == "cued" and sum("-> cued" in e for e in tr.events) == 1
