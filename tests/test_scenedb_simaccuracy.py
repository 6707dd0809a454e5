"""Scene recognition accuracy on simulator imagery (issue 4): the survey of a world as the
database, held-out views (moved 0-4 m, panned +-15 deg from the survey viewpoints, fresh sensor
noise) as queries. Protocol and eligibility rule: ``benchmarks/scenedb_simaccuracy.py``.

World 5 is used here only: the recogniser's defaults were tuned on worlds 0 and 11, the ground's
detector confidence floor on worlds 3-5 and 11 (so world 5 is not held out for that choice); the
benchmark reports worlds 3, 4, 9 and 13 as well."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("sitl.world")

from benchmarks import scenedb_simaccuracy as sim  # noqa: E402
from shared.scenedb.recognise import Recogniser  # noqa: E402

WORLD_SEED = 5


@pytest.fixture(scope="module")
def simworld(tmp_path_factory):
    from sitl.world import generate_world

    sv = sim.survey(generate_world(WORLD_SEED))
    queries = sim.jitter_queries(sv)
    db = sim.build(sv, tmp_path_factory.mktemp("simacc") / "survey.sqlite")
    rec = Recogniser(db)
    yield sv, queries, rec
    rec.close()


def test_protocol_has_enough_usable_views(simworld):
    _, queries, _ = simworld
    covered = sum(q.covered for q in queries)
    assert covered >= 50, f"only {covered} of {len(queries)} held-out views show a usable sign"


# Issue 4's goal is >= 97 % correct with >= 99 % precision. Measured on this world when the test
# was written: 94/97 = 96.9 %, 0 wrong (world 3: 97.8 %; the tuning worlds 0 / 11: 100 / 96.9 %).
# The recall floor below guards that state against regressions; it is not the goal.
RECALL_FLOOR_BOXES = 0.95
PRECISION_MIN = 0.99


def test_with_sign_boxes_accuracy_and_precision(simworld):
    # The ground process's path: detector boxes (here the renderer's, a perfect detector).
    _, queries, rec = simworld
    t = sim.evaluate(rec, queries, "truth")
    assert t.recall_covered >= RECALL_FLOOR_BOXES, t.line()
    assert t.precision >= PRECISION_MIN, (t.line(), t.wrong_names)


def test_geofence_keeps_accuracy(simworld):
    # With the EKF's prior (60 m around the camera) the same views, every 3rd one.
    _, queries, rec = simworld
    t = sim.evaluate(rec, queries[::3], "truth", geofence_m=60.0)
    assert t.recall_covered >= RECALL_FLOOR_BOXES and t.precision >= PRECISION_MIN, t.line()


def test_with_the_shipped_detector(simworld):
    # The product path end to end: the shipped detector's boxes as the ground process takes them
    # (ground.scene_fix.sign_boxes from its default confidence floor; no box -> the whole frame) and
    # the EKF's 60 m geofence. Measured with detector stage I: 95/97 = 97.9 %, 0 wrong (unfenced 95/97;
    # pooled over worlds 3-5 97.8 %, held-out worlds 9 and 13 96.7 %, all five 97.4 %:
    # benchmarks/README_scenedb.md).
    from shared.detector.backends import load_detector

    _, queries, rec = simworld
    t = sim.evaluate(rec, queries, "detector", load_detector(), geofence_m=60.0)
    assert t.recall_covered >= RECALL_FLOOR_BOXES, t.line()
    assert t.precision >= PRECISION_MIN, (t.line(), t.wrong_names)


def test_box_fix_reports_where_the_sign_is(simworld):
    # FeatureMatch.query_box_px (the ground process reads depth there) lies on the sign.
    _, queries, rec = simworld
    hits = 0
    for q in [q for q in queries if q.covered][:20]:
        r = rec.recognise(q.image_bgr, boxes_px=[s.box_px for s in q.signs])
        if not r.fix:
            continue
        boxes = [f.query_box_px for f in r.features if f.passed]
        assert boxes and all(b is not None for b in boxes)
        signs = [s.box_px for s in q.signs if s.scene_id == r.scene_id]
        for b in boxes:
            cx, cy = 0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3])
            assert any(x0 - 4 <= cx <= x1 + 4 and y0 - 4 <= cy <= y1 + 4 for x0, y0, x1, y1 in signs), (q.name, b)
        hits += 1
    assert hits >= 15


def test_without_boxes_precision_and_floor(simworld):
    # No detector: the whole frame, coarse-to-fine. Fewer fixes (measured 69-94 % on the tuning
    # worlds). Every 3rd query keeps the test short.
    _, queries, rec = simworld
    t = sim.evaluate(rec, queries[::3], "none")
    assert t.recall_covered >= 0.6, t.line()
    assert t.precision >= PRECISION_MIN, (t.line(), t.wrong_names)


def test_eligibility_rule():
    v = sim.SignView("S1", "SC1", False, (10, 10, 40, 30), 400)
    assert v.usable
    assert not sim.SignView("S1", "SC1", True, (10, 10, 40, 30), 400).usable  # chain store
    assert not sim.SignView("S1", "SC1", False, (10, 10, 40, 20), 400).usable  # 10 px high
    assert not sim.SignView("S1", "SC1", False, (10, 10, 40, 30), 150).usable  # mostly hidden
    assert np.isclose(sim.COVER_ANGLE_DEG, 30.0)
