"""Replay on the simulator's own recording (``tests/data/sim_uav_12s.tlog``, made by
``tests/data/make_sim_recording.py`` with the scenario generator): golden expectations for the
companion's CAMERA_FOV_STATUS, determinism whatever the pacing, ground truth, the simulated gimbal
for a log without one, and bad input (not MAVLink, truncated, garbage between records,
duplicated and out-of-order packets, a frames folder that does not match) through the CLI."""

from __future__ import annotations

import json
import math
import os
import random
import struct
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from shared.geometry.geodesy import ned_from_enu, ned_from_geodetic  # noqa: E402
from sitl.cli import main as sitl_main  # noqa: E402
from sitl.replay import ReplayError, load_log, run_replay  # noqa: E402

HERE = Path(__file__).resolve().parent / "data"
SIM = HERE / "sim_uav_12s.tlog"
GOLDEN = json.loads((HERE / "sim_uav_12s.golden.json").read_text())


def _records(data: bytes) -> list[bytes]:
    out, i = [], 0
    while i < len(data):
        n = 8 + 12 + data[i + 9]
        out.append(data[i:i + n])
        i += n
    return out


def _read(path: Path, kind: str | None = None) -> list:
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while (m := conn.recv_match(type=kind) if kind else conn.recv_msg()) is not None:
        out.append(m)
    conn.close()
    return out


@pytest.fixture(scope="module")
def golden_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "OUT.tlog"
    # the recording's gimbal is the simulator's stabilised one, and the recording carries no MNT1_TYPE
    # (gimbal.model "auto" could only guess after its retries): said, as a user of such a log would
    assert sitl_main(["replay", str(SIM), "--to", "companion", "--fast", "--record", str(out),
                      "--set", 'gimbal.model="stabilised"']) == 0
    return out


def test_golden_camera_fov_status(golden_run):
    fov = [[m.time_boot_ms, m.lat_camera, m.lon_camera, m.alt_camera, m.lat_image, m.lon_image, m.alt_image]
           for m in _read(golden_run, "CAMERA_FOV_STATUS")]
    want = GOLDEN["camera_fov_status"]
    assert len(fov) == len(want) == 61  # 5 Hz over 12 s, after the first gimbal sample
    got, exp = np.array(fov, float), np.array(want, float)
    np.testing.assert_array_equal(got[:, 0], exp[:, 0])
    assert np.max(np.abs(got[:, 1:] - exp[:, 1:])) <= 2  # degE7 / mm: within 2 units (~2 cm, 2 mm)


def test_fov_status_lands_on_the_tracked_vehicle(golden_run):
    """The recording's gimbal tracks the ground vehicle's roof (1.5 m): the image centre's ground
    point is at the vehicle (measured 0.19 m median, 0.33 m max)."""
    from sitl.trajectory import simulate_truth
    from sitl.world import generate_world

    world = generate_world(5, "street")
    truth = simulate_truth(world, 12.0, 50.0, 5)
    errs = []
    for m in _read(golden_run, "CAMERA_FOV_STATUS"):
        k = truth.index(m.time_boot_ms * 1e-3 - 60.0)
        p = ned_from_geodetic(m.lat_image * 1e-7, m.lon_image * 1e-7, world.origin.alt_m, world.origin)
        g = ned_from_enu(truth.ground_pos_enu[k])
        errs.append(math.hypot(p[0] - g[0], p[1] - g[1]))
    assert np.median(errs) < 0.5 and max(errs) < 1.0


def test_replay_is_deterministic_whatever_the_pacing(golden_run, tmp_path):
    out = tmp_path / "paced.tlog"
    assert sitl_main(["replay", str(SIM), "--to", "companion", "--speed", "40", "--record", str(out),
                      "--set", 'gimbal.model="stabilised"']) == 0
    assert out.read_bytes() == golden_run.read_bytes()
    kinds = {m.get_type() for m in _read(out)}
    assert {"HEARTBEAT", "COMMAND_LONG", "CAMERA_FOV_STATUS"} <= kinds
    assert not kinds & {"GPS_INPUT", "VISION_POSITION_ESTIMATE", "CAMERA_TRACKING_GEO_STATUS"}  # no partner
    # the record is on the log's timeline: its first host time plus the boot-time-paced replay time
    t_log0 = struct.unpack(">Q", SIM.read_bytes()[:8])[0]
    t_out = [struct.unpack(">Q", r[:8])[0] for r in _records(out.read_bytes())]
    assert t_log0 <= t_out[0] and t_out[-1] - t_log0 <= 13_100_000 and t_out == sorted(t_out)


