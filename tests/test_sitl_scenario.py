"""``scenefix-sitl scenario``: bad input, determinism, the output contract, tlogs vs truth."""

from __future__ import annotations

import csv
import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.geometry.rotations import euler_from_quat
from sitl import cli
from sitl.scenario import ScenarioConfig, generate_scenario, validate_config

SMALL = dict(duration_s=3.0, altitude_m=50.0, ground_fps=5.0, uav_fps=5.0, uav_width_px=320, uav_height_px=180,
             label_every=2, survey_pans_deg=(-50.0, 0.0, 50.0))


def _parse_data_yaml(text: str) -> dict:
    """The flat data.yaml we write (no PyYAML dependency): ``key: value`` and one nested ``names``."""
    out: dict = {}
    current = None
    for line in text.splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        key, _, value = line.strip().partition(":")
        if line.startswith("  ") and current is not None:
            out[current][key.strip()] = value.strip()
        elif value.strip():
            out[key.strip()] = value.strip()
            current = None
        else:
            current = key.strip()
            out[current] = {}
    return out


def _hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("scen")
    a = generate_scenario(ScenarioConfig(out=base / "a", seed=3, **SMALL), progress=False)
    b = generate_scenario(ScenarioConfig(out=base / "b", seed=3, **SMALL), progress=False)
    return base, a, b


# ---- bad input ---------------------------------------------------------------------------------

@pytest.mark.parametrize("argv,msg", [
    (["--preset", "foggy"], "invalid choice: 'foggy'"),
    (["--duration-s", "0"], "must be a positive number"),
    (["--duration-s", "-5"], "must be a positive number"),
    (["--altitude-m", "20"], "not above the tallest building"),
])
def test_cli_rejects_bad_input_before_writing(tmp_path, capsys, argv, msg):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as exc:
        cli.main(["scenario", "--out", str(out), "--seed", "1", *argv])
    assert exc.value.code == 2
    assert msg in capsys.readouterr().err
    assert not out.exists()


def test_validate_config_messages(tmp_path):
    with pytest.raises(ValueError, match="unknown preset"):
        validate_config(ScenarioConfig(out=tmp_path, preset="night"))
    with pytest.raises(ValueError, match="duration_s must be a positive"):
        validate_config(ScenarioConfig(out=tmp_path, duration_s=0.0))
    with pytest.raises(ValueError, match="tallest building"):
        validate_config(ScenarioConfig(out=tmp_path, altitude_m=10.0))
    with pytest.raises(ValueError, match="ground_fps"):
        validate_config(ScenarioConfig(out=tmp_path, ground_fps=7.0))


# ---- determinism -------------------------------------------------------------------------------

def test_same_seed_gives_byte_identical_outputs(runs):
    base, _, _ = runs
    ha, hb = _hashes(base / "a"), _hashes(base / "b")
    assert len(ha) > 50
    assert ha == hb


def test_different_seed_gives_a_different_world(runs, tmp_path):
    base, _, _ = runs
    cfg = ScenarioConfig(out=tmp_path / "c", seed=4, **{**SMALL, "duration_s": 1.0, "survey": False})
    generate_scenario(cfg, progress=False)
    wa = json.loads((base / "a" / "world.json").read_text())
    wc = json.loads((tmp_path / "c" / "world.json").read_text())
    assert [s["text"] for s in wa["signs"]] != [s["text"] for s in wc["signs"]]
    assert wa["buildings"] != wc["buildings"]


# ---- output contract -----------------------------------------------------------------------------

