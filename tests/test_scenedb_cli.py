"""``scenefix-db`` build / info / locate: output contracts and exit status."""

from __future__ import annotations

import csv
import json
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from shared.scenedb.cli import main
from shared.scenedb.store import NEWEST_SCHEMA_VERSION, SCHEMA_VERSION
from sitl.synthetic_scenes import render_scene, render_view

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli")
    scenes = [render_scene(400 + i, n_signs=2) for i in range(3)]
    with open(folder / "m.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image", "lat_deg", "lon_deg", "scene_id", "features"])
        for i, s in enumerate(scenes):
            cv2.imwrite(str(folder / f"p{i}.png"), s.image_bgr)
            feats = "; ".join(" ".join(f"{v:g}" for v in b) for b in s.boxes_px)
            w.writerow([f"p{i}.png", 45.0 + 0.001 * i, 7.0, f"scene{i}", feats])
    frame, _ = render_view(scenes[1], 5)
    cv2.imwrite(str(folder / "frame1.jpg"), frame)
    cv2.imwrite(str(folder / "stranger.jpg"), render_view(render_scene(31337, 2), 6)[0])
    db = folder / "db.sqlite"
    assert main(["build", "--manifest", str(folder / "m.csv"), "--out", str(db), "--quiet"]) == 0
    return folder, db


def test_build_prints_summary(built, capsys):
    folder, _ = built
    out = folder / "again.sqlite"
    assert main(["build", "--manifest", str(folder / "m.csv"), "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    for word in ("scenes          3", "features        6", "keypoints", "file size"):
        assert word in text


def test_build_out_may_be_a_folder(built, tmp_path, capsys):
    """--out (or --db) an existing folder, or a name ending in '/': the database is scenes.sqlite in
    it (created); a tiled database's folder without --tiles is refused instead of written into."""
    folder, _ = built
    (tmp_path / "have").mkdir()
    for out, want in ((tmp_path / "have", tmp_path / "have" / "scenes.sqlite"),
                      (f"{tmp_path}/new/", tmp_path / "new" / "scenes.sqlite")):
        assert main(["build", "--manifest", str(folder / "m.csv"), "--db", str(out), "--quiet"]) == 0
        assert f"database        {want}" in capsys.readouterr().out and want.is_file()
    (tmp_path / "tiled").mkdir()
    (tmp_path / "tiled" / "catalogue.json").write_text("{}")
    assert main(["build", "--manifest", str(folder / "m.csv"), "--out", str(tmp_path / "tiled"), "--quiet"]) == 2
    assert "is a tiled database: add --tiles" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "tiled").iterdir()) == ["catalogue.json"]