def test_log_without_gimbal_gets_the_simulated_gimbal(tmp_path):
    recs = [r for r in _records(SIM.read_bytes()) if r[8 + 7] | r[8 + 8] << 8 not in (285, 281, 280)]
    src = tmp_path / "nogimbal.tlog"
    src.write_bytes(b"".join(recs))
    rlog = load_log(src)
    assert not rlog.has_gimbal
    s = run_replay(None, "companion", tmp_path / "OUT.tlog", replay_log=rlog)
    stand_in, app = s.stand_in, s.process.app
    assert stand_in.sim_gimbal
    assert app.gimbal.mode.value == "manager"  # discovery + CONFIGURE answered by the stand-in
    assert stand_in.manager.primary_control == (1, 191)
    assert stand_in.manager.gimbal.commands > 100  # the companion's rate setpoints drove the model
    g = app.inputs.get("GIMBAL_DEVICE_ATTITUDE_STATUS")
    assert g is not None and g.flags in (44, 60) and g.angular_velocity_rad_s is None
    assert app.fov.sent > 40


def _cli_replay(src: Path, out: Path, *extra) -> int:
    return sitl_main(["replay", str(src), "--to", "companion", "--fast", "--record", str(out), *extra])


def test_not_mavlink_and_empty_files_are_refused_clearly(tmp_path, capsys):
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(bytes(random.Random(3).getrandbits(8) for _ in range(20000)))
    assert _cli_replay(junk, tmp_path / "o.tlog") == 2
    assert "no MAVLink messages found" in capsys.readouterr().err
    (tmp_path / "empty.bin").write_bytes(b"")
    assert _cli_replay(tmp_path / "empty.bin", tmp_path / "o.tlog") == 2
    assert "empty file" in capsys.readouterr().err
    (tmp_path / "zeros.bin").write_bytes(b"\0" * 4096)
    assert _cli_replay(tmp_path / "zeros.bin", tmp_path / "o.tlog") == 2
    assert "no MAVLink messages" in capsys.readouterr().err
    assert _cli_replay(tmp_path / "missing.tlog", tmp_path / "o.tlog") == 2
    assert "not found" in capsys.readouterr().err
    with pytest.raises(ReplayError, match="unknown target"):
        run_replay(SIM, "autopilot")


def test_damaged_logs_replay_what_can_be_replayed(tmp_path, capsys):
    recs = _records(SIM.read_bytes())
    rng = random.Random(1)
    garbage = bytearray()
    for k, r in enumerate(recs):
        garbage += r
        if k % 100 == 50:
            garbage += bytes(rng.getrandbits(8) for _ in range(37))
    cases = {"garbage": bytes(garbage), "truncated": b"".join(recs)[: len(b"".join(recs)) // 2 + 5]}
    dup = []
    for k, r in enumerate(recs):
        dup.append(r)
        if k % 50 == 10:
            dup.append(r)  # an exact duplicate
    att = [k for k, r in enumerate(dup) if r[8 + 7] == 30 and r[8 + 8] == 0]
    dup[att[20]], dup[att[21]] = dup[att[21]], dup[att[20]]  # two ATTITUDE out of order
    cases["dup"] = b"".join(dup)
    for name, data in cases.items():
        (tmp_path / f"{name}.tlog").write_bytes(data)
    g = load_log(tmp_path / "garbage.tlog")
    assert len(g.items) == len(recs) and g.bad_data == 17
    t = load_log(tmp_path / "truncated.tlog")
    assert t.truncated and 0 < len(t.items) < len(recs)
    d = load_log(tmp_path / "dup.tlog")
    assert d.duplicates == 35 and d.out_of_order == 1 and len(d.items) == len(recs) - 1
    for name in cases:
        assert _cli_replay(tmp_path / f"{name}.tlog", tmp_path / f"{name}_out.tlog",
                           "--set", 'gimbal.model="stabilised"') == 0, name  # the recording has no MNT1_TYPE
        text = capsys.readouterr().out
        assert "replayed" in text
        assert {"garbage": "unreadable record", "truncated": "truncated", "dup": "duplicate packet"}[name] in text
        assert len(_read(tmp_path / f"{name}_out.tlog", "CAMERA_FOV_STATUS")) > 20


def test_frames_folder_that_does_not_match(tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    import cv2

    cv2.imwrite(str(frames / "uav_000000.jpg"), np.zeros((360, 640, 3), np.uint8))
    (frames / "index.csv").write_text("frame,t_s,time_usec\n0,0.0,900000000\n1,0.2,900200000\n")  # boot 900 s
    assert _cli_replay(SIM, tmp_path / "o.tlog", "--frames", str(frames)) == 0
    out = capsys.readouterr().out
    assert "does not match this log" in out and "replayed without frames" in out
    (frames / "index.csv").write_text("frame,t_s,time_usec\n0,0.0,60100000\n1,0.2,60300000\n")  # 1: no image
    s = run_replay(SIM, "companion", tmp_path / "o2.tlog", frames=frames)
    assert s.frames_delivered == 1  # the one frame that exists and falls inside the log
    (frames / "index.csv").write_text("frame;time\n")
    assert _cli_replay(SIM, tmp_path / "o3.tlog", "--frames", str(frames)) == 2
    assert "needs columns frame, time_usec" in capsys.readouterr().err
    assert _cli_replay(SIM, tmp_path / "o4.tlog", "--frames", str(tmp_path / "nowhere")) == 2
    assert "not a frames folder" in capsys.readouterr().err
