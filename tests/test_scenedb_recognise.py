"""Recognition on rendered scenes: accuracy and precision thresholds, open-set rejection,
Eq. 5 position, homography, geofence, ambiguity, detector boxes, result contents."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest

from shared.geometry.scene_geometry import centroid_geodetic
from shared.scenedb.build import FeatureSpec, PhotoSpec, build_database
from shared.scenedb.matching import MatchConfig, project_px
from shared.scenedb.recognise import (
    AMBIGUOUS,
    BELOW_THRESHOLD,
    NO_CANDIDATE,
    NO_FEATURES,
    Recogniser,
    RecogniserConfig,
)
from sitl.synthetic_scenes import render_scene, render_view

N_SCENES = 60
VIEWS_PER_SCENE = 2
N_NEGATIVES = 30


def _lat(i: int) -> float:
    return 43.46 + 0.0005 * i  # ~55 m apart: every scene is a different place


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    scenes = [render_scene(2000 + i, n_signs=1 + i % 3) for i in range(N_SCENES)]
    specs = []
    for i, s in enumerate(scenes):
        # Sign coordinates a few metres around the scene coordinate (for Eq. 5).
        feats = tuple(
            FeatureSpec(b, _lat(i) + 2e-5 * (k - 1), 11.88 + 3e-5 * (k % 2)) for k, b in enumerate(s.boxes_px)
        )
        specs.append(PhotoSpec(s.image_bgr, f"s{i}", _lat(i), 11.88, None, feats, name=f"s{i}.png"))
    path = tmp_path_factory.mktemp("synth") / "synth.sqlite"
    build_database(specs, path, progress=False)
    rec = Recogniser(path)
    yield scenes, specs, rec
    rec.close()


def test_accuracy_and_precision_thresholds(synth):
    scenes, _, rec = synth
    correct = wrong = 0
    for i, s in enumerate(scenes):
        for v in range(VIEWS_PER_SCENE):
            frame, _ = render_view(s, 9000 + 7 * i + v)
            r = rec.recognise(frame)
            if r.fix:
                correct += r.scene_id == f"s{i}"
                wrong += r.scene_id != f"s{i}"
    false_fix = 0
    for j in range(N_NEGATIVES):  # scenes that are not in the database (same street style)
        frame, _ = render_view(render_scene(90000 + j, n_signs=2), 777 + j)
        r = rec.recognise(frame)
        false_fix += r.fix
        assert r.fix or r.reason in (BELOW_THRESHOLD, AMBIGUOUS, NO_CANDIDATE)
    n = len(scenes) * VIEWS_PER_SCENE
    accepted = correct + wrong + false_fix
    assert correct / n >= 0.97, f"correct scene {correct}/{n}"
    assert correct / accepted >= 0.99, (
        f"precision {correct}/{accepted} (wrong {wrong}, false fixes {false_fix})"
    )


def test_fix_contents_and_eq5_position(synth):
    scenes, specs, rec = synth
    i = 5  # three signs, each with a coordinate
    frame, H_true = render_view(scenes[i], 1234, perspective=0.05)
    r = rec.recognise(frame)
    assert r.fix and r.reason is None and r.scene_id == "s5"
    passed = [f for f in r.features if f.passed]
    assert passed and all(f.rate_pct >= f.threshold_pct and f.n_inliers >= 12 for f in passed)
    exp = centroid_geodetic([f.lat_deg for f in passed], [f.lon_deg for f in passed])
    assert (r.lat_deg, r.lon_deg) == pytest.approx(exp, abs=1e-9)
    assert len(r.feature_rates_pct) == len(specs[i].features) == 3
    assert r.score > 0 and r.n_inliers >= 12 and r.latency_ms > 0
    assert r.covariance_en_m2.shape == (2, 2) and np.all(np.linalg.eigvalsh(r.covariance_en_m2) > 0)
    # The homography of the first passing sign maps that sign into the frame (checked at its
    # box corners, where it is supported by matches).
    box = next(b for b, f in zip(scenes[i].boxes_px, r.features, strict=True) if f.passed)
    corners = np.array([[box[0], box[1]], [box[2], box[1]], [box[2], box[3]], [box[0], box[3]]])
    err = np.linalg.norm(project_px(r.H_query_from_ref, corners) - project_px(H_true, corners), axis=1)
    assert err.max() < 3.0, err
    d = r.to_json_dict("frame.png")
    assert list(d) == ["image", "fix", "lat_deg", "lon_deg", "scene_id", "score", "latency_ms"]


def test_scene_coordinate_without_feature_coordinates(tmp_path):
    s = render_scene(42, n_signs=1)
    out = tmp_path / "db.sqlite"
    build_database([PhotoSpec(s.image_bgr, "only", 10.0, 20.0, 45.0, name="a")], out, progress=False)
    with Recogniser(out) as rec:
        r = rec.recognise(render_view(s, 3)[0])
    assert r.fix and (r.lat_deg, r.lon_deg) == (10.0, 20.0) and r.heading_deg == 45.0


def test_more_confident_with_more_inliers(synth):
    scenes, _, rec = synth
    easy = rec.recognise(scenes[0].image_bgr)
    hard = rec.recognise(render_view(scenes[0], 4, perspective=0.12)[0])
    assert easy.fix and hard.fix
    assert easy.n_inliers > hard.n_inliers
    assert easy.covariance_en_m2[0, 0] < hard.covariance_en_m2[0, 0]


def test_geofence(synth):
    scenes, _, rec = synth
    frame = render_view(scenes[10], 99)[0]
    near = rec.recognise(frame, prior_lat_deg=_lat(10), prior_lon_deg=11.88, radius_m=100.0)
    assert near.fix and near.scene_id == "s10"
    far = rec.recognise(frame, prior_lat_deg=_lat(40), prior_lon_deg=11.88, radius_m=100.0)
    assert not far.fix and far.reason in (BELOW_THRESHOLD, NO_CANDIDATE)
    nowhere = rec.recognise(frame, prior_lat_deg=0.0, prior_lon_deg=0.0, radius_m=100.0)
    assert not nowhere.fix and nowhere.reason == NO_CANDIDATE
    with pytest.raises(ValueError):
        rec.recognise(frame, prior_lat_deg=1.0, radius_m=5.0)


def test_featureless_frame(synth):
    r = synth[2].recognise(np.full((480, 640, 3), 90, np.uint8))
    assert not r.fix and r.reason == NO_FEATURES


def test_detector_boxes_restrict_keypoints(synth):
    scenes, _, rec = synth
    s = scenes[4]  # two signs
    frame = s.image_bgr
    full = rec.recognise(frame)
    boxed = rec.recognise(frame, boxes_px=[s.boxes_px[0]])
    assert full.fix and boxed.fix and boxed.scene_id == "s4"
    assert boxed.n_query_keypoints < full.n_query_keypoints
    empty_box = rec.recognise(frame, boxes_px=[(0, 0, 2, 2)])
    assert not empty_box.fix and empty_box.reason == NO_FEATURES


def test_box_fallback_whole_frame(synth):
    """A detector box on a sign-less corner gives no fix; with the fallback the whole frame does,
    and a frame that fixes on no path keeps the boxes' reason and reports the time of every pass."""
    scenes, specs, rec = synth
    s = scenes[4]
    wrong_box = [(0, 0, 40, 40)]
    assert not rec.recognise(s.image_bgr, boxes_px=wrong_box).fix
    with Recogniser(rec.db, RecogniserConfig(box_fallback_whole_frame=True)) as fb:
        r = fb.recognise(s.image_bgr, boxes_px=wrong_box)
        assert r.fix and r.scene_id == "s4"
        grey = np.full((480, 640, 3), 90, np.uint8)
        plain = fb.recognise(grey, boxes_px=wrong_box)
        assert not plain.fix and plain.reason == NO_FEATURES and plain.n_query_keypoints == 0
        boxed = fb.recognise(s.image_bgr, boxes_px=[s.boxes_px[0]])
        assert boxed.fix and boxed.n_query_keypoints < r.n_query_keypoints  # the boxes first


