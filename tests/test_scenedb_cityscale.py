"""City scale (issue 26): the per-photo build work on a real dask.distributed LocalCluster, failed
photos reported and a build resumed, a tiled database that gives the single-file build's fixes,
the tile window swapping tiles in the background while frames keep being recognised, and the
FAISS index against the exact scan."""

from __future__ import annotations

import csv
import json
import threading

import cv2
import numpy as np
import pytest

from shared.scenedb.build import FeatureSpec, PhotoSpec, build_database
from shared.scenedb.cli import main as db_main
from shared.scenedb.errors import ImageError
from shared.scenedb.parallel import build_parallel, dask_client, extract_photos
from shared.scenedb.recognise import Recogniser
from shared.scenedb.retrieval import GlobalIndex
from shared.scenedb.store import SceneDatabase
from shared.scenedb.tiles import Catalogue, TiledRecogniser, TileWindow, open_tiles, tile_index
from sitl.synthetic_scenes import render_scene, render_view

N_SCENES = 24
TILE_DEG = 0.002  # ~220 m: the scenes, 55 m apart, fall in 6 tiles


def _lat(i: int) -> float:
    return 43.46 + 0.0005 * i


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    root = tmp_path_factory.mktemp("city")
    scenes, specs = [], []
    for i in range(N_SCENES):
        s = render_scene(5000 + i, n_signs=1 + i % 3)
        path = root / f"s{i:02d}.png"
        cv2.imwrite(str(path), s.image_bgr)
        feats = tuple(FeatureSpec(b, _lat(i), 11.88) for b in s.boxes_px)
        scenes.append(s)
        specs.append(PhotoSpec(str(path), f"s{i}", _lat(i), 11.88, None, feats, name=path.name))
    serial = root / "serial.sqlite"
    build_database(specs, serial, progress=False)
    with dask_client(workers=2) as client:
        assert len(client.scheduler_info()["workers"]) == 2
        report = extract_photos(specs, build_config(), client)
    assert not report.failures and report.workers == 2
    return root, scenes, specs, serial, report


def build_config():
    from shared.scenedb.build import BuildConfig

    return BuildConfig()


def test_dask_extraction_writes_the_serial_database(survey, tmp_path):
    root, _, specs, serial, report = survey
    out = tmp_path / "dask.sqlite"
    build_database(specs, out, progress=False, extracts=report.extracts)
    with SceneDatabase(serial) as a, SceneDatabase(out) as b:
        assert np.array_equal(a.global_matrix, b.global_matrix)
        assert np.array_equal(a.vocabulary, b.vocabulary)
        for i in range(len(a.photos)):
            fa, fb = a.photo_features(i), b.photo_features(i)
            assert np.array_equal(fa.xy_px, fb.xy_px) and np.array_equal(fa.root_sift, fb.root_sift)


def test_tiled_database_gives_the_single_file_fixes(survey, tmp_path):
    root, scenes, specs, serial, report = survey
    from shared.scenedb.tiles import build_tiled

    cat = build_tiled(specs, report.extracts, tmp_path / "tiled", tile_deg=TILE_DEG)
    assert len(cat.tiles) == len({tile_index(_lat(i), 11.88, TILE_DEG) for i in range(N_SCENES)}) >= 5
    assert sum(t.n_scenes for t in cat.tiles.values()) == N_SCENES
    same = 0
    with Recogniser(serial) as one, Recogniser(tmp_path / "tiled") as tiled:
        assert len(tiled.db.photos) == N_SCENES
        for i, s in enumerate(scenes):
            frame = render_view(s, 77 + i)[0]
            a, b = one.recognise(frame), tiled.recognise(frame)
            assert (a.fix, a.scene_id, a.reason) == (b.fix, b.scene_id, b.reason), i
            if a.fix:
                assert (a.lat_deg, a.lon_deg) == pytest.approx((b.lat_deg, b.lon_deg), abs=1e-12)
                same += a.scene_id == f"s{i}"
    assert same >= N_SCENES - 2
    # one tile rebuilt alone keeps the others (and the shared retrieval model) untouched
    before = {k: (tmp_path / "tiled" / t.file).stat().st_mtime_ns for k, t in cat.tiles.items()}
    key = tile_index(_lat(3), 11.88, TILE_DEG)
    idx = [i for i in range(N_SCENES) if tile_index(_lat(i), 11.88, TILE_DEG) == key]
    cat2 = build_tiled([specs[i] for i in idx], [report.extracts[i] for i in idx], tmp_path / "tiled")
    after = {k: (tmp_path / "tiled" / t.file).stat().st_mtime_ns for k, t in cat2.tiles.items()}
    assert set(after) == set(before)
    assert [k for k in before if before[k] != after[k]] == [key]
    with Recogniser(tmp_path / "tiled") as tiled:
        assert tiled.recognise(render_view(scenes[3], 5)[0]).scene_id == "s3"


