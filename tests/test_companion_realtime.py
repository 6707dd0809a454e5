"""The companion as a real process: threads on the wall clock against the fake autopilot running in
real time over UDP. A vision stage slower than the frame rate must not delay the gimbal setpoints
(they keep their rate; frames are dropped instead)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from companion.app import CompanionApp
from companion.config import CompanionConfig
from companion.gimbal_client import GimbalMode
from companion.ports import Frame
from shared.config import load_config
from shared.link import SystemClock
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


class SlowDetector:
    """0.3 s per frame: slower than the camera and far slower than the setpoint period."""

    def __init__(self):
        self.calls = 0

    def detect(self, image):
        self.calls += 1
        time.sleep(0.3)
        return []


@pytest.fixture(scope="module")
def truth_world():
    world = generate_world(5, "street")
    return world, simulate_truth(world, 10.0, 50.0, 5)


def test_slow_vision_does_not_delay_setpoints(truth_world):
    world, truth = truth_world
    ap = FakeAutopilot(truth, world.origin)
    clock = SystemClock()
    cfg = load_config(CompanionConfig, None, [f'autopilot.connection="udpout:127.0.0.1:{ap.port}"',
                                              'camera.source="external"', "gimbal.setpoint_rate_hz=25.0"])
    detector = SlowDetector()
    app = CompanionApp(cfg, clock, BlankCamera(clock), detector=detector)
    ap.start()
    try:
        app.run(duration_s=3.0)
    finally:
        ap.stop()
        app.close()
        ap.close()
    assert app.gimbal.mode is GimbalMode.MANAGER
    t = np.asarray(app.loop.setpoint_times_s)
    assert len(t) >= 0.8 * 25 * (t[-1] - t[0]) and t[-1] - t[0] > 1.5
    gaps = np.diff(t)
    assert gaps.max() < 0.15, f"a setpoint gap of {gaps.max() * 1000:.0f} ms while vision took 300 ms per frame"
    assert 3 <= detector.calls <= 12 and app.loop.dropped_results == 0
    assert ap.gimbal.commands >= len(t) - 2  # the fake gimbal got them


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
    finally:
        ap.close()
    cmds = {c for _, c, _ in ap.command_log}
    assert {"MAV_CMD_SET_MESSAGE_INTERVAL", "MAV_CMD_REQUEST_MESSAGE", "MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE"} <= cmds
    assert ap.primary_control == (1, 191)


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
    # 12 s: MAVSDK's gimbal discovery waits ~6 s on the servo mount's FAILED answer to
    # REQUEST_MESSAGE(GIMBAL_DEVICE_INFORMATION), as with the recorded ArduPilot 4.7
    app, ap = run_realtime(world, truth, WorldAssets(world), 12.0,
                           ["gimbal.backend='mavsdk'", "gimbal.rate_max_deg_s=90.0",
                            'gimbal.mavsdk_connection="udpout://127.0.0.1:{ap_port}"'], fps=10.0)
    assert any("take_control accepted" in e for e in app.gimbal.events), app.gimbal.events
    assert ap.primary_control == (1, 190)
    assert len(app.loop.setpoint_times_s) > 50 and ap.gimbal.mode == "rate"  # >= 2 s of 25 Hz rates
    assert app.tracker.detections >= 10, f"{app.tracker.detections} detections of {app.tracker.frames} frames"