def _ground_distance_m(a, b) -> float:
    """Horizontal distance between two scene records: pymap3d, independent of the recogniser's
    KD-tree over ENU chords."""
    e, n, _ = pymap3d.geodetic2enu(b.lat_deg, b.lon_deg, 0.0, a.lat_deg, a.lon_deg, 0.0)
    return float(np.hypot(e, n))


@pytest.mark.parametrize("radius_m", [30.0, 120.0, 300.0])
def test_cross_scene_backgrounds_match_brute_force(synth, radius_m):
    """The cross-scene background of each verified photo (its best similarity at other places),
    as computed for shortlists of any length, equals the pairwise definition: the maximum over
    every photo whose scene is farther than ``same_place_radius_m`` (60 scenes 55 m apart: at 120 m
    the two neighbours on each side are the same place; at 300 m, in a shortlist of the first 12
    scenes, most of a middle scene's best 8 are the same place)."""
    _, _, rec = synth
    with Recogniser(rec.db, RecogniserConfig(same_place_radius_m=radius_m)) as r:
        rng = np.random.default_rng(3)
        n_all = len(rec.db.photos)
        for photos in [np.sort(rng.choice(n_all, n, replace=False)) for n in (2, 5, 9, 30, n_all)] + [np.arange(12)]:
            nq = 50
            # few distinct values: ties between places, and columns whose best 8 are all one place
            sims = [np.round(rng.random((nq, 4)), 1) for _ in photos]
            got = r._backgrounds(photos, None, sims)
            best = [m.max(axis=1) for m in sims]
            for i, p in enumerate(photos):
                si = rec.db.photos[int(p)].scene_index
                others = [best[j] for j, q in enumerate(photos)
                          if _ground_distance_m(rec.db.scenes[si], rec.db.scenes[rec.db.photos[int(q)].scene_index])
                          > radius_m]
                if not others:
                    assert got[i] is None
                else:
                    np.testing.assert_array_equal(got[i], np.max(others, axis=0))