def test_a_failed_photo_is_named_and_the_build_resumes(survey, tmp_path):
    root, _, specs, _, _ = survey
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    photos = list(specs[:6]) + [PhotoSpec(str(bad), "broken", 43.0, 11.0, name="broken.png")]
    out, parts = tmp_path / "db.sqlite", tmp_path / "parts"
    with pytest.raises(ImageError, match="broken.png") as exc:
        build_parallel(photos, out, workers=0, resume_dir=parts, progress=False)
    assert "1 photo(s) failed" in str(exc.value) and not out.exists()
    assert len(list(parts.glob("*.npz"))) == 6  # the extracted ones are kept
    cv2.imwrite(str(bad), render_scene(9, n_signs=1).image_bgr)  # the photo fixed: the build resumes
    summary, report = build_parallel(photos, out, workers=0, resume_dir=parts, progress=False)
    assert report.from_cache == 6 and not report.failures and summary.n_photos == 7
    assert not parts.exists()
    # with --skip-failed a broken photo is left out and listed, the rest is built
    bad.write_bytes(b"garbage")
    summary, report = build_parallel(photos, tmp_path / "skip.sqlite", workers=0, resume_dir=tmp_path / "p2",
                                     skip_failed=True, progress=False)
    assert summary.n_photos == 6 and [f[0] for f in report.failures] == ["broken.png"]


def test_tile_window_swaps_in_the_background_without_missing_a_frame(survey, tmp_path):
    root, scenes, specs, _, report = survey
    from shared.scenedb.tiles import build_tiled

    build_tiled(specs, report.extracts, tmp_path / "tiled", tile_deg=TILE_DEG)
    window = TileWindow(tmp_path / "tiled", 150.0, Recogniser)
    window.update(_lat(0), 11.88, wait=True)
    assert window.recogniser() is not None and len(window.tiles) <= 2
    frames = [render_view(scenes[i], 300 + i)[0] for i in range(N_SCENES)]
    results, errors, stop = [], [], threading.Event()

    def frame_loop():
        k = 0
        while not stop.is_set() and k < 400:
            with window.use() as rec:
                try:
                    results.append(rec is not None and rec.recognise(frames[k % N_SCENES]) is not None)
                except Exception as exc:  # noqa: BLE001 - any failure is the test's finding
                    errors.append(repr(exc))
            k += 1

    t = threading.Thread(target=frame_loop)
    t.start()
    for i in range(0, N_SCENES, 4):  # the vehicle drives along the survey
        window.update(_lat(i), 11.88, wait=True)
    stop.set()
    t.join()
    window.close()
    assert not errors, errors[:3]
    assert results and all(results)
    assert window.swaps >= 4


def test_tiled_recogniser_follows_the_prior(survey, tmp_path):
    root, scenes, specs, _, report = survey
    from shared.scenedb.tiles import build_tiled

    build_tiled(specs, report.extracts, tmp_path / "tiled", tile_deg=TILE_DEG)
    with TiledRecogniser(tmp_path / "tiled", 120.0, Recogniser, start_latlon=(_lat(0), 11.88)) as rec:
        far = N_SCENES - 1
        first = rec.recognise(render_view(scenes[far], 1)[0])  # not loaded yet: no fix there
        assert not first.fix or first.scene_id != f"s{far}"
        rec.recognise(render_view(scenes[far], 1)[0], prior_lat_deg=_lat(far), prior_lon_deg=11.88, radius_m=60.0)
        rec.window.update(_lat(far), 11.88, wait=True)
        res = rec.recognise(render_view(scenes[far], 2)[0], prior_lat_deg=_lat(far), prior_lon_deg=11.88,
                            radius_m=60.0)
        assert res.fix and res.scene_id == f"s{far}"