def test_info(built, capsys):
    _, db = built
    assert main(["info", str(db)]) == 0
    assert "scenes          3" in capsys.readouterr().out
    assert main(["info", str(db), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["scenes"] == 3 and d["features"] == 6 and d["schema_version"] == SCHEMA_VERSION


def test_locate_json_lines(built, capsys):
    folder, db = built
    rc = main(["locate", "--db", str(db), "--json", str(folder / "frame1.jpg"), str(folder / "stranger.jpg")])
    assert rc == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2
    hit, miss = (json.loads(x) for x in lines)
    assert hit["image"].endswith("frame1.jpg") and hit["fix"] is True and hit["scene_id"] == "scene1"
    assert hit["lat_deg"] == pytest.approx(45.001) and hit["lon_deg"] == pytest.approx(7.0)
    assert hit["score"] > 0 and hit["latency_ms"] > 0 and "reason" not in hit
    assert miss["fix"] is False and miss["reason"] in ("below_threshold", "ambiguous", "no_candidate")
    assert miss["lat_deg"] is None


def test_locate_text_and_geofence(built, capsys):
    folder, db = built
    assert main(["locate", "--db", str(db), str(folder / "frame1.jpg")]) == 0
    assert "FIX scene scene1" in capsys.readouterr().out
    assert (
        main(
            [
                "locate",
                "--db",
                str(db),
                "--prior-lat-deg",
                "0",
                "--prior-lon-deg",
                "0",
                "--radius-m",
                "50",
                str(folder / "frame1.jpg"),
            ]
        )
        == 0
    )
    assert "no fix (no_candidate" in capsys.readouterr().out
    assert main(["locate", "--db", str(db), "--radius-m", "50", str(folder / "frame1.jpg")]) == 2


def test_locate_missing_image_is_an_error_but_others_run(built, capsys):
    folder, db = built
    rc = main(["locate", "--db", str(db), "--json", str(folder / "nope.jpg"), str(folder / "frame1.jpg")])
    cap = capsys.readouterr()
    assert rc == 1
    assert "nope.jpg" in cap.err and "not found" in cap.err
    missing, found = (json.loads(line) for line in cap.out.strip().splitlines())
    assert missing["image"].endswith("nope.jpg") and missing["fix"] is False and missing["reason"] == "not_found"
    assert found["fix"] is True


def test_locate_json_gives_every_failed_image_its_line(built, tmp_path, capsys):
    """A photo that is not an image, an empty file, a folder: each a '"fix": false' line with its
    reason, and the images after it still run."""
    folder, db = built
    (tmp_path / "garbage.jpg").write_bytes(b"not a jpeg at all")
    (tmp_path / "empty.png").write_bytes(b"")
    images = [str(tmp_path / "garbage.jpg"), str(tmp_path / "empty.png"), str(tmp_path), str(folder / "frame1.jpg")]
    rc = main(["locate", "--db", str(db), "--json", *images])
    cap = capsys.readouterr()
    lines = [json.loads(line) for line in cap.out.strip().splitlines()]
    assert [d["image"] for d in lines] == images and rc == 1
    for d in lines[:3]:
        assert d["fix"] is False and d["reason"] in ("unreadable", "not_found"), d
    assert lines[-1]["fix"] is True and "Traceback" not in cap.err


def test_locate_bad_databases(built, tmp_path, capsys):
    folder, db = built
    frame = str(folder / "frame1.jpg")
    assert main(["locate", "--db", str(tmp_path / "none.sqlite"), frame]) == 1
    assert "not found" in capsys.readouterr().err
    trunc = tmp_path / "trunc.sqlite"
    trunc.write_bytes(db.read_bytes()[:5000])
    assert main(["locate", "--db", str(trunc), frame]) == 1
    assert "truncated" in capsys.readouterr().err
    newer = tmp_path / "newer.sqlite"
    shutil.copy(db, newer)
    con = sqlite3.connect(newer)
    con.execute(f"PRAGMA user_version={SCHEMA_VERSION + 5}")
    con.commit()
    con.close()
    assert main(["info", str(newer)]) == 1
    err = capsys.readouterr().err
    assert f"schema version {SCHEMA_VERSION + 5}" in err and f"schema version {NEWEST_SCHEMA_VERSION})" in err


def test_build_errors(built, tmp_path, capsys):
    folder, _ = built
    bad = tmp_path / "bad.csv"
    bad.write_text(f"image,lat_deg,lon_deg\n{folder / 'p0.png'},123,7\n")
    out = tmp_path / "out.sqlite"
    assert main(["build", "--manifest", str(bad), "--out", str(out), "--quiet"]) == 1
    assert "line 2: lat_deg 123" in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.glob("*.tmp")) == []


def test_help_and_python_m(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert all(c in text for c in ("build", "info", "locate"))
    with pytest.raises(SystemExit):
        main(["build", "--help"])
    assert "features" in capsys.readouterr().out
    r = subprocess.run(
        [sys.executable, "-m", "shared.scenedb", "locate", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0 and "--json" in r.stdout


def test_build_takes_the_database_as_db_too_and_creates_its_folder(built, tmp_path, capsys):
    """The command-line convention: the database is --db (build's --out, kept); a missing folder is created."""
    folder, _ = built
    out = tmp_path / "new" / "site" / "scenes.sqlite"
    assert main(["build", "--manifest", str(folder / "m.csv"), "--db", str(out), "-q"]) == 0
    assert main(["info", "--db", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["scenes"] == 3
