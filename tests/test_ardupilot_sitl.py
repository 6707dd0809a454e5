"""The ground unit on the real ArduRover 4.7 firmware (SITL binaries in
``../shared/tools/ardupilot-sitl``, or ``$SCENEFIX_ARDUPILOT_BIN``): skipped with the reason when
they are absent.

Truth-driven (:mod:`sitl.ardupilot`): SITL's JSON physics replays the scenario's ground trajectory
in lock-step, the real ``GroundApp`` feeds GPS_INPUT over TCP to SITL's serial 1, and the firmware's
own EKF_STATUS_REPORT / GLOBAL_POSITION_INT are the verdict. Measured (street, seed 0, 60 s, the
UAV's cross fixes on the partner link): see sitl/README.md.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from sitl.ardupilot import ArduPilotSitl, TruthPhysics, ekf_accepts, find_ardupilot_bin, rover_defaults

BIN = find_ardupilot_bin()
needs_sitl = pytest.mark.skipif(
    BIN is None, reason="ArduPilot SITL binaries not found (../shared/tools/ardupilot-sitl/bin or "
                        "$SCENEFIX_ARDUPILOT_BIN): the real-firmware tests need them")
DURATION_S = 40.0
"""The street scenario's vehicle stands 0-7 s, drives 7-30 s, stands 30-37 s. After a 30 s pre-roll (the
firmware booted and standing, as a rover powered up before it drives) ArduRover's EKF3 took our stream
19.3 s into the scenario (measured), 10 s after our first fix_type 3 (its GPS-alignment delay)."""


def test_ekf_acceptance_is_pos_horiz_abs_without_const_pos_mode():
    assert ekf_accepts(831) and not ekf_accepts(167) and not ekf_accepts(16 | 128) and not ekf_accepts(1024)


def test_truth_physics_replays_the_trajectory_as_specific_force_and_rates(tmp_path):
    (tmp_path / "truth.csv").write_text(
        "t_s,ground_n_m,ground_e_m,ground_vn_mps,ground_ve_mps,ground_yaw_rad\n"
        + "".join(f"{t:.2f},0.0,{2.0 * t * t / 2:.6f},0.0,{2.0 * t:.6f},{np.pi / 2:.6f}\n"
                  for t in np.arange(0.0, 2.0, 0.01)))
    phys = TruthPhysics(tmp_path, 0)
    try:
        s = phys.state(1.0)
        assert s["position"][1] == pytest.approx(1.0, abs=1e-3)  # e = a t^2 / 2, a = 2 m/s^2 east
        assert s["velocity"][1] == pytest.approx(2.0, abs=1e-3)
        # heading east: the forward axis takes the 2 m/s^2, level, gravity as -z specific force
        assert s["imu"]["accel_body"] == pytest.approx([2.0, 0.0, -9.80665], abs=1e-2)
        before = phys.state(-1.0)  # before the scenario: standing where it starts
        assert before["velocity"] == [0.0, 0.0, 0.0] and before["imu"]["accel_body"][:2] == [0.0, 0.0]
    finally:
        phys.close()


@needs_sitl
def test_the_sitl_process_goes_on_close_and_on_an_exception(tmp_path):
    home = (-35.363261, 149.165230, 584.0, 0.0)
    with pytest.raises(RuntimeError, match="boom"), \
            ArduPilotSitl(BIN / "ardurover", home, rover_defaults(BIN), keep_log=tmp_path / "sitl.log") as sitl:
        pid, workdir = sitl.proc.pid, sitl.workdir
        assert sitl.alive() and workdir.is_dir()
        raise RuntimeError("boom")
    assert sitl.proc is None and not workdir.exists() and (tmp_path / "sitl.log").is_file()
    with pytest.raises(ProcessLookupError):
        os.killpg(pid, 0)  # the whole process group is gone: no orphan


def test_a_reserved_instance_is_not_given_twice_until_released():
    """Two harnesses at once (two test workers) must not both take the first instance whose ports are free;
    the reservation is a lock file, so this holds across processes as it does here."""
    import socket

    from sitl.ardupilot import reserve_instance

    a, fd_a = reserve_instance(30, 40)
    b, fd_b = reserve_instance(30, 40)
    try:
        assert a != b
        busy = socket.socket(socket.AF_INET, socket.SOCK_STREAM)  # a port of the next instance in use
        try:
            nxt = max(a, b) + 1
            busy.bind(("127.0.0.1", 5760 + 10 * nxt))
            busy.listen()
            c, fd_c = reserve_instance(nxt, 40)
            os.close(fd_c)
            assert c > nxt
        finally:
            busy.close()
    finally:
        os.close(fd_a)
    again, fd = reserve_instance(a, 40)  # released: the same number is free again
    os.close(fd)
    os.close(fd_b)
    assert again == a


@pytest.fixture(scope="module")
def sitl_run(tmp_path_factory):
    if BIN is None:
        pytest.skip("ArduPilot SITL binaries not found (../shared/tools/ardupilot-sitl/bin or $SCENEFIX_ARDUPILOT_BIN)")
    from sitl.ardupilot import run_ardupilot

    out = tmp_path_factory.mktemp("ardupilot_run")
    # the scene stages on every 2nd frame (the UAV's cross fixes carry the rest): the suite's time budget
    result = run_ardupilot(out, BIN, duration_s=DURATION_S, ground_fps=5.0, overrides=["scene.every_n_frames=2"])
    return out, result


@needs_sitl
def test_ardurovers_ekf3_accepts_scenefix_ground_and_keeps_it_while_moving(sitl_run):
    from sitl.evaluate import FIRMWARE_TYPES, read_tlog, read_truth

    out, result = sitl_run
    g = result["ground"]
    assert g["autopilot_accepted"], json.dumps(json.loads((out / "run.json").read_text())["summary"])[:3000]
    accept_s = g["autopilot_accept_s"]
    assert accept_s < 30.0 - 3.0  # while it still drives
    # the firmware's own position while it uses ours, against the truth (ArduPilot's autotest asks 25 m)
    assert g["autopilot_median_error_m"] < 3.0
    # kept: every EKF report after the acceptance still accepts, and the vehicle was moving then
    origin, epoch_us, truth = read_truth(out / "scenario")
    stream = read_tlog(out / "ground_ardupilot.tlog", epoch_us, FIRMWARE_TYPES)
    after = [(t, f["flags"]) for t, k, f in stream if k == "EKF_STATUS_REPORT" and t >= accept_s]
    assert len(after) >= 10 and all(ekf_accepts(fl) for _, fl in after)
    speeds = []
    for t, _ in after:
        p0, p1 = truth.at("ground", t - 0.5), truth.at("ground", t + 0.5)
        speeds.append(float(np.hypot(*(p1 - p0))))
    assert max(speeds) > 2.0  # moving at > 2 m/s while accepted
    # what the ground process sent: fix_type 3 for most of the run, and honest about it
    assert g["fix_share"] > 0.6 and g["median_error_m"] < 2.0 and result["conformance"]["ground"]


@needs_sitl
def test_evaluate_reports_the_autopilot_keys_of_an_ardupilot_run(sitl_run, capsys):
    from sitl.cli import main

    out, result = sitl_run
    assert main(["evaluate", str(out), "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    for key in ("autopilot_accepted", "autopilot_accept_s", "autopilot_median_error_m"):
        assert rec["ground"][key] == result["ground"][key]
