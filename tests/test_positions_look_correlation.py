"""The Eq. 16 looks' own errors are correlated over seconds (measured on the real ArduCopter 4.7 SITL
flight above 6 m, 18 runs: autocorrelation 0.64-0.73 at 2 s, an averaging time of 3.6-4.0 s over 5 s
blocks, 5.5-5.7 s over 10 s; ``sitl.ardupilot_copter.look_errors``):
while they position the UAV, what it claims is never better than the looks of one averaging time together
(``noise.look_correlation_s``), which grows as the look flattens; the EKF still fuses each at its own weight
(issue #21)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import FreshnessConfig, NoiseConfig
from companion.inputs import VehicleInputs
from companion.positions import (
    GROUND_POSITIONS_UAV,
    LOOK_CORRELATION_S,
    PositionSolver,
    eq16_look_own_cov_ne_m2,
    shared_look_floor_cov_ne_m2,
)
from companion.tracking_task import Look
from shared.estimation.cross_fix import CrossFixNoise
from shared.geometry.accuracy import horizontal_accuracy_m
from shared.process.health import FixHealthPolicy
from tests.test_companion_parts import feed_uav, follow_target, wire

DOWN_60 = np.array([math.cos(math.radians(60)), 0.0, math.sin(math.radians(60))])  # 60 deg below, North


def test_the_looks_own_part_and_the_floor_of_one_averaging_time():
    own = np.array([[0.3, 0.05], [0.05, 0.1]])
    assert np.allclose(eq16_look_own_cov_ne_m2(own + np.eye(2) * 0.5 ** 2, 0.5), own)
    # the looks of one averaging time are one look: their mean, not their mean over their number
    assert np.allclose(shared_look_floor_cov_ne_m2([own, 3 * own]), 2 * own)


def test_the_config_key_defaults_to_the_measured_time_and_refuses_nonsense():
    assert NoiseConfig().look_correlation_s == LOOK_CORRELATION_S == 5.0
    assert NoiseConfig(look_correlation_s=0.0).look_correlation_s == 0.0  # white, as before
    for bad in (-1.0, math.nan, 500.0):
        with pytest.raises(ValueError, match="look_correlation_s"):
            NoiseConfig(look_correlation_s=bad)


def _fly_looks(look_correlation_s: float, los_ned=DOWN_60, seconds: float = 10.0, period_s: float = 0.2):
    """A UAV hovering 50 m above the ground vehicle (48.5 m above its roof marker), which stands still: a
    look every ``period_s``, each the same line of sight (one error shared by all, the worst case)."""
    inputs = VehicleInputs(1, 2)
    solver = PositionSolver(inputs, CrossFixNoise(), FreshnessConfig(), target_height_m=1.5,
                            look_correlation_s=look_correlation_s)
    fixes = []
    for k in range(int(round(seconds / period_s)) + 1):
        t = 1.0 + k * period_s
        feed_uav(inputs, t)
        inputs.handle(wire(follow_target(vel=(0.0, 0.0, 0.0)), sysid=2), t)
        fix = solver.on_look(Look(t, (320, 180), los_ned, np.eye(3)), GROUND_POSITIONS_UAV, t)
        assert fix is not None
        fixes.append(fix)
    assert solver.ekf.initialised and solver.counts["uav_fixes"] >= len(fixes) - 2
    est = solver.uav_estimate(t, 1.8e9, FixHealthPolicy(2.5, 10.0, 1.0, 2.0))
    return solver, fixes, horizontal_accuracy_m(est.cov_pos_ned_m2)


def test_looks_that_share_an_error_claim_no_better_than_one_of_them():
    partner_var = CrossFixNoise().sigma_origin_m ** 2
    white, fixes, hacc_white = _fly_looks(0.0)
    correlated, _, hacc = _fly_looks(LOOK_CORRELATION_S)
    own_var = float(np.trace(eq16_look_own_cov_ne_m2(fixes[-1].cov_ne_m2, CrossFixNoise().sigma_origin_m)))
    # the EKF fuses each look at its own weight either way: 50 looks shrink its covariance about 50 times
    for s in (white, correlated):
        assert float(np.trace(s.ekf.cov_position_ne_m2)) < (own_var + 2 * partner_var) / 20
    # white (the key at 0): the claim is the EKF's plus the partner's report, the looks' shared error gone
    assert hacc_white ** 2 < 2 * partner_var + own_var / 10
    # correlated: one look's own error (their common one) plus the partner's report
    assert hacc ** 2 == pytest.approx(2 * partner_var + own_var, rel=0.02)


def test_the_claim_grows_as_the_look_flattens():
    """As in the final descent the look at the roof marker flattens: Eq. 16's sensitivities to the
    height (the cotangent of the depression) and to the pitch grow, so must what the UAV claims (here
    at 60, 30 and 15 deg of depression from 48.5 m above the marker)."""
    claims = []
    for dep_deg in (60.0, 30.0, 15.0):
        d = math.radians(dep_deg)
        _, fixes, hacc = _fly_looks(LOOK_CORRELATION_S, np.array([math.cos(d), 0.0, math.sin(d)]), seconds=3.0)
        own = float(np.trace(eq16_look_own_cov_ne_m2(fixes[-1].cov_ne_m2, CrossFixNoise().sigma_origin_m)))
        assert hacc ** 2 >= own  # never better than one look's own error at this geometry
        claims.append(hacc)
    assert claims[0] < claims[1] < claims[2]
    assert claims[2] > 2.5  # at 15 deg from 48.5 m: a 2-D fix, not a 3-D one EKF3 would take


def test_the_floor_starts_again_after_the_uavs_own_fix():
    solver, _, hacc = _fly_looks(LOOK_CORRELATION_S, seconds=3.0)
    t = 1.0 + 3.0 + 0.6
    feed_uav(solver.inputs, t)
    solver.on_own_position(t)  # the UAV's own receiver is back: the EKF follows it, the looks' floor goes
    cov = solver.ekf.cov_position_ne_m2
    assert np.allclose(solver.shared_look_floor(cov), cov)
    assert float(np.trace(cov)) < hacc ** 2


def test_the_floor_window_holds_every_look_of_a_long_correlation_time():
    """The window is the looks of the last look_correlation_s, however many: 120 s (the config's
    limit) of looks at 5 Hz are 601; a bounded list of 512 (before) silently dropped the oldest."""
    solver, fixes, _ = _fly_looks(120.0, seconds=130.0)
    window = solver.looks._own_covs_ne_m2
    assert window[-1][0] - window[0][0] <= 120.0 and len(window) >= 595, len(window)
    assert window[0][0] >= fixes[-1].t_s - 120.0 - 1e-9  # and nothing older is kept