def test_same_sign_at_two_places_is_ambiguous(tmp_path):
    s = render_scene(7, n_signs=1)
    other = render_scene(8, n_signs=1)
    specs = [
        PhotoSpec(s.image_bgr, "here", 43.0, 11.0, name="a"),
        PhotoSpec(s.image_bgr.copy(), "there", 43.01, 11.0, name="b"),  # ~1.1 km away
        PhotoSpec(other.image_bgr, "else", 43.02, 11.0, name="c"),
    ]
    out = tmp_path / "dup.sqlite"
    build_database(specs, out, progress=False)
    with Recogniser(out) as rec:
        r = rec.recognise(render_view(s, 1)[0])
        assert not r.fix and r.reason == AMBIGUOUS and r.runner_up_scene_id in ("here", "there")
        assert rec.recognise(render_view(other, 1)[0]).scene_id == "else"
    # The same duplicate 10 m apart is one place, not an ambiguity.
    specs[1] = PhotoSpec(s.image_bgr.copy(), "there", 43.00009, 11.0, name="b")
    out2 = tmp_path / "near.sqlite"
    build_database(specs, out2, progress=False)
    with Recogniser(out2) as rec:
        r = rec.recognise(render_view(s, 1)[0])
        assert r.fix and r.scene_id in ("here", "there")


def test_a_sign_that_passes_at_two_places_gives_no_fix(tmp_path):
    """One sign photographed at two places 1.1 km apart (a chain store's), the second photo from
    another viewpoint: a frame of it that matches one photo by more than the margin, but passes
    the other's gate with the same sign, is no fix (it was one before the shared-sign rule)."""
    s = render_scene(7, n_signs=1)
    specs = [
        PhotoSpec(s.image_bgr, "here", 43.0, 11.0, name="a"),
        PhotoSpec(render_view(s, 51)[0], "there", 43.01, 11.0, name="b"),
        PhotoSpec(render_scene(8, n_signs=1).image_bgr, "else", 43.02, 11.0, name="c"),
    ]
    out = tmp_path / "chain.sqlite"
    build_database(specs, out, progress=False)
    frame = render_view(s, 3)[0]
    with Recogniser(out) as rec:
        r = rec.recognise(frame)
        assert not r.fix and r.reason == AMBIGUOUS and r.runner_up_scene_id == "there", (r.reason, r.detail)
        assert "not distinctive" in r.detail
        # Both whole photos pass the frame gate (146 against 84 inliers measured; whole photos skip
        # the cross-scene ratio test, which took it to 115 against 33 before issue 19) over the
        # same part of the frame: the shared-view rule decides before the margin is looked at.
        best, other = r.candidates[0], r.candidates[1]
        assert best.scene_id == "here" and other.scene_id == "there" and best.passed and other.passed
    with Recogniser(out, RecogniserConfig(match=MatchConfig(shared_sign_iou=None))) as rec:
        r = rec.recognise(frame)  # without the rule the margin (2.0) still refuses 146 against 84
        assert not r.fix and r.reason == AMBIGUOUS and "margin" in r.detail, r.detail


def test_exhaustive_mode_agrees(synth):
    scenes, _, rec = synth
    ex = Recogniser(rec.db, RecogniserConfig(shortlist_k=None))
    for i in (1, 2, 3):
        frame = render_view(scenes[i], 55 + i)[0]
        a, b = rec.recognise(frame), ex.recognise(frame)
        assert a.fix and b.fix and a.scene_id == b.scene_id == f"s{i}"
        assert len(b.candidates) == N_SCENES


def test_config_validation():
    with pytest.raises(ValueError):
        RecogniserConfig(shortlist_k=0)