def test_output_files_and_formats(runs):
    base, summary, _ = runs
    out = base / "a"
    for name in ("world.json", "truth.csv", "uav.tlog", "ground.tlog", "imu_ground.csv", "map.png",
                 "survey/manifest.csv", "labels/data.yaml"):
        assert (out / name).is_file(), name
    assert summary.n_ground_frames == 16 and summary.n_uav_frames == 16
    colour = cv2.imread(str(out / "frames/ground/color_000003.jpg"))
    depth = cv2.imread(str(out / "frames/ground/depth_000003.png"), cv2.IMREAD_UNCHANGED)
    assert colour.shape == (480, 640, 3) and depth.shape == (480, 640) and depth.dtype == np.uint16
    assert 0 < (depth > 0).mean() < 1
    uav = cv2.imread(str(out / "frames/uav/uav_000003.jpg"))
    assert uav.shape == (180, 320, 3)
    with open(out / "truth.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 301  # 100 Hz over 3 s
    assert float(rows[1]["t_s"]) - float(rows[0]["t_s"]) == pytest.approx(0.01)
    with open(out / "imu_ground.csv") as f:
        imu = list(csv.DictReader(f))
    assert len(imu) == 601  # 200 Hz
    assert float(imu[0]["accel_z_mps2"]) == pytest.approx(-9.81, abs=0.3)
    world = json.loads((out / "world.json").read_text())
    assert world["scenario"]["seed"] == 3 and world["sensors"]["ground_camera"]["fx_px"] == 615.0
    for s in world["signs"]:
        assert len(s["corners_wgs84"]) == 4 and s["width_m"] > 0


def test_survey_manifest_is_the_documented_format(runs):
    base, summary, _ = runs
    out = base / "a" / "survey"
    with open(out / "manifest.csv") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == ("image", "lat_deg", "lon_deg", "heading_deg", "scene_id", "features")
        rows = list(reader)
    assert len(rows) == summary.n_survey_photos > 20
    world = json.loads((base / "a" / "world.json").read_text())
    scenes = {sc["scene_id"]: sc for sc in world["scenes"]}
    seen_scenes = set()
    for r in rows:
        assert (out / r["image"]).is_file()
        assert 0 <= float(r["heading_deg"]) < 360
        feats = json.loads(r["features"])
        assert 1 <= len(feats) <= 5
        order = [scenes[r["scene_id"]]["sign_ids"].index(f["sign_id"]) for f in feats]
        assert order == sorted(order), "features must be in priority order"
        for f in feats:
            x1, y1, x2, y2 = f["box"]
            assert 0 <= x1 < x2 <= 640 and 0 <= y1 < y2 <= 480
            assert math.isfinite(f["lat_deg"]) and math.isfinite(f["lon_deg"])
        seen_scenes.add(r["scene_id"])
    assert len(seen_scenes) == 9


def test_yolo_labels(runs):
    base, summary, _ = runs
    lab = base / "a" / "labels"
    data = _parse_data_yaml((lab / "data.yaml").read_text())
    assert data["path"] == "." and data["train"] == "images/train" and data["val"] == "images/val"
    assert data["names"] == {"0": "road_sign", "1": "shop_sign", "2": "ground_vehicle"}
    images = sorted((lab / "images").rglob("*.jpg"))
    assert len(images) == summary.n_label_images
    classes = set()
    for img in images:
        txt = lab / "labels" / img.parent.name / (img.stem + ".txt")
        assert txt.is_file()
        for line in txt.read_text().splitlines():
            c, *xywh = line.split()
            classes.add(int(c))
            assert all(0.0 <= float(v) <= 1.0 for v in xywh)
    assert 2 in classes, "UAV frames must label the ground vehicle"


# ---- tlogs -------------------------------------------------------------------------------------

def _truth_rows(out: Path):
    with open(out / "truth.csv") as f:
        return {round(float(r["t_s"]) * 100): r for r in csv.DictReader(f)}


@pytest.mark.parametrize("tlog,prefix,sysid", [("uav.tlog", "uav", 1), ("ground.tlog", "ground", 2)])
def test_tlog_global_position_int_equals_truth_within_quantisation(runs, tlog, prefix, sysid):
    from pymavlink import mavutil

    base, _, _ = runs
    out = base / "a"
    truth = _truth_rows(out)
    world = json.loads((out / "world.json").read_text())
    epoch_s = world["scenario"]["epoch_unix_us"] * 1e-6
    m = mavutil.mavlink_connection(str(out / tlog))
    n = 0
    types = set()
    while True:
        msg = m.recv_match()
        if msg is None:
            break
        types.add(msg.get_type())
        assert msg.get_srcSystem() == sysid
        if msg.get_type() != "GLOBAL_POSITION_INT":
            continue
        t = msg.time_boot_ms / 1000.0 - world["scenario"]["boot_offset_s"]
        assert msg._timestamp - epoch_s == pytest.approx(t, abs=1e-5)
        r = truth[round(t * 100)]
        assert abs(msg.lat - float(r[f"{prefix}_lat_deg"]) * 1e7) <= 0.51
        assert abs(msg.lon - float(r[f"{prefix}_lon_deg"]) * 1e7) <= 0.51
        assert abs(msg.alt - float(r[f"{prefix}_alt_m"]) * 1000) <= 0.6
        assert abs(msg.relative_alt - float(r[f"{prefix}_u_m"]) * 1000) <= 0.6
        assert abs(msg.vx - float(r[f"{prefix}_vn_mps"]) * 100) <= 0.6
        n += 1
    assert n == 31  # 10 Hz over 3 s
    expected = {"HEARTBEAT", "SYSTEM_TIME", "ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "GPS_RAW_INT",
                "SCALED_IMU", "HIGHRES_IMU"}
    if sysid == 1:
        expected |= {"DISTANCE_SENSOR", "GIMBAL_DEVICE_ATTITUDE_STATUS", "GIMBAL_MANAGER_STATUS",
                     "GIMBAL_MANAGER_INFORMATION"}
    assert expected <= types


def test_uav_tlog_gimbal_and_gps_denied_windows(runs):
    from pymavlink import mavutil

    base, _, _ = runs
    out = base / "a"
    truth = _truth_rows(out)
    world = json.loads((out / "world.json").read_text())
    windows = world["scenario"]["gps_denied_windows_s"]
    m = mavutil.mavlink_connection(str(out / "uav.tlog"))
    gimbal_checked = gps_denied = gps_fix = 0
    while True:
        msg = m.recv_match(type=["GIMBAL_DEVICE_ATTITUDE_STATUS", "GPS_RAW_INT"])
        if msg is None:
            break
        if msg.get_type() == "GPS_RAW_INT":
            t = msg.time_usec * 1e-6 - world["scenario"]["boot_offset_s"]
            denied = any(a <= t < b for a, b in windows)
            assert msg.fix_type == (0 if denied else 3)
            gps_denied += denied
            gps_fix += not denied
            continue
        t = msg.time_boot_ms / 1000.0 - world["scenario"]["boot_offset_s"]
        r = truth[round(t * 100)]
        assert msg.flags in (44, 60)
        assert all(math.isnan(v) for v in (msg.angular_velocity_x, msg.angular_velocity_y, msg.angular_velocity_z))
        roll, pitch, yaw_body = euler_from_quat(msg.q)
        assert pitch == pytest.approx(float(r["gimbal_pitch_rad"]), abs=1e-4)
        assert math.remainder(yaw_body - float(r["gimbal_yaw_body_rad"]), 2 * math.pi) == pytest.approx(0, abs=1e-4)
        gimbal_checked += 1
    assert gimbal_checked == 61 and gps_denied > 0 and gps_fix > 0
