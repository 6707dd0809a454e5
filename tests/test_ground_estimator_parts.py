"""The ground estimator's parts on their own, with hand-worked values (the estimator's behaviour as a
whole is tested in test_ground_parts.py and test_ground_firmware_rules.py)."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from ground.evidence import PhotoPositionMemory, repeat_covariance
from ground.journal import MAX_EVENTS, Journal
from ground.relocaliser import Relocaliser
from ground.start_policy import agree
from ground.uav_fusion import heading_from_course


def test_three_agreeing_refused_fixes_relocalise_at_the_latest():
    r = Relocaliser()
    assert r.refused(0.0, (0.0, 0.0), np.eye(2), None, "scene", ("S", "a.jpg")) is None
    assert r.refused(1.0, (0.5, 0.0), np.eye(2), None, "scene", ("S", "b.jpg")) is None
    # spread 1.0 m <= 3 * sqrt(trace 2) + 3 m/s * 2 s = 10.2 m
    out = r.refused(2.0, (1.0, 0.0), np.eye(2) * 4.0, (0.3, 0.1), "scene", ("S", "b.jpg"))
    assert out is not None
    assert out.pos_ne_m == pytest.approx([1.0, 0.0]) and out.sigma_m == pytest.approx(2.0)
    assert out.heading == (0.3, 0.1) and out.n_fixes == 3 and out.kind == "scene"
    assert out.keys == {("S", "a.jpg"), ("S", "b.jpg")} and out.confirmed  # two photos: independent


def test_refused_fixes_of_one_photo_relocalise_provisionally_and_a_uav_run_confirmed():
    r = Relocaliser()
    for t in (0.0, 1.0, 2.0):
        out = r.refused(t, (t, 0.0), np.eye(2), None, "scene", ("S", "a.jpg"))
    assert out is not None and not out.confirmed and out.keys == {("S", "a.jpg")}
    r.clear()
    for t in (0.0, 1.0, 2.0):
        out = r.refused(t, (t, 0.0), np.eye(2), None, "uav", None)
    assert out is not None and out.confirmed and out.keys == set()


def test_refused_fixes_that_disagree_or_are_spread_in_time_do_not_relocalise():
    r = Relocaliser()
    for t, n in ((0.0, 0.0), (1.0, 30.0), (2.0, 0.0)):  # 30 m apart > 3 * sqrt(2) + 6 m
        out = r.refused(t, (n, 0.0), np.eye(2), None, "scene", None)
    assert out is None
    r.clear()
    for t in (0.0, 10.0, 21.0):  # over more than 20 s
        out = r.refused(t, (0.0, 0.0), np.eye(2), None, "scene", None)
    assert out is None


def _posterior(P, R):
    return np.linalg.inv(np.linalg.inv(P) + np.linalg.inv(R))


def test_a_repeated_view_is_worth_what_brings_the_variance_back_to_its_own():
    """Hand-worked: prior variance 1 m^2, a repeat of variance 0.25 m^2: fused with 4/3 x 0.25 = 1/3 m^2
    (the factor p / (p - r)) the posterior is 1 / (1 + 3) = 0.25 m^2, the fix's own; a prior already at
    or below the fix's variance: nothing left to add (None). Elongated (a scene fix: sure in range,
    loose across it), P = diag(2, 2), R = diag(0.1, 1.9): one factor for both (the mean variances':
    2) would leave the east variance at 1 / (1/2 + 1/3.8) = 1.31 < 1.9; per direction (P whitened by
    R: diag(20, 1.053)) the factors are 20/19 and 20, and the posterior is R exactly. A prior surer
    across the track (no side-slip) than the fix, looser along it: nothing added across, along back
    to the fix's own."""
    assert np.allclose(repeat_covariance(np.eye(2), np.eye(2) * 0.25), np.eye(2) / 3.0)
    assert np.allclose(_posterior(np.eye(2), repeat_covariance(np.eye(2), np.eye(2) * 0.25)), np.eye(2) * 0.25)
    assert repeat_covariance(np.eye(2) * 0.2, np.eye(2) * 0.25) is None
    assert repeat_covariance(np.eye(2) * 0.25, np.eye(2) * 0.25) is None
    with pytest.raises(ValueError):
        repeat_covariance(np.eye(2), np.zeros((2, 2)))
    P, R = np.diag([2.0, 2.0]), np.diag([0.1, 1.9])
    Rr = repeat_covariance(P, R)
    assert np.allclose(Rr, np.diag([0.1 * 20.0 / 19.0, 1.9 * 20.0]))
    assert np.allclose(_posterior(P, Rr), R)
    rot = np.array([[0.6, -0.8], [0.8, 0.6]])  # the same, turned: nothing depends on the axes
    assert np.allclose(_posterior(rot @ P @ rot.T, repeat_covariance(rot @ P @ rot.T, rot @ R @ rot.T)),
                       rot @ R @ rot.T)
    P = np.diag([4.0, 0.05])  # along the track (north) loose, across (east) sure
    post = _posterior(P, repeat_covariance(P, np.eye(2) * 0.25))
    assert post[0, 0] == pytest.approx(0.25) and post[1, 1] == pytest.approx(0.05, rel=1e-4)


