"""Scene fixes on real photos (issue 19): a real street walk (Lund) and a real nadir drone survey
(Caliterra), each split even photos = database / odd photos = queries, their own EXIF GPS as the
truth; photos of other cities as the open set. Protocol: benchmarks/scenedb_realphotos.py. Skipped
when ../shared/data is absent (a fresh clone outside the workspace)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks.scenedb_realphotos import (
    DEFAULT_DATA,
    OPEN_SET,
    SURVEYS,
    GeoPhoto,
    build,
    error_m,
    open_set,
    run_product,
    split,
    survey,
)
from shared.scenedb.build import PhotoSpec, build_database
from shared.scenedb.recognise import (
    AMBIGUOUS,
    FrameGateConfig,
    Recogniser,
    homography_rotation_deg,
    hull_share,
    is_whole_photo,
)

NAIVE_CALITERRA_MEDIAN_M = 10.3  # the naive exhaustive matcher on the same split (issue 19)


def _need(*parts: str) -> None:
    for part in parts:
        if not (DEFAULT_DATA / part).exists():
            pytest.skip(f"real test data not available: {DEFAULT_DATA / part} is absent")


def _survey(name: str, tmp_path_factory):
    _need(SURVEYS[name])
    db_photos, queries = split(survey(DEFAULT_DATA, name))
    path = build(db_photos, tmp_path_factory.mktemp(name) / f"{name}.sqlite")
    with Recogniser(path) as rec:
        yield rec, db_photos, queries


@pytest.fixture(scope="module")
def lund(tmp_path_factory):
    yield from _survey("lund", tmp_path_factory)


@pytest.fixture(scope="module")
def caliterra(tmp_path_factory):
    yield from _survey("caliterra", tmp_path_factory)


def test_lund_street_walk_every_query_fixed_within_25m(lund):
    rec, _, queries = lund
    row = run_product(rec, queries)
    s = row.summary()
    assert row.fixes == len(queries) == 7, s["no_fix_reasons"]
    assert s["within_25m_share"] == 1.0, row.errors_m
    assert s["median_error_m"] <= 5.0, row.errors_m


def test_caliterra_aerial_survey_beats_the_naive_matcher(caliterra):
    rec, _, queries = caliterra
    row = run_product(rec, queries)
    s = row.summary()
    assert s["within_25m_share"] >= 0.95, (s, row.errors_m)
    assert s["median_error_m"] < NAIVE_CALITERRA_MEDIAN_M, row.errors_m


def test_claimed_accuracy_is_not_overconfident_on_real_photos(lund, caliterra):
    # error / DRMS: a consistent 2-D estimator has a median ~0.83 and ~2 % beyond 2x. Measured:
    # 0.51 / 0.54 and 0 / 3 % (conservative, see benchmarks/README_scenedb.md); what must never happen
    # is a claim tighter than the error.
    ratios = []
    for rec, _, queries in (lund, caliterra):
        ratios += run_product(rec, queries).ratios
    r = np.array(ratios)
    assert np.median(r) <= 1.0 and (r > 2.0).mean() <= 0.05, np.round(r, 2)


def test_other_cities_get_no_fix(lund, caliterra):
    _need(*OPEN_SET)
    others = open_set(DEFAULT_DATA)
    assert len(others) == 13
    for rec, _, _ in (lund, caliterra):
        row = run_product(rec, [GeoPhoto(o, 0.0, 0.0) for o in others])
        assert row.fixes == 0, row.errors_m
        assert set(row.reasons) <= {"below_threshold", "no_features", "ambiguous"}


def test_neighbouring_survey_photos_support_one_fix(lund):
    # a query between two survey photos verifies against both: one place, not an ambiguity
    rec, _, queries = lund
    supported = 0
    for q in queries:
        res = rec.recognise(q.path)
        assert res.fix, (q.path, res.reason, res.detail)
        passing = [c for c in res.candidates if c.passed]
        if len(passing) >= 2 and len({c.scene_id for c in passing}) >= 2:
            supported += 1
    assert supported >= len(queries) // 2  # measured: 4 of the 7 queries pass against two or more photos


def test_the_same_view_at_another_place_is_ambiguous(lund, tmp_path):
    # a rival at a genuinely different place: survey photo 05.jpg stored a second time, 2 km north.
    # Identical pixels pass the gate against each other, but 2 km is beyond any overlap of views.
    rec0, db_photos, queries = lund
    dup = db_photos[2]
    lat_far = dup.lat_deg + 2000.0 / 111_320.0
    specs = [PhotoSpec(p.path, p.path, p.lat_deg, p.lon_deg) for p in db_photos]
    specs.append(PhotoSpec(dup.path, "copy far away", lat_far, dup.lon_deg, name="copy.jpg"))
    path = tmp_path / "rival.sqlite"
    build_database(specs, path, progress=False)
    with Recogniser(path) as rec:
        res = rec.recognise(queries[2].path)  # 06.jpg: its best photo is 05.jpg (or 07.jpg)
        base = rec0.recognise(queries[2].path)
        assert base.fix
        if base.reference_image == dup.path:
            assert not res.fix and res.reason == AMBIGUOUS, res.detail
        else:  # the best photo is the other neighbour; the copy must then not move the fix
            assert (not res.fix and res.reason == AMBIGUOUS) or error_m(res.lat_deg, res.lon_deg, queries[2]) <= 25
        # and the query showing exactly the duplicated view is never fixed at either place alone
        direct = rec.recognise(dup.path)
        assert not direct.fix and direct.reason == AMBIGUOUS, direct.detail


def test_street_photos_get_no_ground_map_aerial_photos_do(lund, caliterra):
    # the pixel -> ground map (nadir surveys) must fail its own test on a street walk
    rec, _, _ = lund
    assert all(rec._georef(i) is None for i in range(len(rec.db.photos)))
    rec, _, _ = caliterra
    fitted = [rec._georef(i) for i in range(len(rec.db.photos))]
    ok = [g for g in fitted if g is not None]
    assert len(ok) >= 12  # measured: 23 of 38 (the others: < 3 same-heading neighbours passing the gate)
    scales = np.array([abs(g[0]) for g in ok])  # metres per pixel, one survey altitude
    assert np.percentile(scales, 90) < 2.0 * np.percentile(scales, 10), np.round(scales, 3)


def test_whole_photo_records_are_recognised(lund):
    rec, _, _ = lund
    assert all(is_whole_photo(p) for p in rec.db.photos)


def test_geometry_helpers_against_closed_forms():
    th = math.radians(30.0)
    H = np.array([[2 * math.cos(th), -2 * math.sin(th), 5.0], [2 * math.sin(th), 2 * math.cos(th), -3.0], [0, 0, 1.0]])
    assert homography_rotation_deg(H) == pytest.approx(30.0, abs=1e-9)
    assert homography_rotation_deg(H * 3.0) == pytest.approx(30.0, abs=1e-9)
    square = np.array([[10, 10], [30, 10], [30, 30], [10, 30], [20, 20]], float)  # 20 x 20 px hull
    assert hull_share(square, 100, 80) == pytest.approx(400.0 / 8000.0)
    assert hull_share(square[:2], 100, 80) == 0.0


@pytest.mark.parametrize("bad", [{"min_inliers": 3}, {"min_inlier_share": 1.5}, {"min_spread": -0.1},
                                 {"weight_power": -1}, {"sigma_floor_m": -1}, {"max_place_extent_m": -5}])
def test_frame_gate_config_refuses_bad_values(bad):
    with pytest.raises(ValueError):
        FrameGateConfig(**bad)
