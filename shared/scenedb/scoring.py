"""Stage: scene score, Eq. 4 of Wang et al. (2025), with the priority-gated thresholds.

A scene photo has n features (signs) in priority order i = 1..n (1 = most distinctive). For a
live frame, each feature i gets:

* ``alpha_i``: the number of the feature's reference keypoints that are *verified* matches
  (ratio test, then inliers of the feature's RANSAC homography);
* its match rate (percent), compared with the feature's threshold. Two bases are available
  (``ScoringConfig.rate_basis``):

  - ``"matches"`` (default): 100 * alpha_i / (ratio-test matches of feature i) - the fraction of
    the feature's putative matches that the geometry confirms, the paper's "matching accuracy".
    A correct view of a sign scores 80-100 %; a wrong scene gives a handful of random matches of
    which RANSAC confirms few (typically < 50 %), and ``min_inliers`` stops tiny lucky sets.
  - ``"keypoints"``: 100 * alpha_i / (reference keypoints of feature i) - coverage. Literal but
    view-dependent: a 30-40 degree viewpoint change re-detects 20-40 % of the keypoints, so with
    the default 60-90 % gates only near-identical views pass (measured on Oxford graf).

* Eq. 4: ``R = sum_i w_i * alpha_i / beta`` over the features that pass their gate, with
  ``w_i = 1 + 0.1 (n - i)`` (last feature weight 1, each higher priority +0.1; the paper's printed
  series is one term too long) and beta the number of keypoints of the whole scene photo.
* Gates: ``threshold_k = max(floor, top - step (k - 1))`` percent, k = 1..n. The paper's values
  (:data:`PAPER_SCORING`: 90 - 7.5 (k - 1), floor 60, at least 12 inliers) are too strict for
  the small signs of street imagery: a correct view of a 20-70 px sign gives 6-20 ratio-test
  matches of which MAGSAC confirms 60-100 %. The defaults (70 - 7.5 (k - 1), floor 50, at least
  7 inliers and 8 % of the feature's keypoints) were tuned on held-out simulator views of worlds
  0 and 11 (the accuracy test and benchmark use other worlds): with the 90 % gate 81 % of the
  usable views were recognised, with 70 % 96-97 %, no wrong fix either way; 7 inliers / 8 % (rather
  than 6 / 6 %) cost ~0.5 % of those and stopped 3 of 30 synthetic unknown scenes (repeated
  letters, sign frames) from giving a fix.
* Ranking (``rank_by``): scenes are ranked, and the margin over the runner-up taken, on
  ``"weighted_inliers"`` (default: ``sum w_i alpha_i`` of the passing features, Eq. 4 without
  the 1/beta) or on ``"score"`` (R itself). beta counts the keypoints of the photo's features,
  so R favours a photo that shows a single small sign over one that shows several - on the
  simulator that turned a chain-store sign seen in another scene into a wrong fix; the
  weighted inlier count did not.

All numbers are configuration (:class:`ScoringConfig`). Pure numpy, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RATE_BASES = ("matches", "keypoints")
RANK_BY = ("weighted_inliers", "score")


@dataclass(frozen=True)
class ScoringConfig:
    """Eq. 4 weights, per-priority gates and the scene decision rules."""

    weight_step: float = 0.1
    """w_i = 1 + weight_step * (n - i)."""
    threshold_top_pct: float = 70.0
    """Gate of the priority-1 feature, percent (the paper: 90)."""
    threshold_step_pct: float = 7.5
    """Gate decrease per priority level ("boost factor"), percent."""
    threshold_floor_pct: float = 50.0
    """Lowest gate, percent (the paper: 60)."""
    min_inliers: int = 7
    """A feature passes only with at least this many verified matches..."""
    min_inlier_fraction: float = 0.08
    """...and at least this fraction of its reference keypoints: chance agreements (repeated
    letters, a sign's frame) grow with the number of keypoints a big feature offers."""
    min_score: float = 0.005
    """Scene threshold on R (Eq. 4); below it: no fix."""
    margin_ratio: float = 2.0
    """The best scene must rank at least this multiple of the runner-up (at another place).
    2.0 rather than 1.5: a chain-store sign (the same texture at several places) cut by a detector
    box matched another place's copy 1.6-1.7 times better than its own on the simulator."""
    rate_basis: str = "matches"
    """"matches" or "keypoints": see the module docstring."""
    rank_by: str = "weighted_inliers"
    """"weighted_inliers" or "score": what scenes are ranked and the margin is taken on."""

    def __post_init__(self) -> None:
        if self.rate_basis not in RATE_BASES:
            raise ValueError(f"rate_basis must be one of {RATE_BASES}, got {self.rate_basis!r}")
        if self.rank_by not in RANK_BY:
            raise ValueError(f"rank_by must be one of {RANK_BY}, got {self.rank_by!r}")
        if self.min_inliers < 4:
            raise ValueError(f"min_inliers must be >= 4 (a homography needs 4), got {self.min_inliers}")
        if self.margin_ratio < 1.0:
            raise ValueError(f"margin_ratio must be >= 1, got {self.margin_ratio}")
        for name in ("threshold_top_pct", "threshold_floor_pct"):
            v = getattr(self, name)
            if not 0.0 <= v <= 100.0:
                raise ValueError(f"{name} must be within [0, 100], got {v}")
        if not 0.0 <= self.min_inlier_fraction <= 1.0:
            raise ValueError(f"min_inlier_fraction must be within [0, 1], got {self.min_inlier_fraction}")
        if self.threshold_step_pct < 0 or self.weight_step < 0 or self.min_score < 0:
            raise ValueError("threshold_step_pct, weight_step and min_score must be >= 0")


PAPER_SCORING = ScoringConfig(
    threshold_top_pct=90.0, threshold_step_pct=7.5, threshold_floor_pct=60.0, min_inliers=12, min_score=0.01,
    rank_by="score", min_inlier_fraction=0.0, margin_ratio=1.5,
)
"""Wang et al.'s gates (90 - 7.5 (k - 1), floor 60) with the schema-1 defaults of scenefix."""


def feature_weights(n: int, weight_step: float = 0.1) -> np.ndarray:
    """Eq. 4 weights ``w_i = 1 + weight_step * (n - i)`` for priorities i = 1..n."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    i = np.arange(1, n + 1, dtype=float)
    return 1.0 + weight_step * (n - i)


def feature_thresholds_pct(n: int, config: ScoringConfig = ScoringConfig()) -> np.ndarray:
    """Gates ``max(floor, top - step * (k - 1))`` in percent for priorities k = 1..n."""
    k = np.arange(1, n + 1, dtype=float)
    return np.maximum(
        config.threshold_floor_pct, config.threshold_top_pct - config.threshold_step_pct * (k - 1)
    )


def match_rates_pct(n_inliers, n_matches, n_keypoints, rate_basis: str = "matches") -> np.ndarray:
    """Per-feature match rate in percent (0 where the denominator is 0)."""
    inl = np.asarray(n_inliers, dtype=float)
    den = np.asarray(n_matches if rate_basis == "matches" else n_keypoints, dtype=float)
    if rate_basis not in RATE_BASES:
        raise ValueError(f"rate_basis must be one of {RATE_BASES}, got {rate_basis!r}")
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(den > 0, 100.0 * inl / np.maximum(den, 1e-12), 0.0)
    return r


@dataclass(frozen=True)
class SceneScore:
    """Eq. 4 for one reference photo: the score R and its per-feature terms."""

    score: float
    rates_pct: np.ndarray
    thresholds_pct: np.ndarray
    weights: np.ndarray
    passed: np.ndarray
    weighted_inliers: float = 0.0
    """``sum w_i alpha_i`` over the passing features (Eq. 4's numerator)."""

    @property
    def any_passed(self) -> bool:
        return bool(np.any(self.passed))


def scene_score(
    n_inliers, n_matches, n_keypoints, beta: int, config: ScoringConfig = ScoringConfig()
) -> SceneScore:
    """Eq. 4: ``R = sum over passing features of w_i * alpha_i / beta``.

    Args:
        n_inliers: alpha_i, verified matches per feature (priority order).
        n_matches: ratio-test matches per feature.
        n_keypoints: reference keypoints per feature.
        beta: keypoints of the whole scene photo (> 0 for a non-zero score).
    """
    inl = np.asarray(n_inliers, dtype=float).ravel()
    n = inl.size
    if np.asarray(n_matches).size != n or np.asarray(n_keypoints).size != n:
        raise ValueError("n_inliers, n_matches and n_keypoints must have one value per feature")
    rates = match_rates_pct(inl, n_matches, n_keypoints, config.rate_basis)
    thr = feature_thresholds_pct(n, config)
    w = feature_weights(n, config.weight_step)
    need = np.maximum(config.min_inliers, config.min_inlier_fraction * np.asarray(n_keypoints, float).ravel())
    passed = (rates >= thr) & (inl >= need)
    weighted = float((w * inl)[passed].sum())
    score = weighted / beta if beta > 0 else 0.0
    return SceneScore(score, rates, thr, w, passed, weighted)


def rank_value(s: SceneScore, config: ScoringConfig = ScoringConfig()) -> float:
    """What scenes are ranked on (``config.rank_by``)."""
    return s.weighted_inliers if config.rank_by == "weighted_inliers" else s.score