def test_a_photos_fix_is_a_repeat_within_half_a_metre_of_where_its_last_one_was_used():
    m = PhotoPositionMemory()
    assert not m.repeat(("S", "a.jpg"), (0.0, 0.0))  # never seen
    m.remember(("S", "a.jpg"), (0.0, 0.0))
    assert m.repeat(("S", "a.jpg"), (0.3, 0.3))  # 0.42 m: the same place
    assert not m.repeat(("S", "a.jpg"), (0.4, 0.4))  # 0.57 m: a new viewpoint
    assert not m.repeat(("S", "b.jpg"), (0.0, 0.0)) and not m.repeat(None, (0.0, 0.0))
    m.remember(None, (0.0, 0.0))  # a fix without a photo is never a repeat
    assert not m.repeat(None, (0.0, 0.0))
    small = PhotoPositionMemory(max_keys=2)
    for i in range(3):
        small.remember(("S", f"{i}.jpg"), (0.0, 0.0))
    assert not small.repeat(("S", "0.jpg"), (0.0, 0.0)) and small.repeat(("S", "2.jpg"), (0.0, 0.0))


def test_agree_within_three_sigma_plus_the_possible_motion():
    c = np.eye(2)  # 3 * sqrt(1 + 1 + 1 + 1) = 6 m
    assert agree((0, 0), c, None, (5, 0), c, None, 0.0, 2.0) == (True, 5.0, 0.0)
    assert not agree((0, 0), c, None, (7, 0), c, None, 0.0, 2.0)[0]
    assert agree((0, 0), c, None, (7, 0), c, None, -1.0, 2.0)[0]  # 2 m/s for 1 s: 8 m
    ok, sep, dh = agree((0, 0), c, (0.0, 0.1), (0, 0), c, (0.5, 0.1), 0.0, 2.0)  # 3 * hypot = 0.42 rad
    assert not ok and sep == 0.0 and dh == pytest.approx(0.5)
    assert agree((0, 0), c, (0.0, 0.1), (0, 0), c, (2 * math.pi - 0.2, 0.1), 0.0, 2.0)[0]  # wrapped


def test_heading_from_course_with_the_camera_mount():
    yaw, sigma = heading_from_course((0.0, 2.0), 0.0, 0.0)  # moving east, camera forward
    assert yaw == pytest.approx(math.pi / 2) and sigma == pytest.approx(math.radians(3.0))
    yaw, _ = heading_from_course((2.0, 0.0), 0.0, 90.0)  # moving north, camera to the right: east
    assert yaw == pytest.approx(math.pi / 2)
    _, sigma = heading_from_course((2.0, 0.0), 2.0, 0.0)  # atan(1) + 3 deg, capped at 45 deg
    assert sigma == pytest.approx(math.radians(45.0))


def test_the_journal_logs_once_counts_always_and_keeps_the_newest_events(caplog):
    j = Journal(logging.getLogger("test.journal"))
    with caplog.at_level(logging.INFO, logger="test.journal"):
        for _ in range(3):
            j.once("k", "a problem")
    assert j.counts["k"] == 3 and caplog.text.count("a problem") == 1
    events = j.events
    for i in range(MAX_EVENTS + 5):
        j.event(f"e{i}", logging.DEBUG)
    assert j.events is events and len(events) == MAX_EVENTS and events[0] == "e5"
