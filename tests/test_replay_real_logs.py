"""Issue #8 item 2 on the real logs in ../shared/data (skipped when absent): each ArduCopter /
Rover log replays over UDP through the real companion without a crash, and what the companion
decoded (attitude, position, IMU) agrees with the log's own values; the 80 KiB DataFlash log that
ends mid-record ends the replay cleanly; the bench log without a GPS fix gives no origin, no
output and a clear log line; the rover log through the ground process sends nothing it is not
sure of. Long logs are replayed in an 8 s window after their first position (the budget of the
suite); the gimbal flight is replayed whole in ``test_fov_status_real.py``."""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from sitl.replay import load_log, run_replay  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mavlink"
LOGS = ["arducopter422_sitl_cmac_short.tlog", "arducopter422_sitl_persontracking_companion.tlog",
        "ardupilot_sitl_rover_boat_autotest.tlog", "ardupilot_sitl_rover_drive.tlog",
        "arducopter321_real_octaquad_2016-07-13_17-52-16.bin"]
BENCH = DATA / "apm_real_quad_2014_magfit.tlog"
TRUNC = DATA / "arducopter462_real_pixhawk4_first80k.bin"
ROVER = DATA / "ardupilot_sitl_rover_drive.tlog"
OUTPUT_KINDS = {"GPS_INPUT", "VISION_POSITION_ESTIMATE", "ODOMETRY", "SET_GPS_GLOBAL_ORIGIN",
                "CAMERA_TRACKING_GEO_STATUS", "FOLLOW_TARGET"}


def _need(path: Path) -> None:
    if not path.exists():
        pytest.skip(f"real recording not present: {path}")


def _recorded_kinds(path: Path) -> set[str]:
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    kinds = set()
    while (m := conn.recv_msg()) is not None:
        kinds.add(m.get_type())
    conn.close()
    return kinds


def _last_played(rlog, kind: str, t_end_s: float):
    last = None
    for it in rlog.items:
        if it.t_s > t_end_s + 1e-9:
            break
        if it.msg.get_type() == kind:
            last = it.msg
    return last


def _window(rlog, dur: float) -> tuple[float, float]:
    """The first ``dur`` s after the first position with the log's HEARTBEAT never silent > 2 s
    (DataFlash logs pause while disarmed: the companion rightly calls that a lost link)."""
    hb = [it.t_s for it in rlog.items if it.msg.get_type() == "HEARTBEAT"]
    fixes = [it.t_s for it in rlog.items if it.msg.get_type() == "GLOBAL_POSITION_INT"
             and not (it.msg.lat == 0 and it.msg.lon == 0)]
    for t0 in fixes:
        inside = [t for t in hb if t0 - 1.0 <= t <= t0 + dur]
        if inside and inside[0] <= t0 and all(b - a < 2.0 for a, b in zip(inside, inside[1:], strict=False)) \
                and t0 + dur - inside[-1] < 2.0:
            return t0, dur
    pytest.fail(f"no {dur:g} s stretch with position and heartbeats in this log")


@pytest.mark.parametrize("name", LOGS)
def test_real_log_replays_through_the_companion_and_decodes_as_logged(name, tmp_path):
    path = DATA / name
    _need(path)
    rlog = load_log(path)
    start, dur = _window(rlog, 8.0)
    out = tmp_path / "OUT.tlog"
    s = run_replay(None, "companion", out, replay_log=rlog, start_s=start, duration_s=dur)
    assert s.played > 100 and s.recorded > 0 and out.stat().st_size > 0
    app = s.process.app
    assert app.link_task.link_up  # the log's HEARTBEATs reached the companion over UDP
    t_end = start + dur
    att, gp = _last_played(rlog, "ATTITUDE", t_end), _last_played(rlog, "GLOBAL_POSITION_INT", t_end)
    a = app.inputs.get("ATTITUDE")
    assert (a.roll_rad, a.pitch_rad, a.yaw_rad) == pytest.approx((att.roll, att.pitch, att.yaw), abs=1e-6)
    g = app.inputs.get("GLOBAL_POSITION_INT")
    assert (g.lat_deg, g.lon_deg) == pytest.approx((gp.lat * 1e-7, gp.lon * 1e-7), abs=1e-9)
    assert g.alt_amsl_m == pytest.approx(gp.alt * 1e-3, abs=1e-6)
    for kind in ("HIGHRES_IMU", "SCALED_IMU"):
        imu_msg = _last_played(rlog, kind, t_end)
        if imu_msg is None:
            continue
        imu = app.inputs.get(kind)
        scale = 1.0 if kind == "HIGHRES_IMU" else 9.80665e-3
        assert imu.specific_force_frd_mps2[2] == pytest.approx(imu_msg.zacc * scale, abs=1e-4)
    assert app.solver.origin is not None
    assert not (_recorded_kinds(out) & OUTPUT_KINDS)  # no partner in these logs: nothing to position


def test_truncated_dataflash_log_ends_the_replay_cleanly(tmp_path):
    _need(TRUNC)
    out = tmp_path / "OUT.tlog"
    s = run_replay(TRUNC, "companion", out)
    assert s.played == len(s.log.items) > 10  # everything up to the cut
    g = s.process.app.inputs.get("GLOBAL_POSITION_INT")
    assert g is not None and g.lat_deg == pytest.approx(52.4556, abs=1e-3)
    assert "HEARTBEAT" in _recorded_kinds(out)


def test_bench_log_without_gps_fix_no_origin_no_output_clear_line(tmp_path, caplog):
    _need(BENCH)
    out = tmp_path / "OUT.tlog"
    with caplog.at_level(logging.INFO):
        s = run_replay(BENCH, "companion", out)
    app = s.process.app
    assert s.played > 2000
    assert app.solver.origin is None
    assert app.feed.sent == 0 and (app.fov is None or app.fov.sent == 0)
    assert not (_recorded_kinds(out) & (OUTPUT_KINDS | {"CAMERA_FOV_STATUS"}))
    text = caplog.text
    assert "no position" in text or "GLOBAL_POSITION_INT.nofix" in text
    assert any("not set (no position from the autopilot)" in line for line in s.target_lines)


def test_rover_log_through_the_ground_process_sends_nothing_unsure(tmp_path, caplog):
    _need(ROVER)
    if not (Path(__file__).resolve().parents[1] / "ground" / "app.py").exists():
        pytest.skip("the ground process (ground/app.py) is not there yet")
    out = tmp_path / "OUT.tlog"
    with caplog.at_level(logging.INFO):
        s = run_replay(ROVER, "ground", out, start_s=40.0, duration_s=12.0)
    assert s.played > 2000
    kinds = _recorded_kinds(out)
    assert "HEARTBEAT" in kinds and not (kinds & OUTPUT_KINDS)
    assert "no scene fixes" in caplog.text
    assert any("no scene fixes" in line for line in s.target_lines)
    assert math.isfinite(s.x_real_time)
