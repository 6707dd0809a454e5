"""Manifest parsing and the build stage (incl. the EXIF GPS fallback on real photos)."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import pytest

from shared.scenedb.build import build_from_manifest, parse_features, parse_manifest
from shared.scenedb.errors import ManifestError
from shared.scenedb.exif import read_exif_gps
from shared.scenedb.store import SceneDatabase
from sitl.synthetic_scenes import render_scene

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
GEOTAGGED = DATA / "geotagged"
needs_geotagged = pytest.mark.skipif(
    not (GEOTAGGED / "gps_index.csv").is_file(), reason=f"real photos not available ({GEOTAGGED} is absent)"
)


def _write_images(folder: Path, n: int) -> list[str]:
    names = []
    for i in range(n):
        s = render_scene(700 + i, n_signs=2)
        name = f"scene{i}.png"
        cv2.imwrite(str(folder / name), s.image_bgr)
        names.append(name)
    return names


def _manifest(path: Path, header: list[str], rows: list[list]) -> Path:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    return path


def test_parse_features_forms():
    compact = parse_features("10 20 110 70 43.1 11.2; 5,5,50,40", "m, line 2")
    assert (
        compact[0].box_px == (10, 20, 110, 70) and compact[0].lat_deg == 43.1 and compact[1].lat_deg is None
    )
    js = parse_features('[{"box": [10, 20, 110, 70], "lat_deg": 43.1, "lon_deg": 11.2}, [5, 5, 50, 40]]', "m")
    assert js == compact
    assert parse_features("", "m") == ()


@pytest.mark.parametrize(
    "cell, msg",
    [
        ("10 20 5 70", "x0 < x1"),
        ("1 2 3", "expected x0 y0 x1 y1"),
        ("1 2 30 40 95 11", "lat_deg 95"),
        ("[{bad json", "not valid JSON"),
        ("1 2 x 4", "not a number"),
        ('[{"box": [1, 2, "a", 4]}]', "non-numeric"),
    ],
)
def test_parse_features_errors(cell, msg):
    with pytest.raises(ManifestError, match=msg):
        parse_features(cell, "m.csv, line 3")


def test_manifest_errors_name_the_row(tmp_path):
    names = _write_images(tmp_path, 2)
    bad_lat = _manifest(
        tmp_path / "a.csv", ["image", "lat_deg", "lon_deg"], [[names[0], 43.0, 11.0], [names[1], 91.5, 11.0]]
    )
    with pytest.raises(ManifestError, match=r"a\.csv, line 3: lat_deg 91\.5 is outside \[-90, 90\]"):
        parse_manifest(bad_lat)
    missing = _manifest(
        tmp_path / "b.csv",
        ["image", "lat_deg", "lon_deg"],
        [[names[0], 43.0, 11.0], ["nope.png", 43.0, 11.0]],
    )
    with pytest.raises(ManifestError, match=r"b\.csv, line 3: image file not found: .*nope\.png"):
        parse_manifest(missing)
    no_image_col = _manifest(tmp_path / "c.csv", ["file", "lat_deg", "lon_deg"], [[names[0], 1, 2]])
    with pytest.raises(ManifestError, match="unknown column 'file': did you mean 'image'"):
        parse_manifest(no_image_col)
    no_image_col = _manifest(tmp_path / "c2.csv", ["photo", "lat_deg", "lon_deg"], [[names[0], 1, 2]])
    with pytest.raises(ManifestError, match="'image' column"):
        parse_manifest(no_image_col)
    half = _manifest(tmp_path / "d.csv", ["image", "lat_deg"], [[names[0], 1]])
    with pytest.raises(ManifestError, match="together"):
        parse_manifest(half)
    no_gps = _manifest(tmp_path / "e.csv", ["image"], [[names[0]]])  # PNG: no EXIF
    with pytest.raises(ManifestError, match="line 2: no lat_deg/lon_deg and no EXIF GPS"):
        parse_manifest(no_gps)
    with pytest.raises(ManifestError, match="manifest not found"):
        parse_manifest(tmp_path / "zzz.csv")


def test_manifest_columns_with_the_wrong_name_are_refused_or_warned(tmp_path, caplog):
    """``lat`` / ``lon`` were silently ignored and the photo's EXIF GPS won (issue #24)."""
    names = _write_images(tmp_path, 1)
    wrong = _manifest(tmp_path / "w.csv", ["image", "lat", "lon"], [[names[0], 43.0, 11.0]])
    with pytest.raises(ManifestError, match="unknown column 'lat': did you mean 'lat_deg'"):
        parse_manifest(wrong)
    extra = _manifest(tmp_path / "x.csv", ["image", "lat_deg", "lon_deg", "heading_dg", "notes"],
                      [[names[0], 43.0, 11.0, 90, "x"]])
    with caplog.at_level("WARNING", logger="shared.scenedb.build"):
        assert len(parse_manifest(extra)) == 1
    assert "'heading_dg' is not a manifest column and is ignored (did you mean 'heading_deg'?)" in caplog.text
    assert "'notes' is not a manifest column" in caplog.text


