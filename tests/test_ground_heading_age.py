"""A reference photo's heading reaches the ground EKF after its frame (the scene stages run beside the IMU),
and the state's yaw is the camera's: a head sweeping at the stops turns it meanwhile. Found on the real
ArduRover in a pair run (2026-12-22): after 50 s of standing sweeps (the heading's sigma 14.6 deg), one
heading-only outcome, fused as if current, set the heading 18 deg off the truth at a claimed 5.6 deg; the rover
drove off 18-20 deg off its course (its sent velocity against the truth) and was 22 m off after 75 m, claiming
6.6 m. What the stages give back is turned by what the INS turned since the frame."""

from __future__ import annotations

import copy
import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from ground.config import load_ground_config  # noqa: E402
from ground.scene_fix import FrameOutcome, StageTimes  # noqa: E402
from tests.test_ground_firmware_rules import NullLink, _imu, _standing_pan  # noqa: E402

PAN_RATE_RAD_S = 0.6  # the harness's sweep: +-60 deg in 7 s, about 0.6 rad/s mid-sweep
LATE_S = 0.5


def _turned_while_late(est, t):
    """A snapshot at a frame, then the head turns for ``LATE_S`` (the scene stages' time)."""
    snap = est.motion_snapshot()
    for _ in range(int(round(LATE_S / 0.1))):
        est.add_imu(_imu(t + 0.005, 20, gyro_z=PAN_RATE_RAD_S), t + 0.1)
        t = round(t + 0.1, 6)
    return snap, t


def test_a_heading_of_an_older_frame_is_turned_by_what_the_gyro_turned_since():
    est, _, t = _standing_pan(follow_gyro=True)
    assert est.confirmed
    snap, t = _turned_while_late(est, t)
    turn = est.ekf.yaw_rad - snap[2]
    assert turn == pytest.approx(PAN_RATE_RAD_S * LATE_S, rel=0.05)  # what the gyro says (0.3 rad)
    true_then = snap[2]  # the photo saw the camera where the state had it at the frame
    sigma = math.radians(6.0)
    h = est.bring_heading_forward((true_then, sigma), snap)
    assert h[0] == pytest.approx(true_then + PAN_RATE_RAD_S * LATE_S, rel=0.05) and h[1] >= sigma
    assert h[1] ** 2 == pytest.approx(sigma ** 2 + est.ekf.sigma_yaw_rad ** 2 - snap[4], rel=1e-9)
    now, old = copy.deepcopy(est), copy.deepcopy(est)
    now.add_heading(*h, key=("SC03", "SC03_N_000.jpg"), now_s=t)
    old.add_heading(true_then, sigma, key=("SC03", "SC03_N_000.jpg"), now_s=t)  # as before: taken as current
    assert now.counts["ref_heading_accepted"] == old.counts["ref_heading_accepted"] == 1
    assert abs(math.degrees(now.ekf.yaw_rad - (true_then + turn))) < 0.1
    assert math.degrees(true_then + turn - old.ekf.yaw_rad) > 5.0  # 8.6 deg pulled back towards the frame's
    # a restart between the frame and now: the two times are not linked, and the heading is not fused
    est.fusion.initialise(np.zeros(2), 1.0, 0.0, 0.1, t, "a restart")
    assert est.bring_heading_forward((true_then, sigma), snap) is None
    assert est.counts["heading_not_brought_forward"] == 1


def test_a_heading_only_outcome_of_the_scene_thread_comes_back_turned():
    """Through :meth:`ground.app.GroundApp._scene_fix` as the scene thread calls it: a heading-only outcome
    of an older frame is fused at the state's time. The fixer is handed the state's heading of now, as
    before: handing it the frame's (the snapshot's) was tried, and in one pair run the start then went 1.9 m
    off claiming 0.66 m (cause not found; not kept)."""
    from ground.app import GroundApp
    from ground.camera import Frame

    est, _, t = _standing_pan(follow_gyro=True)
    seen = []

    class _Fixer:
        counts: dict = {}

        def process(self, frame, origin_for, prior, prior_sigma, heading):
            seen.append(heading)
            return FrameOutcome(None, "no_depth", StageTimes(), heading_only=(snap[2], math.radians(6.0)),
                                reference_key=("SC03", "SC03_N_000.jpg"))

    class _Camera:
        connected = True

        def read(self, timeout_s):
            return None

        def close(self):
            pass

    cfg = load_ground_config(None, ['camera.source="external"', 'partner.connection=""',
                                    "vehicle.ground_alt_amsl_m=10", "ekf.depth_odometry=false"])
    app = GroundApp(cfg, camera=_Camera(), autopilot_link=NullLink(), recogniser=False)
    try:
        app.estimator, app.fixer = est, _Fixer()
        snap, _ = _turned_while_late(est, t)
        yaw_now, sigma_now = est.ekf.yaw_rad, est.ekf.sigma_yaw_rad
        frame = Frame(t, np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.uint16), 0.001, None, ())
        app._scene_fix(frame, t, {}, snap)
        assert seen[0] == pytest.approx((yaw_now, sigma_now))  # now's, 0.3 rad from the frame's
        assert est.counts["heading_brought_forward"] == 1 and est.counts["ref_heading_accepted"] == 1
        assert abs(math.degrees(est.ekf.yaw_rad - yaw_now)) < 0.1
    finally:
        app.close()