def test_cli_builds_a_tiled_database_on_two_workers(survey, tmp_path, capsys, caplog):
    import logging

    root, _, specs, _, _ = survey
    manifest = tmp_path / "m.csv"
    with open(manifest, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image", "lat_deg", "lon_deg"])
        for s in specs[:8]:
            w.writerow([s.image, s.lat_deg, s.lon_deg])
    out = tmp_path / "city"
    with caplog.at_level(logging.INFO):
        assert db_main(["build", "--manifest", str(manifest), "--out", str(out), "--tiles", "--tile-deg",
                        str(TILE_DEG), "--workers", "2", "--quiet"]) == 0
    # the cluster's start and stop (about 40 INFO lines of dask's scheduler) only with -v
    assert not [r for r in caplog.records if r.name.startswith("distributed") and r.levelno < logging.WARNING]
    text = capsys.readouterr().out
    assert "with 2 worker(s)" in text and "tiled database" in text
    cat = Catalogue.load(out)
    assert sum(t.n_photos for t in cat.tiles.values()) == 8
    assert db_main(["info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert info["photos"] == 8 and info["tiles"] == len(cat.tiles) and info["catalogue_schema"] == 2
    assert info["retrieval_model_bytes"] == (out / "retrieval.npz").stat().st_size
    assert db_main(["locate", "--db", str(out), "--json", "--prior-lat-deg", str(_lat(2)), "--prior-lon-deg",
                    "11.88", "--radius-m", "80", specs[2].image]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["fix"] and line["scene_id"] == specs[2].image
    with open_tiles(out) as merged:
        assert len(merged.photos) == 8


def test_faiss_indexes_against_the_exact_scan():
    pytest.importorskip("faiss")
    rng = np.random.default_rng(0)
    base = rng.normal(size=(3000, 64)).astype(np.float32)
    base /= np.linalg.norm(base, axis=1, keepdims=True)
    q = base[:50] + 0.05 * rng.normal(size=(50, 64)).astype(np.float32)
    exact = GlobalIndex(base, faiss_min_photos=10**9)
    flat = GlobalIndex(base, faiss_min_photos=1000)
    hnsw = GlobalIndex(base, faiss_min_photos=1000, faiss_index="hnsw")
    assert (exact.backend, flat.backend, hnsw.backend) == ("exact", "faiss-flat", "faiss-hnsw")
    hits = 0
    for v in q:
        e, se = exact.search(v, 6)
        f, sf = flat.search(v, 6)
        assert f.tolist() == e.tolist() and sf == pytest.approx(se, abs=1e-5)  # flat: the same exact scan
        a, _ = hnsw.search(v, 6)
        hits += len(set(e.tolist()) & set(a.tolist()))
    assert hits / (6 * len(q)) >= 0.95  # easy data (the benchmark's whitened VLADs are not: README)
    # a geofence (allowed mask) is searched exactly, whatever the index
    allowed = np.zeros(len(base), bool)
    allowed[100:200] = True
    e, _ = exact.search(q[0], 6, allowed)
    for index in (flat, hnsw):
        assert index.search(q[0], 6, allowed)[0].tolist() == e.tolist()
    with pytest.raises(ValueError, match="faiss_index"):
        GlobalIndex(base, faiss_index="ivf")


# --- the shared retrieval model: stored once, tiles refer to it (catalogue schema 2, tiles schema 3) ---------

def _tile_groups(specs):
    groups = {}
    for i, s in enumerate(specs):
        groups.setdefault(tile_index(s.lat_deg, s.lon_deg, TILE_DEG), []).append(i)
    return groups


def test_tiles_refer_to_the_one_stored_retrieval_model(survey, tmp_path, capsys):
    import sqlite3

    from shared.scenedb.errors import SceneDatabaseError
    from shared.scenedb.store import TILE_SCHEMA_VERSION
    from shared.scenedb.tiles import CATALOGUE_SCHEMA, build_tiled

    _, scenes, specs, serial, report = survey
    cat = build_tiled(specs, report.extracts, tmp_path / "tiled", tile_deg=TILE_DEG)
    d = json.loads((tmp_path / "tiled" / "catalogue.json").read_text())
    model, sha = cat.retrieval_model()
    assert d["schema"] == CATALOGUE_SCHEMA == 2 and d["retrieval"] == {"file": "retrieval.npz", "sha256": sha}
    with SceneDatabase(serial) as one:
        assert np.array_equal(model.vocabulary, one.vocabulary)
    for t in cat.tiles.values():
        con = sqlite3.connect(tmp_path / "tiled" / t.file)
        keys = {k for (k,) in con.execute("SELECT key FROM meta")}
        assert con.execute("PRAGMA user_version").fetchone()[0] == TILE_SCHEMA_VERSION
        con.close()
        assert not keys & {"vocabulary", "pca_mean", "pca_components"} and "retrieval_model_ref" in keys
    with open_tiles(tmp_path / "tiled") as merged:  # one model in memory for every tile
        assert all(db.vocabulary is merged.dbs[0].vocabulary for db in merged.dbs)
    # a tile on its own is refused and told where its model is
    tile = tmp_path / "tiled" / next(iter(cat.tiles.values())).file
    with pytest.raises(SceneDatabaseError, match="tile of a tiled database.*retrieval.npz.*open that folder"):
        SceneDatabase(tile)
    assert db_main(["info", str(tile)]) == 1
    assert "open that folder" in capsys.readouterr().err
    # a retrieval.npz that is not the tiles' model (another build's) is refused, not used
    other = build_tiled(specs[:12], report.extracts[:12], tmp_path / "other", tile_deg=TILE_DEG)
    (tmp_path / "tiled" / "retrieval.npz").write_bytes((tmp_path / "other" / "retrieval.npz").read_bytes())
    assert other.retrieval_sha256 != sha
    with pytest.raises(SceneDatabaseError, match="not the one the catalogue and its tiles were built with"):
        open_tiles(tmp_path / "tiled")
    # and a tile opened with another build's model names the mismatch
    with pytest.raises(SceneDatabaseError, match="belongs to another build"):
        SceneDatabase(tile, retrieval_model=model, retrieval_sha256=other.retrieval_sha256)


def test_schema_1_tiled_database_still_reads_and_upgrades_tile_by_tile(survey, tmp_path):
    """The first tiled builds (catalogue schema 1) stored the model in every tile: such a folder
    gives the same fixes, and a tile rebuilt there is written the new way beside the old ones."""
    from shared.scenedb.tiles import build_tiled

    _, scenes, specs, _, report = survey
    new = build_tiled(specs, report.extracts, tmp_path / "new", tile_deg=TILE_DEG)
    old = tmp_path / "old"
    build_tiled(specs, report.extracts, old, tile_deg=TILE_DEG)
    model, _ = new.retrieval_model()
    for key, idx in _tile_groups(specs).items():  # each tile self-contained, as schema 1 wrote them
        build_database([specs[i] for i in idx], old / new.tiles[key].file, progress=False,
                       extracts=[report.extracts[i] for i in idx], retrieval_model=model)
    d = json.loads((old / "catalogue.json").read_text())
    del d["retrieval"]
    d["schema"] = 1
    (old / "catalogue.json").write_text(json.dumps(d))
    assert Catalogue.load(old).retrieval_sha256 is None
    frames = [render_view(s, 900 + i)[0] for i, s in enumerate(scenes)]
    with Recogniser(tmp_path / "new") as a, Recogniser(old) as b:
        for f in frames:
            ra, rb = a.recognise(f), b.recognise(f)
            assert (ra.fix, ra.scene_id, ra.reason) == (rb.fix, rb.scene_id, rb.reason)
    key = tile_index(_lat(3), 11.88, TILE_DEG)
    idx = _tile_groups(specs)[key]
    cat = build_tiled([specs[i] for i in idx], [report.extracts[i] for i in idx], old)
    assert cat.schema == 2 and cat.retrieval_sha256 == new.retrieval_sha256
    assert json.loads((old / "catalogue.json").read_text())["schema"] == 2
    with open_tiles(old) as merged:
        versions = {n: db.schema_version for n, db in zip(merged.names, merged.dbs, strict=True)}
    assert versions.pop(cat.tiles[key].tile) == 3 and set(versions.values()) == {2}
    with Recogniser(old) as b, Recogniser(tmp_path / "new") as a:
        for f in frames:
            ra, rb = a.recognise(f), b.recognise(f)
            assert (ra.fix, ra.scene_id, ra.reason) == (rb.fix, rb.scene_id, rb.reason)


def test_newer_or_damaged_catalogue_refused_clearly(survey, tmp_path):
    from shared.scenedb.errors import SceneDatabaseError
    from shared.scenedb.tiles import build_tiled

    _, _, specs, _, report = survey
    build_tiled(specs[:6], report.extracts[:6], tmp_path / "t", tile_deg=TILE_DEG)
    path = tmp_path / "t" / "catalogue.json"
    d = json.loads(path.read_text())
    path.write_text(json.dumps({**d, "schema": 3}))
    with pytest.raises(SceneDatabaseError, match="catalogue schema 3 is newer than this scenefix reads"):
        Catalogue.load(tmp_path / "t")
    path.write_text(json.dumps({k: v for k, v in d.items() if k != "retrieval"}))
    with pytest.raises(SceneDatabaseError, match="damaged tile catalogue"):
        Catalogue.load(tmp_path / "t")
    path.write_text("[1, 2]")
    with pytest.raises(SceneDatabaseError, match="not a tile catalogue"):
        Catalogue.load(tmp_path / "t")


def test_recogniser_on_the_faiss_indexes_gives_the_exact_scan_fixes(survey):
    """``RecogniserConfig.faiss_min_photos`` puts the retrieval on faiss (the product does from
    50 000 photos, the flat scan; the city-scale benchmark compares the three at 1 000 to 100 000
    scenes): on a small database both give the numpy scan's shortlist, so the fixes are the same."""
    pytest.importorskip("faiss")
    from shared.scenedb.recognise import RecogniserConfig

    _, scenes, _, serial, _ = survey
    with SceneDatabase(serial) as db:
        exact = Recogniser(db)
        flat = Recogniser(db, RecogniserConfig(faiss_min_photos=0))
        hnsw = Recogniser(db, RecogniserConfig(faiss_min_photos=0, faiss_index="hnsw"))
        assert [r.index.backend for r in (exact, flat, hnsw)] == ["exact", "faiss-flat", "faiss-hnsw"]
        for i, s in enumerate(scenes):
            frame = render_view(s, 500 + i)[0]
            a = exact.recognise(frame)
            for b in (flat.recognise(frame), hnsw.recognise(frame)):
                assert (a.fix, a.scene_id, a.reason) == (b.fix, b.scene_id, b.reason), i
    with pytest.raises(ValueError, match="faiss_index"):
        RecogniserConfig(faiss_index="ivf")


def test_benchmark_distractor_entries_make_a_valid_database(survey, tmp_path):
    """benchmarks.scenedb_cityscale grows a real database with distractor entries (real features of
    other renders): the result opens with every check of the store, and the real scenes still fix."""
    from benchmarks.scenedb_cityscale import build_with_distractors
    from shared.scenedb.build import BuildConfig, extract_photo

    _, scenes, _, serial, _ = survey
    pool = []
    for j in range(3):
        s = render_scene(777_000 + j, n_signs=1 + j)
        pool.append(extract_photo(PhotoSpec(s.image_bgr, f"p{j}", 0.0, 0.0, None,
                                            tuple(FeatureSpec(b) for b in s.boxes_px), name=f"p{j}"), BuildConfig()))
    out = tmp_path / "grown.sqlite"
    build_with_distractors(serial, N_SCENES + 40, pool, out)
    with SceneDatabase(out) as db, SceneDatabase(serial) as base:
        assert len(db.scenes) == N_SCENES + 40 and len(db.photos) == N_SCENES + 40
        assert np.array_equal(db.global_matrix[:N_SCENES], base.global_matrix)
        d = db.photo_features(N_SCENES + 5)
        assert 0 < len(d.xy_px) < max(len(e.stored) for e in pool)
        with Recogniser(db) as rec:
            res = rec.recognise(render_view(scenes[4], 41)[0])
        assert res.fix and res.scene_id == "s4"
