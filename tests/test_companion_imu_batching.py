"""Issue #25: the companion integrates IMU samples and predicts its filters once per
``PositionSolver.imu_predict_period_s`` instead of at every sample. Replays of the simulator
recording: a period shorter than the IMU's gives exactly the per-sample path's state; the default
period stays within a small fraction of the EKF's own-position noise (1 m) of it."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

import companion.positions as positions
from sitl.replay import run_replay

SIM = Path(__file__).resolve().parent / "data" / "sim_uav_12s.tlog"


def _final_state(period_s: float, monkeypatch) -> tuple[np.ndarray, dict]:
    monkeypatch.setattr(positions.PositionSolver, "imu_predict_period_s", period_s)
    s = run_replay(SIM, "companion", None)
    sol = s.process.app.solver
    assert sol.ekf.initialised
    return np.array(sol.ekf.position_ne_m, float), dict(s.process_sent)


@pytest.fixture(scope="module")
def legacy():
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # the replay's INFO lines, for this fixture only
    mp = pytest.MonkeyPatch()
    try:
        return _final_state(0.0, mp)
    finally:
        mp.undo()
        root.setLevel(level)  # left at ERROR it hid every later test's warnings from caplog


def test_period_below_the_imu_rate_is_the_per_sample_path(legacy, monkeypatch):
    pos, sent = _final_state(0.001, monkeypatch)
    np.testing.assert_array_equal(pos, legacy[0])
    assert sent == legacy[1]


def test_default_period_keeps_the_estimate(legacy, monkeypatch):
    assert positions.PositionSolver.imu_predict_period_s > 0.0
    pos, sent = _final_state(positions.PositionSolver.imu_predict_period_s, monkeypatch)
    assert np.linalg.norm(pos - legacy[0]) < 0.3  # measured 0.16 m at 0.05 s (12 s, EKF on 1 m own fixes)
    assert sent == legacy[1]  # the same messages out, in the same numbers
