"""Real photos from ../shared/data: Oxford graf homographies, Arezzo open-set rejection and
self-retrieval. Skipped when the data folder is absent (a fresh clone)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from shared.scenedb.build import PhotoSpec, build_database, build_from_manifest
from shared.scenedb.matching import corner_error_px, estimate_homography
from shared.scenedb.recognise import Recogniser

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
GRAF = DATA / "homography" / "oxford_graf"
GEOTAGGED = DATA / "geotagged"


def _need(path: Path) -> None:
    if not path.exists():
        pytest.skip(f"real test data not available: {path} is absent")


@pytest.mark.parametrize("k", [2, 3, 4])
def test_graf_homography_within_3px(k):
    _need(GRAF / f"img{k}.ppm")
    h = estimate_homography(GRAF / "img1.ppm", GRAF / f"img{k}.ppm")
    assert h is not None
    H_true = np.loadtxt(GRAF / f"H1to{k}p")
    err = corner_error_px(h.H_query_from_ref, H_true, 800, 640)
    assert err.max() <= 3.0, f"img{k}: corner errors {np.round(err, 2)} px"


def test_graf_coarse_stage_is_close_and_refinement_helps():
    _need(GRAF / "img3.ppm")
    H_true = np.loadtxt(GRAF / "H1to3p")
    coarse = estimate_homography(GRAF / "img1.ppm", GRAF / "img3.ppm", precise=False)
    fine = estimate_homography(GRAF / "img1.ppm", GRAF / "img3.ppm")
    e_coarse = corner_error_px(coarse.H_query_from_ref, H_true, 800, 640).max()
    e_fine = corner_error_px(fine.H_query_from_ref, H_true, 800, 640).max()
    assert e_coarse < 15.0 and e_fine < e_coarse


def test_graf_img6_not_confused():
    # img6 is too oblique for SIFT: there must be no confident (many-inlier) wrong homography.
    _need(GRAF / "img6.ppm")
    h = estimate_homography(GRAF / "img1.ppm", GRAF / "img6.ppm", precise=False)
    if h is not None:
        err = corner_error_px(h.H_query_from_ref, np.loadtxt(GRAF / "H1to6p"), 800, 640).max()
        assert h.n_inliers < 30 or err < 10


@pytest.fixture(scope="module")
def arezzo_db(tmp_path_factory):
    _need(GEOTAGGED / "gps_index.csv")
    rows = [r for r in csv.DictReader(open(GEOTAGGED / "gps_index.csv")) if "DSCN" in r["path"]]
    assert len(rows) == 9
    folder = tmp_path_factory.mktemp("arezzo")
    manifest = folder / "arezzo.csv"
    with open(manifest, "w", newline="") as fh:  # no lat/lon columns: EXIF GPS is read
        w = csv.writer(fh)
        w.writerow(["image"])
        for r in rows:
            w.writerow([r["path"]])
    out = folder / "arezzo.sqlite"
    summary = build_from_manifest(manifest, out, images_root=DATA, progress=False)
    assert summary.n_scenes == 9
    rec = Recogniser(out)
    yield rows, rec
    rec.close()


def test_arezzo_photo_returns_itself(arezzo_db):
    rows, rec = arezzo_db
    for r in rows:
        res = rec.recognise(DATA / r["path"])
        assert res.fix, (r["path"], res.reason, res.detail)
        assert res.scene_id == r["path"]
        assert res.lat_deg == pytest.approx(float(r["lat"]), abs=1e-6)
        assert res.lon_deg == pytest.approx(float(r["lon"]), abs=1e-6)


@pytest.mark.parametrize(
    "other",
    [
        "opensfm_berlin/01.jpg",
        "opensfm_berlin/02.jpg",
        "opensfm_berlin/03.jpg",
        "exif_samples_gps/HMD_Nokia_8.3_5G.jpg",
    ],
)
def test_other_cities_give_no_fix(arezzo_db, other):
    _, rec = arezzo_db
    res = rec.recognise(GEOTAGGED / other)
    assert not res.fix, (other, res.scene_id, res.score)
    assert res.reason in ("below_threshold", "ambiguous", "no_candidate")


def test_arezzo_photo_altered_still_found(arezzo_db):
    # A darker, rotated, slightly zoomed re-shot of a database photo is still recognised.
    import cv2

    rows, rec = arezzo_db
    img = cv2.imread(str(DATA / rows[0]["path"]))
    M = cv2.getRotationMatrix2D((320, 240), 8.0, 1.15)
    shot = cv2.warpAffine(img, M, (640, 480), borderMode=cv2.BORDER_REFLECT)
    shot = np.clip(shot.astype(np.float32) * 0.6 + 10, 0, 255).astype(np.uint8)
    res = rec.recognise(shot)
    assert res.fix and res.scene_id == rows[0]["path"]


def test_berlin_db_does_not_claim_arezzo(tmp_path):
    _need(GEOTAGGED / "opensfm_berlin" / "01.jpg")
    specs = [
        PhotoSpec(
            str(GEOTAGGED / "opensfm_berlin" / f"0{i}.jpg"), f"berlin{i}", 52.5189, 13.4003, name=f"0{i}.jpg"
        )
        for i in (1, 2, 3)
    ]
    out = tmp_path / "berlin.sqlite"
    build_database(specs, out, progress=False)
    with Recogniser(out) as rec:
        for p in sorted((GEOTAGGED / "exif_samples_gps").glob("DSCN*.jpg"))[:4]:
            assert not rec.recognise(p).fix, p
