"""``scenefix-ground --frames DIR``: a folder of photos through the whole ground pipeline, dry.

Synthetic photos (written here) for the folder camera's times and its bad input; a database built
from synthetic photos for the whole path to GPS_INPUT; the real Lund street walk of ../shared/data
(even photos = the survey, odd = the walk) for the plumbing on real photos. No assertion here
depends on how many real photos the recogniser fixes (being reworked, issue #19).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from ground.cli import main
from ground.sources import FolderCamera, FramesError, photo_times_s
from shared.mavlink.link import SimClock

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
LUND = DATA / "geotagged" / "opensfm_lund"


def _photos(folder: Path, names, seed: int = 0, size=(240, 320)) -> list[Path]:
    """Textured photos (distinct per name: random blobs, SIFT finds plenty in each)."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    out = []
    for name in names:
        img = cv2.GaussianBlur(rng.integers(0, 256, (size[0] // 8, size[1] // 8, 3), dtype=np.uint8), (3, 3), 0)
        img = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_CUBIC)
        path = folder / name
        ok, buf = cv2.imencode(path.suffix.lower(), img)
        assert ok
        path.write_bytes(buf.tobytes())
        out.append(path)
    return out


def _frames(cam: FolderCamera, clock: SimClock, until_s: float) -> list:
    got = []
    while clock.monotonic_s() <= until_s:
        f = cam.read(0.0)
        if f is not None:
            got.append((cam.last_image, f))
        clock.advance(0.1)
    return got


# --- times -----------------------------------------------------------------------------------
def test_timestamps_file_gives_the_times_in_name_order(tmp_path):
    _photos(tmp_path, ["b.jpg", "a.png", "c.JPG"])
    (tmp_path / "notes.txt").write_text("not a photo")
    (tmp_path / "timestamps.csv").write_text("image,t_s\nc.JPG,12.5\na.png,10.0\nb.jpg,11.25\n")
    times, source = photo_times_s(sorted(p for p in tmp_path.iterdir() if p.suffix.lower() != ".txt"
                                         and p.suffix != ".csv"), None, 1.0)
    assert times == [0.0, 1.25, 2.5] and source.endswith("timestamps.csv")
    clock = SimClock()
    cam = FolderCamera(tmp_path, clock, t0_s=0.0)
    got = _frames(cam, clock, 3.0)
    assert [n for n, _ in got] == ["a.png", "b.jpg", "c.JPG"]
    assert [f.t_s for _, f in got] == [0.0, 1.25, 2.5]
    for _, f in got:  # a photo: colour, no depth (all invalid), no IMU, intrinsics of its size
        assert f.imu == () and not f.depth_raw.any() and f.depth_raw.shape == f.color_bgr.shape[:2]
        assert f.intrinsics.width_px == 320 and f.intrinsics.cx_px == 160.0
        assert f.intrinsics.fx_px == pytest.approx(160.0 / math.tan(math.radians(65.0) / 2))


def test_without_timestamps_exif_times_then_the_fixed_rate(tmp_path):
    from PIL import Image

    for k, sec in enumerate((5, 7, 12)):
        exif = Image.Exif()
        exif[0x8769] = {36867: f"2026:05:01 10:00:{sec:02d}"}  # DateTimeOriginal in the Exif sub-IFD
        Image.fromarray(np.full((16, 16, 3), 40 * k, np.uint8)).save(tmp_path / f"{k}.jpg", exif=exif)
    photos = sorted(tmp_path.glob("*.jpg"))
    assert photo_times_s(photos, None, 1.0) == ([0.0, 2.0, 7.0], "EXIF DateTimeOriginal")
    plain = _photos(tmp_path / "plain", ["1.png", "2.png", "3.png"])
    times, source = photo_times_s(plain, None, 0.5)
    assert times == [0.0, 2.0, 4.0] and "0.5 Hz" in source


@pytest.mark.parametrize("text, message", [
    ("image,time\na.jpg,1\n", "line 1: needs the columns image,t_s"),
    ("image,t_s\na.jpg,0\nb.jpg,soon\n", "line 3: t_s 'soon' is not a number"),
    ("image,t_s\na.jpg,0\nb.jpg,nan\n", "line 3: t_s 'nan' is not finite"),
    ("image,t_s\na.jpg,0\nzz.jpg,1\n", "line 3: image 'zz.jpg' is not a photo"),
    ("image,t_s\na.jpg,0\na.jpg,1\n", "line 3: a.jpg is listed twice"),
    ("image,t_s\na.jpg,0\n", "no t_s for b.jpg"),
    ("image,t_s\na.jpg,3\nb.jpg,2\n", "t_s must increase in name order: b.jpg"),
])
def test_a_bad_timestamps_file_names_the_file_and_line(tmp_path, text, message):
    _photos(tmp_path, ["a.jpg", "b.jpg"])
    (tmp_path / "timestamps.csv").write_text(text)
    with pytest.raises(FramesError) as exc:
        FolderCamera(tmp_path, SimClock())
    assert message in str(exc.value) and str(tmp_path / "timestamps.csv") in str(exc.value)


def test_an_unreadable_photo_in_the_middle_is_skipped(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="ground.sources")
    _photos(tmp_path, ["01.jpg", "03.jpg"])
    (tmp_path / "02.jpg").write_bytes(b"\xff\xd8 not a jpeg at all")
    clock = SimClock()
    cam = FolderCamera(tmp_path, clock, rate_hz=1.0, t0_s=0.0)
    got = _frames(cam, clock, 3.0)
    assert [n for n, _ in got] == ["01.jpg", "03.jpg"] and [f.t_s for _, f in got] == [0.0, 2.0]
    assert cam.skipped == [("02.jpg", 1.0, "unreadable")] and cam.finished()
    assert "02.jpg cannot be decoded: skipped" in caplog.text


def test_bad_input_on_the_command_line_is_one_clear_line(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    db = tmp_path / "none.sqlite"
    assert main(["--frames", str(tmp_path / "empty"), "--db", str(db), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "no photos" in err and str(tmp_path / "empty") in err and "Traceback" not in err
    _photos(tmp_path / "walk", ["a.jpg", "b.jpg"])
    (tmp_path / "walk" / "timestamps.csv").write_text("image,t_s\na.jpg,0\nb.jpg,x\n")
    assert main(["--frames", str(tmp_path / "walk"), "--db", str(db), "--out", str(tmp_path / "o")]) == 2
    assert "timestamps.csv line 3: t_s 'x' is not a number" in capsys.readouterr().err
    assert main(["--frames", str(tmp_path / "walk"), "--out", str(tmp_path / "o")]) == 2
    assert "needs a scene database" in capsys.readouterr().err
    (tmp_path / "walk" / "timestamps.csv").unlink()
    assert main(["--frames", str(tmp_path / "walk"), "--db", str(db), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"scene database not found: {db}" in err and "Traceback" not in err
    assert main(["--timestamps", str(tmp_path / "t.csv"), "--config", str(tmp_path / "g.toml")]) == 2
    assert "--timestamps goes with --frames" in capsys.readouterr().err
    assert main(["--db", str(db)]) == 2  # a database, but no camera to run it on
    assert "run needs --config" in capsys.readouterr().err


# --- the whole pipeline ----------------------------------------------------------------------
def _read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _distance_m(lat1, lon1, lat2, lon2) -> float:
    from shared.geometry.geodesy import GeodeticOrigin, enu_from_geodetic

    e, n, _ = enu_from_geodetic(lat2, lon2, 0.0, GeodeticOrigin(lat1, lon1, 0.0))
    return math.hypot(e, n)


def test_a_walk_through_the_whole_pipeline_sends_positions_near_the_photos(tmp_path, capsys):
    """Survey photos 8 m apart along a street (their coordinates in the manifest), the walk = the
    same photos 5 s apart: every photo is fixed (``fix_photo``: the survey camera's position, no
    depth), the estimator starts on two photos, and GPS_INPUT goes out (2D fix: no IMU, metres of
    sigma) near the photos; the tlog holds the same messages."""
    from shared.scenedb.build import build_from_manifest

    names = [f"{k:02d}.jpg" for k in range(6)]
    photos = _photos(tmp_path / "walk", names, seed=3)
    lat0, lon0 = 55.6981667, 13.1953889
    truth = {n: (lat0 + k * 8.0 / 111_195.0, lon0) for k, n in enumerate(names)}
    rows = "".join(f"{n},{truth[n][0]!r},{truth[n][1]!r}\n" for n in names)
    (tmp_path / "manifest.csv").write_text("image,lat_deg,lon_deg\n" + rows)
    db = tmp_path / "db.sqlite"
    build_from_manifest(tmp_path / "manifest.csv", db, images_root=photos[0].parent, progress=False)
    out = tmp_path / "out"
    rc = main(["--frames", str(tmp_path / "walk"), "--db", str(db), "--out", str(out),
               "--set", 'scene.detector="off"'])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "photos: 6" in printed and "would have sent the autopilot: GPS_INPUT" in printed
    frames = _read_jsonl(out / "frames.jsonl")
    assert [f["image"] for f in frames] == names and [f["t_s"] for f in frames] == [5.0 * k for k in range(6)]
    assert all(f["reason"] == "fix_photo" and f["fix_method"] == "photo" and f["fix"] is True for f in frames)
    assert all(_distance_m(*truth[f["image"]], f["fix_lat_deg"], f["fix_lon_deg"]) < 0.5 for f in frames)
    sent = [f for f in frames if f["sent"] is not None]
    assert sent and all(_distance_m(*truth[f["image"]], f["sent"]["lat_deg"], f["sent"]["lon_deg"]) < 8.0
                        for f in sent)
    # never claimed as a 3D fix: no IMU, and a photo's position is metres off
    gps = [m for m in _read_jsonl(out / "positions.jsonl") if m["msg"] == "GPS_INPUT"]
    assert gps and all(m["fix_type"] <= 2 for m in gps) and any(m["fix_type"] == 2 for m in gps)
    assert all(_distance_m(lat0, lon0, m["lat_deg"], m["lon_deg"]) < 5 * 8.0 + 10.0 for m in gps)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_processed"] == 6 and summary["scene_fixes"] == 6 and summary["estimator_started"]
    assert summary["position_messages"]["GPS_INPUT"] == len(gps)
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(out / "autopilot.tlog"))
    types = []
    while (m := log.recv_match()) is not None:
        types.append(m.get_type())
    assert types.count("GPS_INPUT") == len(gps) and "HEARTBEAT" in types


def test_every_photo_of_a_walk_gets_its_line_an_unreadable_one_fix_false(tmp_path, capsys):
    """frames.jsonl says of every photo whether it gave a fix ("fix": true / false, as scenefix-db
    locate --json does) and why: a photo that does not decode is '"fix": false, "reason":
    "unreadable"', and the walk goes on after it."""
    from shared.scenedb.build import build_from_manifest

    names = ["00.jpg", "01.jpg", "03.jpg"]
    photos = _photos(tmp_path / "walk", names, seed=3)
    (tmp_path / "walk" / "02.jpg").write_bytes(b"not a jpeg")
    rows = "".join(f"{n},{55.698 + k * 8.0 / 111_195.0!r},13.195\n" for k, n in enumerate(names))
    (tmp_path / "manifest.csv").write_text("image,lat_deg,lon_deg\n" + rows)
    db = tmp_path / "db.sqlite"
    build_from_manifest(tmp_path / "manifest.csv", db, images_root=photos[0].parent, progress=False)
    assert main(["--frames", str(tmp_path / "walk"), "--db", str(db), "--out", str(tmp_path / "out"),
                 "--set", 'scene.detector="off"']) == 0
    frames = _read_jsonl(tmp_path / "out" / "frames.jsonl")
    assert [f["image"] for f in frames] == ["00.jpg", "01.jpg", "02.jpg", "03.jpg"]
    bad = frames[2]
    assert bad["fix"] is False and bad["reason"] == "unreadable" and bad["sent"] is None
    assert all(f["fix"] is True and f["reason"] == "fix_photo" for f in frames[:2] + frames[3:])


def test_the_real_lund_walk_runs_to_the_end_and_reports_every_photo(tmp_path, capsys):
    """The real street walk: database from the even photos (EXIF GPS), the odd ones played with
    the shipped detector on. Plumbing only: every photo has a record with the recogniser's reason,
    the outputs are written, exit 0, and whatever position goes out is within 50 m of the photo
    the walker had just taken."""
    if not LUND.is_dir():
        pytest.skip(f"real test data not available: {LUND} is absent")
    from shared.scenedb.build import build_from_manifest
    from shared.scenedb.exif import read_exif_gps

    survey = [f"{k:02d}.jpg" for k in range(2, 15, 2)]
    walk = [f"{k:02d}.jpg" for k in range(1, 15, 2)]
    (tmp_path / "manifest.csv").write_text("image\n" + "".join(f"{n}\n" for n in survey))
    db = tmp_path / "lund.sqlite"
    build_from_manifest(tmp_path / "manifest.csv", db, images_root=LUND, progress=False)
    frames_dir = tmp_path / "walk"
    frames_dir.mkdir()
    for n in walk:
        (frames_dir / n).write_bytes((LUND / n).read_bytes())
    out = tmp_path / "out"
    assert main(["--frames", str(frames_dir), "--db", str(db), "--out", str(out)]) == 0
    assert "photos: 7" in capsys.readouterr().out
    frames = _read_jsonl(out / "frames.jsonl")
    assert [f["image"] for f in frames] == walk
    assert all(f["reason"].startswith(("fix", "no_scene:")) for f in frames)
    assert all(f["fix"] is f["reason"].startswith("fix") for f in frames)  # as scenefix-db locate --json says it
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_processed"] == 7 and sum(summary["reasons"].values()) == 7
    truth = {n: read_exif_gps(LUND / n) for n in walk}
    times = [f["t_s"] for f in frames]
    for m in _read_jsonl(out / "positions.jsonl"):
        if m["msg"] != "GPS_INPUT":
            continue
        k = max(i for i, t in enumerate(times) if t <= m["t_s"] + 1e-9)
        g = truth[walk[k]]
        assert _distance_m(g.lat_deg, g.lon_deg, m["lat_deg"], m["lon_deg"]) < 50.0, m
