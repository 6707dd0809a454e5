"""The detector's ground_vehicle class as the companion's target detector, on UAV frames rendered by
the simulator: it finds the vehicle where the roof marker is, and the config selects it."""

import math

import numpy as np
import pytest

from companion.config import TrackerConfig
from companion.tracking_task import MarkerTargetDetector, VehicleClassTargetDetector
from sitl.assets import WorldAssets
from sitl.fake_autopilot import FakeAutopilot
from sitl.render import uav_intrinsics
from sitl.scenario import track_with_gimbal
from sitl.trajectory import simulate_truth
from sitl.world import generate_world


@pytest.fixture(scope="module")
def frames():
    world = generate_world(5, "street")
    truth = simulate_truth(world, 30.0, 50.0, 5)
    track_with_gimbal(truth)
    ap = FakeAutopilot(truth, world.origin, assets=WorldAssets(world), uav_intrinsics=uav_intrinsics(1280, 720))
    try:
        out = []
        for t in np.arange(2.0, 30.0, 2.5):
            ap.step(float(t))
            k = ap.index(float(t) + 2.0)  # point the gimbal where the truth's tracking gimbal looks
            ap.gimbal.set_angles(float(truth.gimbal_pitch_rad[k]), float(truth.gimbal_yaw_rad[k]), yaw_earth=True)
            ap.step(float(t) + 2.0)
            out.append(ap.render_uav_frame().colour_bgr)
        return out
    finally:
        ap.close()


def test_vehicle_class_agrees_with_the_roof_marker(frames):
    det = VehicleClassTargetDetector()
    marker = MarkerTargetDetector("4x4_50", 7)
    both = 0
    for img in frames:
        m, v = marker.detect(img), det.detect(img)
        if m and v:
            both += 1
            assert math.hypot(v[0][0] - m[0][0], v[0][1] - m[0][1]) < 6.0  # vs roof marker; measured <= 2.7 px
    assert both >= 0.9 * len(frames)


def test_config_selects_and_checks_the_detector():
    assert TrackerConfig(detector="vehicle_class").detector == "vehicle_class"
    with pytest.raises(ValueError, match="detector must be one of"):
        TrackerConfig(detector="yolo")
    with pytest.raises(ValueError, match="has no class"):
        VehicleClassTargetDetector(class_name="bicycle")
