"""Eq. 4 (scene score), its weights and priority gates: tables and properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared.scenedb.scoring import (
    PAPER_SCORING,
    ScoringConfig,
    feature_thresholds_pct,
    feature_weights,
    match_rates_pct,
    rank_value,
    scene_score,
)


def test_weights_table():
    # w_i = 1 + 0.1 (n - i): the last feature weighs 1, each higher priority 0.1 more.
    np.testing.assert_allclose(feature_weights(5), [1.4, 1.3, 1.2, 1.1, 1.0])
    np.testing.assert_allclose(feature_weights(1), [1.0])
    np.testing.assert_allclose(feature_weights(3, weight_step=0.5), [2.0, 1.5, 1.0])
    assert feature_weights(0).size == 0


def test_thresholds_table():
    # The paper: threshold_k = 90 - 7.5 (k - 1), floor 60 (reached at k = 5).
    np.testing.assert_allclose(feature_thresholds_pct(7, PAPER_SCORING), [90, 82.5, 75, 67.5, 60, 60, 60])
    # scenefix's defaults (tuned on simulator views): 70 - 7.5 (k - 1), floor 50.
    np.testing.assert_allclose(feature_thresholds_pct(5), [70, 62.5, 55, 50, 50])
    cfg = ScoringConfig(threshold_top_pct=80, threshold_step_pct=10, threshold_floor_pct=65)
    np.testing.assert_allclose(feature_thresholds_pct(3, cfg), [80, 70, 65])


def test_rates_both_bases():
    np.testing.assert_allclose(match_rates_pct([9, 0], [10, 0], [100, 50], "matches"), [90.0, 0.0])
    np.testing.assert_allclose(match_rates_pct([9, 0], [10, 0], [100, 50], "keypoints"), [9.0, 0.0])
    with pytest.raises(ValueError):
        match_rates_pct([1], [1], [1], "bogus")


def test_scene_score_gates_and_eq4():
    # Feature 1: 95/100 matches verified (95 % >= 90) -> in; feature 2: 40/50 (80 % < 82.5) -> out;
    # feature 3: 30/40 (75 % >= 75) -> in. beta = 1000 keypoints.
    s = scene_score([95, 40, 30], [100, 50, 40], [300, 200, 100], 1000, PAPER_SCORING)
    np.testing.assert_array_equal(s.passed, [True, False, True])
    assert s.score == pytest.approx((1.2 * 95 + 1.0 * 30) / 1000)
    assert s.weighted_inliers == pytest.approx(1.2 * 95 + 1.0 * 30)
    assert rank_value(s, PAPER_SCORING) == s.score
    assert rank_value(s) == s.weighted_inliers
    np.testing.assert_allclose(s.rates_pct, [95, 80, 75])
    assert s.any_passed


def test_min_inliers_blocks_tiny_lucky_sets():
    # 5 of 5 matches verified is 100 %, but 5 < min_inliers: a wrong scene must not pass.
    s = scene_score([5], [5], [500], 500)
    assert not s.any_passed and s.score == 0.0
    s = scene_score([5], [5], [500], 500, ScoringConfig(min_inliers=5, min_inlier_fraction=0.0))
    assert s.any_passed
    # A big feature needs more: 8 % of its 500 keypoints.
    assert not scene_score([39], [39], [500], 500).any_passed
    assert scene_score([40], [40], [500], 500).any_passed
    assert not scene_score([6], [6], [50], 50).any_passed and scene_score([7], [7], [50], 50).any_passed
    assert not scene_score([11], [11], [500], 500, PAPER_SCORING).any_passed


def test_keypoint_basis_is_stricter():
    s = scene_score([95], [100], [300], 300, ScoringConfig(rate_basis="keypoints"))
    assert not s.any_passed  # 95/300 = 32 % < 70 %


@pytest.mark.parametrize(
    "kw",
    [
        dict(rate_basis="x"),
        dict(rank_by="x"),
        dict(min_inliers=3),
        dict(margin_ratio=0.5),
        dict(threshold_top_pct=120),
        dict(weight_step=-1),
    ],
)
def test_config_validation(kw):
    with pytest.raises(ValueError):
        ScoringConfig(**kw)


def test_shape_mismatch():
    with pytest.raises(ValueError):
        scene_score([1, 2], [1], [1, 2], 10)


@given(st.lists(st.integers(0, 500), min_size=1, max_size=6), st.integers(1, 5000))
def test_score_properties(inliers, beta):
    n = len(inliers)
    matches = [max(i, 1) for i in inliers]  # every feature at 100 % (or 0 inliers)
    s = scene_score(inliers, matches, [1000] * n, beta, PAPER_SCORING)
    expected = sum(w * a for w, a, p in zip(feature_weights(n), inliers, s.passed, strict=True) if p) / beta
    assert s.score == pytest.approx(expected)
    assert all(p == (a >= 12) for p, a in zip(s.passed, inliers, strict=True))
    default = scene_score(inliers, matches, [1000] * n, beta).passed
    assert all(p == (a >= 80) for p, a in zip(default, inliers, strict=True))  # max(7, 8 % of 1000)
    # Weights strictly decrease with priority and the last is 1.
    w = feature_weights(n)
    assert w[-1] == pytest.approx(1.0) and np.all(np.diff(w) < 0)
