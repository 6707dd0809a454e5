"""The companion as a real process: threads on the wall clock against the fake autopilot running in
real time over UDP. A vision stage that never returns must not stop the gimbal setpoints (frames
are dropped instead). No assertion here is on wall-clock time: how regular the setpoints are under
a slow vision stage is measured by ``python -m benchmarks.companion_timing``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.app import CompanionApp
from companion.config import CompanionConfig
from companion.ports import Frame
from shared.mavlink.link import SystemClock
from shared.process.config import load_config
from sitl.fake_autopilot import FakeAutopilot
from sitl.trajectory import simulate_truth
from sitl.world import generate_world


class BlankCamera:
    def __init__(self, clock, fps=20.0):
        self.clock, self.period_s = clock, 1.0 / fps
        self.image = np.zeros((90, 160, 3), np.uint8)

    def read(self, timeout_s):
        time.sleep(self.period_s)
        return Frame(self.clock.monotonic_s(), self.image)

    def close(self):
        pass


class BlockedDetector:
    """Blocks inside ``detect`` until released: a vision stage as slow as it gets."""

    def __init__(self):
        self.calls = 0
        self.inside = threading.Event()
        self.release = threading.Event()

    def detect(self, image):
        self.calls += 1
        self.inside.set()
        self.release.wait(60.0)
        return []


@pytest.fixture(scope="module")
def truth_world():
    world = generate_world(5, "street")
    return world, simulate_truth(world, 10.0, 50.0, 5)


def test_blocked_vision_does_not_stop_setpoints(truth_world):
    world, truth = truth_world
    ap = FakeAutopilot(truth, world.origin)
    clock = SystemClock()
    cfg = load_config(CompanionConfig, None, [f'autopilot.connection="udpout:127.0.0.1:{ap.port}"',
                                              'camera.source="external"', "gimbal.setpoint_rate_hz=25.0"])
    detector = BlockedDetector()
    app = CompanionApp(cfg, clock, BlankCamera(clock), detector=detector)
    during = []

    def watch():  # while the detector is stuck in its first frame, count the setpoints that still go out
        if not detector.inside.wait(60.0):
            app.stop()
            return
        n0 = len(app.loop.setpoint_times_s)
        deadline = time.monotonic() + 60.0  # a generous time-out, not a measurement
        while len(app.loop.setpoint_times_s) < n0 + 25 and time.monotonic() < deadline:
            time.sleep(0.05)
        during.append(len(app.loop.setpoint_times_s) - n0)
        detector.release.set()
        app.stop()

    watcher = threading.Thread(target=watch, daemon=True)
    ap.start()
    watcher.start()
    try:
        app.run(duration_s=120.0)
    finally:
        detector.release.set()
        watcher.join(5.0)
        ap.stop()
        app.close()
        ap.close()
    assert during and during[0] >= 25, f"only {during} setpoints while vision was blocked"
    assert detector.calls >= 1 and app.loop.dropped_results == 0
    assert ap.gimbal.commands >= 25  # the fake gimbal got them


def test_cli_runs_the_process_from_a_config_file(truth_world, tmp_path):
    """``scenefix-companion --config uav.toml``: heartbeat, stream requests and gimbal control
    against the fake autopilot in real time (no camera: camera.source = "none")."""
    from companion import cli

    world, truth = truth_world
    ap = FakeAutopilot(truth, world.origin)
    f = tmp_path / "uav.toml"
    f.write_text(f'[autopilot]\nconnection = "udpout:127.0.0.1:{ap.port}"\n[camera]\nsource = "none"\n')
    ap.start()
    try:
        assert cli.main(["--config", str(f), "--duration-s", "2.0"]) == 0
        deadline = time.monotonic() + 10.0  # the fake autopilot's thread reads the last command
        while ap.primary_control != (0, 0) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        ap.close()
    cmds = {c for _, c, _ in ap.command_log}
    assert {"MAV_CMD_SET_MESSAGE_INTERVAL", "MAV_CMD_REQUEST_MESSAGE", "MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE"} <= cmds
    configures = [p[:2] for _, c, p in ap.command_log if c == "MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE"]
    assert configures[0] == (1, 191) and configures[-1] == (-3, -3)  # taken, then released at the end
    assert ap.primary_control == (0, 0)


def _sigterm_once_the_gimbal_is_given(ap: FakeAutopilot, tmp_path: Path) -> tuple[int, str]:
    """Start the real process against ``ap``, SIGTERM it once ``ap`` counts it as the gimbal's
    primary control, wait for the release to reach ``ap``: (exit status, stderr)."""
    f = tmp_path / "uav.toml"
    f.write_text(f'[autopilot]\nconnection = "udpout:127.0.0.1:{ap.port}"\n[camera]\nsource = "none"\n')
    ap.start()
    proc = subprocess.Popen([sys.executable, "-m", "companion", "--config", str(f)], cwd=Path(__file__).parents[1],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.monotonic() + 120.0  # start-up on a loaded machine; a time-out, not a measurement
        while ap.primary_control != (1, 191) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert ap.primary_control == (1, 191), "the companion never took the gimbal"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60.0)
        deadline = time.monotonic() + 10.0
        while ap.primary_control != (0, 0) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        ap.close()
    return proc.returncode, err


def test_sigterm_stops_the_process_cleanly_and_releases_the_gimbal(truth_world, tmp_path):
    """``systemctl stop`` sends SIGTERM: the real process shuts down as on Ctrl-C (exit 0, the
    gimbal's primary control handed back) instead of dying mid-loop. The SIGTERM may come before the
    companion has read the autopilot's ACK (the next test makes that case certain)."""
    world, truth = truth_world
    ap = FakeAutopilot(truth, world.origin)
    returncode, err = _sigterm_once_the_gimbal_is_given(ap, tmp_path)
    assert returncode == 0, err[-3000:]
    assert "Traceback" not in err and "gimbal control released" in err
    assert ap.primary_control == (0, 0)


class AckWithholdingAutopilot(FakeAutopilot):
    """Gives the gimbal on DO_GIMBAL_MANAGER_CONFIGURE but never ACKs the take: the companion is
    still CONFIGURING when the autopilot already counts it as primary control (what a SIGTERM
    between the ACK's sending and its reading meets; flaky before, deterministic here)."""

    def _ack(self, m, result, addr):
        if m.command == mavlink2.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE and m.param1 == 1:
            return
        super()._ack(m, result, addr)


def test_sigterm_before_the_gimbal_ack_was_read_still_releases_the_gimbal(truth_world, tmp_path):
    world, truth = truth_world
    ap = AckWithholdingAutopilot(truth, world.origin)
    returncode, err = _sigterm_once_the_gimbal_is_given(ap, tmp_path)
    assert returncode == 0, err[-3000:]
    # still CONFIGURING (its ACK not read yet), or fallen back to DO_MOUNT_CONTROL after the retries:
    # either way the request was never refused, so the companion releases what the autopilot gave it
    assert "Traceback" not in err and "gimbal control released (asked for with DO_GIMBAL_MANAGER_CONFIGURE" in err
    assert ap.primary_control == (0, 0)


def test_mavsdk_gimbal_backend_takes_the_gimbal_and_tracks(truth_world):
    """``gimbal.backend = "mavsdk"``: the mavsdk Gimbal plugin (own connection, ids 1/190) takes
    control of the fake gimbal manager and the companion's rate setpoints keep the target in view."""
    try:
        import mavsdk  # noqa: F401
        from mavsdk import Mavsdk  # noqa: F401
    except (ImportError, OSError) as exc:
        pytest.skip(f"mavsdk unavailable: {exc}")
    from sitl.assets import WorldAssets
    from sitl.closed_loop import run_realtime

    world, truth = truth_world

    def tracked(app, ap):  # what the assertions below check: then stop, whatever the wall time it took
        return (any("take_control accepted" in e for e in app.gimbal.events) and len(app.loop.setpoint_times_s) > 50
                and ap.gimbal.mode == "rate" and app.tracker.detections >= 10)

    # MAVSDK's gimbal discovery waits ~6 s on the servo mount's FAILED answer to
    # REQUEST_MESSAGE(GIMBAL_DEVICE_INFORMATION), as with the recorded ArduPilot 4.7; 120 s is a
    # time-out on a loaded machine, not a measurement (the run stops once it has tracked)
    app, ap = run_realtime(world, truth, WorldAssets(world), 120.0,
                           ["gimbal.backend='mavsdk'", "gimbal.rate_max_deg_s=90.0",
                            'gimbal.mavsdk_connection="udpout://127.0.0.1:{ap_port}"'], fps=10.0, until=tracked)
    assert any("take_control accepted" in e for e in app.gimbal.events), app.gimbal.events
    configures = [p[:2] for _, c, p in ap.command_log if c == "MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE"]
    assert (1, 190) in configures  # taken by the plugin's ids (and released at the end)
    assert len(app.loop.setpoint_times_s) > 50 and ap.gimbal.mode == "rate"  # rate setpoints, not one angle
    assert app.tracker.detections >= 10, f"{app.tracker.detections} detections of {app.tracker.frames} frames"
