"""``scenefix-sitl evaluate``: metrics of a run folder recorded as tlogs, against known errors."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_ned  # noqa: E402
from shared.mavlink.autopilot_feed import (  # noqa: E402
    PositionEstimate,
    gps_input_fields,
    set_gps_global_origin_fields,
    vision_position_estimate_fields,
)
from sitl.evaluate import RunError, broken_thresholds, evaluate_run, fix_share, json_record  # noqa: E402
from sitl.report import write_report  # noqa: E402
from sitl.telemetry import EPOCH_UNIX_US, TlogWriter  # noqa: E402

ORIGIN = GeodeticOrigin(32.06, 118.79, 10.0)


GROUND_VE_ERROR_MPS = 0.1
"""The ground's GPS_INPUT velocity: the truth's (2 m/s North) plus this East."""


def truth_ne(t):
    """Ground drives North at 2 m/s; the UAV East at 5 m/s, 50 m up."""
    return np.array([2.0 * t, 0.0]), np.array([0.0, 5.0 * t])


def _est(t, ne, alt, vel_ned_mps=(2.0, 0.0, 0.0)):
    lat, lon, _ = geodetic_from_ned(np.r_[ne, 0.0], ORIGIN)
    return PositionEstimate(t_unix_s=EPOCH_UNIX_US / 1e6 + t, t_boot_us=int((60 + t) * 1e6), lat_deg=float(lat),
                            lon_deg=float(lon), alt_amsl_m=alt, pos_ned_m=(ne[0], ne[1], 0.0),
                            cov_pos_ned_m2=np.eye(3) * 0.25, vel_ned_mps=vel_ned_mps,
                            cov_vel_ned_m2ps2=np.eye(3) * 0.01, yaw_rad=0.0, sigma_yaw_rad=0.05)


def make_run(tmp_path, uav_gap=(10.0, 13.0), ground_offset_m=0.5, thresholds=None):
    sc = tmp_path / "scenario"
    sc.mkdir(parents=True)
    (sc / "world.json").write_text(json.dumps({
        "origin": {"lat_deg": ORIGIN.lat_deg, "lon_deg": ORIGIN.lon_deg, "alt_m": ORIGIN.alt_m},
        "scenario": {"epoch_unix_us": EPOCH_UNIX_US}}))
    lines = ["t_s,ground_e_m,ground_n_m,uav_e_m,uav_n_m"]
    for t in np.arange(0, 20.001, 0.01):
        g, u = truth_ne(t)
        lines.append(f"{t:.2f},{g[1]:.4f},{g[0]:.4f},{u[1]:.4f},{u[0]:.4f}")
    (sc / "truth.csv").write_text("\n".join(lines) + "\n")
    mav = mavlink.MAVLink(None, srcSystem=2, srcComponent=191)
    with TlogWriter(tmp_path / "ground_autopilot.tlog") as w:
        for t in np.arange(1.0, 20.0, 0.2):
            g, _ = truth_ne(t)
            f = gps_input_fields(_est(t, g + [ground_offset_m, 0.0], 10.0, (2.0, GROUND_VE_ERROR_MPS, 0.0)))
            w.write(t, mavlink.MAVLink_gps_input_message(**f).pack(mav))
    mav_u = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    with TlogWriter(tmp_path / "uav_autopilot.tlog") as w:
        w.write(0.5, mavlink.MAVLink_set_gps_global_origin_message(
            **set_gps_global_origin_fields(1, ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_m, int(60.5e6))).pack(mav_u))
        for t in np.arange(1.0, 20.0, 0.1):
            if uav_gap[0] <= t < uav_gap[1]:
                continue
            _, u = truth_ne(t)
            f = vision_position_estimate_fields(_est(t, u + [0.0, 1.0], 60.0), reset_counter=0)
            w.write(t, mavlink.MAVLink_vision_position_estimate_message(**f).pack(mav_u))
    run = {"version": 1, "scenario_dir": "scenario", "t_start_s": 1.0, "t_end_s": 19.0,
           "vehicles": {"ground": {"autopilot_tlog": "ground_autopilot.tlog"},
                        "uav": {"autopilot_tlog": "uav_autopilot.tlog"}},
           "thresholds": thresholds or {"ground": {"median_error_m": 1.0}, "uav": {"median_error_m": 2.0}}}
    (tmp_path / "run.json").write_text(json.dumps(run))
    return tmp_path


def test_errors_fix_share_and_conformance_from_recorded_streams(tmp_path):
    res = evaluate_run(make_run(tmp_path))
    assert res["ground"]["median_error_m"] == pytest.approx(0.5, abs=0.02)
    assert res["ground"]["max_error_m"] == pytest.approx(0.5, abs=0.05)
    assert res["uav"]["median_error_m"] == pytest.approx(1.0, abs=0.02)
    assert res["ground"]["fix_share"] == pytest.approx(1.0, abs=0.01)
    # 3 s of an 18 s window without a vision estimate (minus the 0.5 s a fix stays fresh)
    assert res["uav"]["fix_share"] == pytest.approx(1 - 2.4 / 18.0, abs=0.02)
    assert res["conformance"] == {"ground": True, "uav": True}  # a 3 s pause is deliberate, not a stall
    assert res["pauses"]["uav"] == [("VISION_POSITION_ESTIMATE", pytest.approx(9.9), pytest.approx(13.0))]
    assert res["thresholds_broken"] == []
    rec = json_record(res)
    assert set(rec) == {"ground", "uav", "conformance"}
    assert set(rec["ground"]) == {"median_error_m", "p95_error_m", "max_error_m", "fix_share",
                                  "error_over_accuracy_median", "beyond_2x_accuracy_share",
                                  "speed_error_over_accuracy_median", "speed_beyond_2x_accuracy_share"}
    # hand-worked: the velocity 0.1 m/s off (East) against speed_accuracy sqrt(3 x 0.01) = 0.173 m/s
    assert rec["ground"]["speed_error_over_accuracy_median"] == pytest.approx(GROUND_VE_ERROR_MPS / np.sqrt(0.03),
                                                                              rel=1e-3)
    # 1.0-19.0 s every 0.2 s
    assert rec["ground"]["speed_beyond_2x_accuracy_share"] == 0.0 and res["ground"]["n_speed_accuracy"] == 91
    assert rec["uav"]["speed_error_over_accuracy_median"] is None
    # hand-worked: 0.5 m off against a claimed DRMS of sqrt(0.25 + 0.25) = 0.707 m; the UAV sends
    # vision estimates only (no claimed accuracy to check)
    assert rec["ground"]["error_over_accuracy_median"] == pytest.approx(0.5 / np.sqrt(0.5), abs=0.02)
    assert rec["ground"]["beyond_2x_accuracy_share"] == 0.0
    assert rec["uav"]["error_over_accuracy_median"] is None
    files = write_report(tmp_path, res)
    assert {p.name for p in files} >= {"map.png", "errors.png", "report.html"}
    assert "0.50" in (tmp_path / "report.html").read_text()


def test_thresholds_broken_are_named(tmp_path):
    res = evaluate_run(make_run(tmp_path, ground_offset_m=3.0, uav_gap=(10.0, 11.0), thresholds={
        "ground": {"median_error_m": 1.0, "fix_share": 0.99}, "uav": {"fix_share": 0.99}, "conformance": True}))
    broken = res["thresholds_broken"]
    assert any(b.startswith("ground.median_error_m = 2.99") for b in broken)
    # 3 m off against 0.707 m claimed: every fix beyond 2x its claim (the honesty figures say so)
    assert res["ground"]["beyond_2x_accuracy_share"] == 1.0
    assert res["ground"]["error_over_accuracy_median"] == pytest.approx(3.0 / np.sqrt(0.5), abs=0.05)
    assert any(b.startswith("uav.fix_share") for b in broken)
    assert any(b.startswith("conformance: uav") for b in broken)  # a 1 s stall while streaming
    assert not any(b.startswith("ground.fix_share") for b in broken)
    assert broken_thresholds({"conformance": {}}, {"uav": {"median_error_m": 1}}) == ["uav: no stream recorded"]


def test_fix_share_closed_form():
    t = np.arange(0.0, 10.0, 0.1)
    assert fix_share(t, 0.0, 10.0) == pytest.approx(1.0, abs=0.01)
    assert fix_share(np.array([0.0]), 0.0, 10.0, max_age_s=1.0) == pytest.approx(0.1, abs=0.01)
    assert fix_share(np.array([]), 0.0, 10.0) == 0.0


def test_bad_run_folders_are_named(tmp_path):
    with pytest.raises(RunError, match="run.json"):
        evaluate_run(tmp_path)
    (tmp_path / "run.json").write_text(json.dumps({"version": 99}))
    with pytest.raises(RunError, match="version 99"):
        evaluate_run(tmp_path)
    run = make_run(tmp_path / "r")
    (run / "ground_autopilot.tlog").unlink()
    with pytest.raises(RunError, match="ground_autopilot.tlog"):
        evaluate_run(run)
    (run / "scenario" / "truth.csv").write_text("t_s\n")
    with pytest.raises(RunError, match="truth"):
        evaluate_run(run)


def test_report_page_says_which_thresholds_and_what_the_pauses_are(tmp_path):
    run_dir = make_run(tmp_path)
    run = json.loads((run_dir / "run.json").read_text())
    run["gps_denied_windows_s"] = [[2.0, 8.0]]
    (run_dir / "run.json").write_text(json.dumps(run))
    res = evaluate_run(run_dir)
    write_report(run_dir, res)
    page = (run_dir / "report.html").read_text()
    assert "ground median_error_m" in page and "uav median_error_m" in page  # each threshold named
    assert page.count(">met<") == 2 and "BROKEN" not in page
    assert "UAV GPS denied: 2-8 s" in page
    # the UAV's 3 s pause at 10-13 s lies outside its GPS-denied window: said as expected, not as a fault
    assert "the UAV on its own GPS: nothing to send (expected)" in page
    assert page.count("<th>median m</th>") == 1  # the accuracy table once (it used to appear twice)
    assert "error / claimed accuracy" in page


def test_report_renders_in_a_real_browser(tmp_path):
    import shutil
    import subprocess

    import cv2

    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("no headless Chromium here (Debian package chromium)")
    run_dir = make_run(tmp_path / "run")
    files = write_report(run_dir, evaluate_run(run_dir))

    def blue_pixels(name: str) -> int:
        shot = tmp_path / name
        subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                        f"--screenshot={shot}", "--window-size=1000,2400", (run_dir / "report.html").as_uri()],
                       check=True, capture_output=True, timeout=120)
        img = cv2.imread(str(shot))
        assert img is not None and img.shape[:2] == (2400, 1000)
        # the ground vehicle's blue (#1f77b4 = BGR 180 119 31) of the plots
        return int((np.abs(img.astype(int) - np.array([180, 119, 31])).max(axis=2) < 40).sum())

    with_plots = blue_pixels("page.png")
    for f in files:
        if f.suffix == ".png":
            f.rename(f.with_suffix(".hidden"))
    without = blue_pixels("page_without_plots.png")
    assert with_plots > 10 * (without + 10), (with_plots, without)  # the page really shows its plots


def test_velocity_honesty_hand_worked_on_an_accelerating_truth():
    """``speed_*`` keys by hand: the ground vehicle accelerates North (n = t^2 / 2, v = t m/s). Taken at its
    time_usec (2.0 s, v = 2) the first GPS_INPUT's 2.3 m/s is 0.3 off against a claim of 0.1: 3.0 (at its
    arrival, 2.5 s, it would be 2.0, not beyond 2x); the second 0.05 off (0.5). Not compared: a fix with
    IGNORE_VEL_HORIZ (100 m/s off), one with no speed_accuracy, a 2-D fix, one 0.05 s before the truth ends
    (its central difference would be clamped: half the speed)."""
    from sitl.evaluate import IGNORE_VEL_HORIZ, TruthTrack, accuracy_metrics

    t = np.arange(0.0, 10.001, 0.01)
    ne = np.stack([0.5 * t * t, np.zeros_like(t)], axis=1)
    truth = TruthTrack(t, ne, ne)

    def gps(t_valid, vn, ve, speed_acc, fix_type=3, ignore=0):
        lat, lon, _ = geodetic_from_ned(np.array([0.5 * t_valid ** 2, 0.0, 0.0]), ORIGIN)
        return {"fix_type": fix_type, "time_usec": int(EPOCH_UNIX_US + t_valid * 1e6), "lat": int(round(lat * 1e7)),
                "lon": int(round(lon * 1e7)), "horiz_accuracy": 1.0, "speed_accuracy": speed_acc,
                "ignore_flags": ignore, "vn": vn, "ve": ve}

    stream = [(2.5, "GPS_INPUT", gps(2.0, 2.3, 0.0, 0.1)),
              (4.1, "GPS_INPUT", gps(4.0, 4.0, 0.05, 0.1)),
              (5.0, "GPS_INPUT", gps(5.0, 105.0, 0.0, 0.1, ignore=IGNORE_VEL_HORIZ)),
              (6.0, "GPS_INPUT", gps(6.0, 0.0, 0.0, 0.0)),
              (7.0, "GPS_INPUT", gps(7.0, 0.0, 0.0, 0.1, fix_type=2)),
              (10.0, "GPS_INPUT", gps(9.95, 9.95, 0.0, 0.1))]  # the truth's end within 0.1 s: no velocity to take
    m = accuracy_metrics("ground", stream, ORIGIN, truth, EPOCH_UNIX_US, 0.0, 10.0)
    assert m["n_speed_accuracy"] == 2 and m["n_accuracy"] == 5
    assert m["speed_error_over_accuracy_median"] == pytest.approx((3.0 + 0.5) / 2, abs=1e-6)
    assert m["speed_beyond_2x_accuracy_share"] == 0.5


def test_a_vehicles_own_window_counts_only_its_estimates(tmp_path):
    """``vehicles.<v>.t_start_s`` / ``t_end_s`` (the pair of ``scenefix-sitl ardupilot --vehicle pair``: the
    UAV from the cut of its own GPS, the rover to its last stop): the ground's GPS_INPUT every 0.2 s from 1
    to 20 s, counted only in its own 5-12 s; the UAV keeps the run's 1-19 s."""
    run_dir = make_run(tmp_path)
    whole = evaluate_run(run_dir)
    run = json.loads((run_dir / "run.json").read_text())
    run["vehicles"]["ground"].update({"t_start_s": 5.0, "t_end_s": 12.0})
    (run_dir / "run.json").write_text(json.dumps(run))
    res = evaluate_run(run_dir)
    assert whole["ground"]["n_estimates"] == 91  # 1.0, 1.2, ... 19.0
    assert res["ground"]["n_estimates"] == 36  # 5.0, 5.2, ... 12.0
    assert res["ground"]["n_accuracy"] == 36 and res["ground"]["fix_share"] == pytest.approx(1.0, abs=0.01)
    assert res["uav"] == whole["uav"]
