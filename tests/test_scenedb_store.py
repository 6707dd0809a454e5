"""SQLite scene database: round trip, schema version, corruption, atomic writes, empty DB."""

from __future__ import annotations

import shutil
import sqlite3

import numpy as np
import pytest

from shared.scenedb.build import BuildConfig, FeatureSpec, PhotoSpec, build_database
from shared.scenedb.errors import ImageError, SceneDatabaseError
from shared.scenedb.recognise import NO_CANDIDATE, Recogniser
from shared.scenedb.store import APPLICATION_ID, NEWEST_SCHEMA_VERSION, SCHEMA_VERSION, SceneDatabase
from sitl.synthetic_scenes import render_scene


def _specs(n: int, seed0: int = 100) -> list[PhotoSpec]:
    out = []
    for i in range(n):
        s = render_scene(seed0 + i, n_signs=2)
        feats = (FeatureSpec(s.boxes_px[0], 43.0 + i * 1e-3, 11.0001), FeatureSpec(s.boxes_px[1]))
        out.append(
            PhotoSpec(s.image_bgr, f"scene-{i}", 43.0 + i * 1e-3, 11.0, 90.0 + i, feats, name=f"img{i}.png")
        )
    return out


@pytest.fixture(scope="module")
def small_db(tmp_path_factory):
    path = tmp_path_factory.mktemp("store") / "small.sqlite"
    summary = build_database(_specs(4), path, progress=False)
    return path, summary


@pytest.fixture(scope="module")
def pca_db(tmp_path_factory):
    # the PCA path forced on a small database: global descriptors become pca_dim-dimensional
    from dataclasses import replace

    from shared.scenedb.retrieval import RetrievalConfig

    cfg = BuildConfig(retrieval=replace(RetrievalConfig(), pca_min_photos=4, pca_dim=3))
    path = tmp_path_factory.mktemp("store_pca") / "pca.sqlite"
    return path, build_database(_specs(6, seed0=300), path, cfg, progress=False)


def test_round_trip(small_db):
    path, summary = small_db
    assert summary.n_scenes == 4 and summary.n_photos == 4 and summary.n_features == 8
    with SceneDatabase(path) as db:
        assert db.schema_version == SCHEMA_VERSION
        assert [s.scene_id for s in db.scenes] == [f"scene-{i}" for i in range(4)]
        assert db.scenes[2].lat_deg == pytest.approx(43.002) and db.scenes[2].heading_deg == pytest.approx(
            92.0
        )
        p = db.photos[1]
        assert p.image == "img1.png" and (p.width_px, p.height_px) == (640, 480)
        assert [f.priority for f in p.features] == [1, 2]
        assert p.features[0].has_coordinate and not p.features[1].has_coordinate
        pf = db.photo_features(1)
        assert pf.xy_px.shape == (p.n_keypoints, 2) and pf.root_sift.shape == (p.n_keypoints, 128)
        np.testing.assert_allclose(np.linalg.norm(pf.root_sift, axis=1), 1.0, atol=1e-5)
        # Keypoints are assigned to the feature whose box holds them, -1 elsewhere.
        for j, f in enumerate(p.features):
            x0, y0, x1, y1 = f.box_px
            xy = pf.xy_px[pf.feature_of_kp == j]
            assert len(xy) == f.n_keypoints > 0
            assert np.all((xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1))
        # Box features (the default): every stored keypoint was extracted inside a feature box.
        assert db.box_features and not np.any(pf.feature_of_kp == -1)
        assert db.global_matrix.shape[0] == 4
        np.testing.assert_allclose(np.linalg.norm(db.global_matrix, axis=1), 1.0, atol=1e-2)
        assert db.vocabulary.shape[1] == 128
    assert summary.file_size_bytes == path.stat().st_size
    text = "\n".join(summary.lines())
    for word in ("scenes          4", "features        8", "keypoints", "MB"):
        assert word in text


def _copy(src, tmp_path, name="copy.sqlite"):
    dst = tmp_path / name
    shutil.copy(src, dst)
    return dst