def test_build_groups_scenes_and_stores_features(tmp_path):
    names = _write_images(tmp_path, 3)
    s0 = render_scene(700, n_signs=2)
    feats = "; ".join(" ".join(str(v) for v in b) for b in s0.boxes_px)
    m = _manifest(
        tmp_path / "m.csv",
        ["image", "lat_deg", "lon_deg", "heading_deg", "scene_id", "features"],
        [
            [names[0], 43.0, 11.0, 370, "A", feats],
            [names[1], 43.0001, 11.0, "", "A", ""],
            [names[2], 44.0, 12.0, "", "", ""],
        ],
    )
    out = tmp_path / "db.sqlite"
    summary = build_from_manifest(m, out, progress=False)
    assert (summary.n_scenes, summary.n_photos, summary.n_features) == (2, 3, 4)
    with SceneDatabase(out) as db:
        a = db.scenes[0]
        assert (
            a.scene_id == "A"
            and a.lat_deg == pytest.approx(43.00005)
            and a.heading_deg == pytest.approx(10.0)
        )
        assert db.scenes[1].scene_id == names[2]
        assert [len(p.features) for p in db.photos] == [2, 1, 1]
        assert db.photos[1].features[0].box_px == (0, 0, 640, 480)
    assert [p.name for p in tmp_path.iterdir() if p.suffix == ".tmp"] == []


def test_images_root(tmp_path):
    img_dir = tmp_path / "imgs"
    img_dir.mkdir()
    names = _write_images(img_dir, 1)
    m = _manifest(tmp_path / "m.csv", ["image", "lat_deg", "lon_deg"], [[names[0], 1.0, 2.0]])
    with pytest.raises(ManifestError, match="not found"):
        parse_manifest(m)
    assert len(parse_manifest(m, images_root=img_dir)) == 1


@needs_geotagged
def test_exif_gps_matches_index():
    rows = list(csv.DictReader(open(GEOTAGGED / "gps_index.csv")))
    assert len(rows) >= 10
    for r in rows:
        g = read_exif_gps(DATA / r["path"])
        assert g is not None, r["path"]
        assert g.lat_deg == pytest.approx(float(r["lat"]), abs=1e-6)
        assert g.lon_deg == pytest.approx(float(r["lon"]), abs=1e-6)
        if r["alt_m"]:
            assert g.alt_m == pytest.approx(float(r["alt_m"]), abs=0.5)


def test_exif_absent_or_broken(tmp_path):
    png = tmp_path / "a.png"
    cv2.imwrite(str(png), render_scene(1).image_bgr)
    assert read_exif_gps(png) is None
    jpg = tmp_path / "a.jpg"
    cv2.imwrite(str(jpg), render_scene(1).image_bgr)
    assert read_exif_gps(jpg) is None  # OpenCV writes no EXIF
    broken = tmp_path / "b.jpg"
    broken.write_bytes(
        b"\xff\xd8\xff\xe1\x00\x20Exif\x00\x00MM\x00\x2a\x00\x00\x00\x08\xff\xff" + b"\x00" * 10
    )
    assert read_exif_gps(broken) is None


@needs_geotagged
def test_manifest_without_latlon_reads_exif(tmp_path):
    m = _manifest(tmp_path / "m.csv", ["image"], [["exif_samples_gps/DSCN0010.jpg"]])
    specs = parse_manifest(m, images_root=GEOTAGGED)
    assert specs[0].lat_deg == pytest.approx(43.4674483, abs=1e-6)
    assert specs[0].lon_deg == pytest.approx(11.8851267, abs=1e-6)