def test_newer_schema_refused_with_both_versions(small_db, tmp_path):
    dst = _copy(small_db[0], tmp_path)
    con = sqlite3.connect(dst)
    con.execute(f"PRAGMA user_version={NEWEST_SCHEMA_VERSION + 1}")
    con.commit()
    con.close()
    with pytest.raises(SceneDatabaseError) as err:
        SceneDatabase(dst)
    msg = str(err.value)
    assert f"version {NEWEST_SCHEMA_VERSION + 1}" in msg and f"version {NEWEST_SCHEMA_VERSION}" in msg
    assert "newer" in msg


def test_truncated_file(small_db, tmp_path):
    dst = _copy(small_db[0], tmp_path)
    data = dst.read_bytes()
    dst.write_bytes(data[: len(data) // 2])
    with pytest.raises(SceneDatabaseError, match="truncated|corrupted"):
        SceneDatabase(dst)


def test_corrupted_pages(small_db, tmp_path):
    dst = _copy(small_db[0], tmp_path)
    data = bytearray(dst.read_bytes())
    rng = np.random.default_rng(0)
    data[4096:] = rng.integers(0, 256, len(data) - 4096, dtype=np.uint8).tobytes()
    dst.write_bytes(bytes(data))
    with pytest.raises(SceneDatabaseError, match="corrupted|malformed|truncated"):
        db = SceneDatabase(dst)
        for i in range(len(db.photos)):
            db.photo_features(i)


def _flip_exponent_bit(blob: bytes, offset: int, itemsize: int, mask: int = 0x40) -> bytes:
    # one exponent bit of one little-endian float (mask in its top byte). 0x40, the highest: a
    # float32 under 2 grows by 2^128 (0.2 -> 6.8e37), a float16 under 2 by 2^16 (0.03 -> ~2000);
    # 0x20: a float32 in [2, 1024) grows by 2^64
    b = bytearray(blob)
    b[offset + itemsize - 1] ^= mask
    return bytes(b)


@pytest.mark.parametrize("what", ["vocabulary", "global descriptors", "PCA components", "keypoint coordinates"])
def test_a_flipped_bit_in_stored_values_is_refused_not_computed_with(small_db, pca_db, tmp_path, what):
    # SQLite keeps no checksums: a bit flipped inside a blob leaves a readable database whose
    # numbers are wrong; the ranges the build guarantees catch it before any arithmetic.
    dst = _copy((pca_db if what == "PCA components" else small_db)[0], tmp_path)
    con = sqlite3.connect(dst)
    if what in ("vocabulary", "PCA components"):
        key = {"vocabulary": "vocabulary", "PCA components": "pca_components"}[what]
        (v,) = con.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        header = bytes(v).partition(b"\n")[0]
        vals = np.abs(np.frombuffer(bytes(v)[len(header) + 1:], np.float32))
        i = int(np.argmax((vals > 1e-3) & (vals < 1.0)))  # such a value flips to > 3e35
        blob = _flip_exponent_bit(bytes(v), len(header) + 1 + 4 * i, 4)
        con.execute("UPDATE meta SET value = ? WHERE key = ?", (blob, key))
    elif what == "global descriptors":
        (g,) = con.execute("SELECT global_desc FROM photos WHERE photo_pk = 1").fetchone()
        i = int(np.argmax(np.abs(np.frombuffer(g, np.float16))))  # a non-zero value
        con.execute("UPDATE photos SET global_desc = ? WHERE photo_pk = 1", (_flip_exponent_bit(g, 2 * i, 2),))
    else:
        (xy,) = con.execute("SELECT xy_px FROM photos WHERE photo_pk = 1").fetchone()
        xs = np.frombuffer(xy, np.float32)
        i = int(np.argmax((xs >= 2.0) & (xs < 640.0)))  # a coordinate of 2-640 px: the flip makes it > 3e19 px
        assert 2.0 <= xs[i] < 640.0
        con.execute("UPDATE photos SET xy_px = ? WHERE photo_pk = 1", (_flip_exponent_bit(xy, 4 * i, 4, 0x20),))
    con.commit()
    con.close()
    with pytest.raises(SceneDatabaseError, match="corrupted scene database") as err:
        with SceneDatabase(dst) as db:
            for k in range(len(db.photos)):
                db.photo_features(k)
    assert what.split()[0] in str(err.value) and str(dst) in str(err.value)


@pytest.mark.parametrize(
    "content", [b"", b"not a database at all" * 100, b"SQLite format 3\x00" + b"\x00" * 100]
)
def test_not_a_database(tmp_path, content):
    p = tmp_path / "bad.sqlite"
    p.write_bytes(content)
    with pytest.raises(SceneDatabaseError):
        SceneDatabase(p)


def test_foreign_sqlite_refused(tmp_path):
    p = tmp_path / "other.sqlite"
    con = sqlite3.connect(p)
    con.execute("CREATE TABLE t (x)")
    con.commit()
    con.close()
    with pytest.raises(SceneDatabaseError, match="not a scenefix"):
        SceneDatabase(p)


def test_missing_database(tmp_path):
    with pytest.raises(SceneDatabaseError, match="not found"):
        SceneDatabase(tmp_path / "nope.sqlite")


def test_failed_build_leaves_nothing_behind(tmp_path):
    specs = _specs(2)
    bad = PhotoSpec(np.zeros((0, 0), np.uint8), "broken", 43.0, 11.0, name="broken.png")
    out = tmp_path / "db.sqlite"
    with pytest.raises(ImageError, match="broken"):
        build_database(specs + [bad], out, progress=False)
    assert list(tmp_path.iterdir()) == []
    # An existing database is not touched by a failed rebuild.
    build_database(specs, out, progress=False)
    before = out.read_bytes()
    with pytest.raises(ImageError):
        build_database([bad], out, progress=False)
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db.sqlite"]


def test_empty_database_gives_no_fix(tmp_path):
    out = tmp_path / "empty.sqlite"
    summary = build_database([], out, progress=False)
    assert summary.n_scenes == 0 and summary.bytes_per_scene == 0
    with Recogniser(out) as rec:
        res = rec.recognise(render_scene(1).image_bgr)
    assert not res.fix and res.reason == NO_CANDIDATE and "empty" in res.detail
    assert res.lat_deg is None and res.scene_id is None


def test_application_id_and_version_written(small_db):
    con = sqlite3.connect(small_db[0])
    assert con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    assert con.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
    con.close()


def test_pca_for_larger_databases(pca_db):
    out = pca_db[0]
    with SceneDatabase(out) as db:
        assert db.global_matrix.shape == (6, 3) and db.pca_components.shape[0] == 3
    with Recogniser(out) as rec:
        res = rec.recognise(render_scene(302, n_signs=2).image_bgr)
    assert res.fix and res.scene_id == "scene-2"


def test_blank_photo_is_kept_but_never_matches(tmp_path):
    good = render_scene(11, n_signs=1)
    specs = [PhotoSpec(np.full((480, 640), 200, np.uint8), "blank", 1.0, 2.0, name="blank.png"),
             PhotoSpec(good.image_bgr, "good", 3.0, 4.0, name="good.png")]
    out = tmp_path / "db.sqlite"
    summary = build_database(specs, out, progress=False)
    assert summary.n_photos == 2
    with Recogniser(out) as rec:
        r = rec.recognise(good.image_bgr)
    assert r.fix and r.scene_id == "good"


def test_missing_vocabulary_is_refused(small_db, tmp_path):
    dst = _copy(small_db[0], tmp_path)
    con = sqlite3.connect(dst)
    con.execute("DELETE FROM meta WHERE key = 'vocabulary'")
    con.commit()
    con.close()
    with pytest.raises(SceneDatabaseError, match="no vocabulary"):
        SceneDatabase(dst)


def test_whole_photo_layout_and_no_build_table_left(tmp_path):
    import sqlite3

    from shared.scenedb.build import BuildConfig

    path = tmp_path / "whole.sqlite"
    build_database(_specs(2), path, BuildConfig(box_features=False), progress=False)
    with SceneDatabase(path) as db:
        assert not db.box_features
        assert np.any(db.photo_features(0).feature_of_kp == -1)  # whole-photo keypoints outside the boxes
    boxed = tmp_path / "boxed.sqlite"
    build_database(_specs(2), boxed, progress=False)
    tables = {r[0] for r in sqlite3.connect(boxed).execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert tables == {"meta", "scenes", "photos", "features"}  # the build-time retrieval table is dropped
