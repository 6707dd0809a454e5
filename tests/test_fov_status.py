"""CAMERA_FOV_STATUS on constructed cases: the ground point under the image centre, the spec's
INT32_MIN when the line of sight misses the ground (incl. beyond the horizon of a round earth),
the gimbal model decides, the attitude of the gimbal sample's own instant is used, nothing is
sent while an input is stale, and the config refuses bad rates."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from companion.config import CameraConfig, FreshnessConfig  # noqa: E402
from companion.fov_status import INT32_MIN, FovStatusTask, HistoryInputs  # noqa: E402
from shared.geometry.geodesy import GeodeticOrigin, ned_from_geodetic  # noqa: E402
from shared.geometry.rotations import R_ned_from_body_euler, quat_from_euler  # noqa: E402
from shared.mavlink.gimbal_models import GimbalAttitudeModel, boresight_ground_point  # noqa: E402

HOME = GeodeticOrigin(-35.3632610, 149.1652299, 584.0)
NAN = float("nan")


class Harness:
    def __init__(self, model="servo_joints") -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.inputs = HistoryInputs(1, 2)
        self.sent = []
        self.task = FovStatusTask(self.inputs, GimbalAttitudeModel.parse(model), CameraConfig().intrinsics,
                                  FreshnessConfig(), 5.0, lambda name, f: self.sent.append(f))

    def feed(self, msg, now_s):
        msg.pack(self.mav)
        self.inputs.handle(msg, now_s)

    def state(self, t_s, roll=0.0, pitch=0.0, yaw=0.0, g_roll=0.0, g_pitch=-0.5, g_yaw=0.0, h_m=40.0, flags=44,
              vel_n=0.0):
        boot_ms = int(round(t_s * 1000))
        self.feed(mavlink.MAVLink_attitude_message(boot_ms, roll, pitch, yaw, 0, 0, 0), t_s)
        self.feed(mavlink.MAVLink_global_position_int_message(
            boot_ms, int(round(HOME.lat_deg * 1e7)), int(round(HOME.lon_deg * 1e7)),
            int(round((HOME.alt_m + h_m) * 1e3)), int(round(h_m * 1e3)), int(round(vel_n * 100)), 0, 0, 0), t_s)
        q = [float(c) for c in quat_from_euler(g_roll, g_pitch, g_yaw)]
        self.feed(mavlink.MAVLink_gimbal_device_attitude_status_message(0, 0, boot_ms, flags, q, NAN, NAN, NAN, 0, NAN,
                                                                        NAN, 1), t_s)

    def tick(self, now_s):
        n = len(self.sent)
        self.task.tick(now_s)
        return self.sent[-1] if len(self.sent) > n else None


def _ground_ne(f) -> np.ndarray:
    return ned_from_geodetic(f["lat_image"] * 1e-7, f["lon_image"] * 1e-7, HOME.alt_m, HOME)[:2]


def test_level_vehicle_45_deg_down_looking_east():
    h = Harness()
    h.state(10.0, yaw=math.radians(90), g_pitch=math.radians(-45))
    f = h.tick(10.0)
    np.testing.assert_allclose(_ground_ne(f), [0.0, 40.0], atol=0.02)
    assert f["alt_image"] == 584000 and f["alt_camera"] == 624000 and f["time_boot_ms"] == 10000
    assert f["hfov"] == pytest.approx(70.0) and f["vfov"] == pytest.approx(2 * math.degrees(math.atan(
        math.tan(math.radians(35)) * 720 / 1280)))
    assert all(math.isfinite(c) for c in f["q"])


def test_line_of_sight_above_horizon_is_int32_min_and_nothing_is_nan():
    h = Harness()
    h.state(10.0, g_pitch=math.radians(5))
    f = h.tick(10.0)
    assert f["lat_image"] == f["lon_image"] == f["alt_image"] == INT32_MIN
    assert f["lat_camera"] != INT32_MIN and all(math.isfinite(c) for c in f["q"])
    # a hair below the horizontal: a flat plane would be hit 4000 km away, a round earth not at all
    R = R_ned_from_body_euler(0.0, -1e-5, 0.0)
    assert boresight_ground_point(HOME.lat_deg, HOME.lon_deg, HOME.alt_m + 40.0, HOME.alt_m, R) is None
    R = R_ned_from_body_euler(0.0, math.radians(-1.0), 0.0)  # 2.3 km away, inside the 22.6 km horizon
    assert boresight_ground_point(HOME.lat_deg, HOME.lon_deg, HOME.alt_m + 40.0, HOME.alt_m, R) is not None


def test_servo_joints_compose_the_vehicle_lean_stabilised_does_not():
    lean = math.radians(-12.0)  # nose down, as in forward flight
    servo, stab = Harness("servo_joints"), Harness("stabilised")
    for h in (servo, stab):
        h.state(10.0, pitch=lean, g_pitch=math.radians(-33.0))
    fs, ft = servo.tick(10.0), stab.tick(10.0)
    # servo joints: the camera looks 45 deg down (33 + 12); stabilised: 33 deg down
    assert _ground_ne(fs)[0] == pytest.approx(40.0, abs=0.05)
    assert _ground_ne(ft)[0] == pytest.approx(40.0 / math.tan(math.radians(33.0)), abs=0.05)


def test_attitude_of_the_gimbal_samples_instant_and_position_extrapolated():
    h = Harness()
    h.state(10.0, pitch=math.radians(-12.0), g_pitch=math.radians(-33.0), vel_n=5.0)
    boot_ms = 10050  # a newer ATTITUDE (level) arrives after the gimbal sample: not the one to use
    h.feed(mavlink.MAVLink_attitude_message(boot_ms, 0.0, 0.0, 0.0, 0, 0, 0), 10.05)
    f = h.tick(10.05)
    assert _ground_ne(f)[0] == pytest.approx(40.0, abs=0.05)
    # the gimbal sample 0.1 s after the position: camera 0.5 m further north at 5 m/s
    q = [float(c) for c in quat_from_euler(0.0, math.radians(-33.0), 0.0)]
    h.feed(mavlink.MAVLink_attitude_message(10100, 0.0, math.radians(-12.0), 0.0, 0, 0, 0), 10.1)
    h.feed(mavlink.MAVLink_gimbal_device_attitude_status_message(0, 0, 10100, 44, q, NAN, NAN, NAN, 0, NAN, NAN, 1),
           10.1)
    f = h.tick(10.25)
    cam = ned_from_geodetic(f["lat_camera"] * 1e-7, f["lon_camera"] * 1e-7, HOME.alt_m, HOME)
    assert cam[0] == pytest.approx(0.5, abs=0.02)


def test_stale_inputs_send_nothing_and_rate_is_kept():
    h = Harness()
    assert h.tick(0.0) is None  # nothing yet
    h.state(10.0)
    assert h.tick(10.0) is not None
    assert h.tick(10.1) is None  # 5 Hz
    assert h.tick(10.2) is not None
    assert h.tick(11.0) is None  # the gimbal sample is 1 s old
    assert h.task.skipped["no_gimbal"] >= 2
    for bad in (0.5, 60.0, -1.0):
        with pytest.raises(ValueError, match="fov_status_hz"):
            CameraConfig(fov_status_hz=bad)
    assert CameraConfig(fov_status_hz=0.0).fov_status_hz == 0.0


def test_closest_is_the_first_of_the_nearest_boot_times():
    """HistoryInputs.closest (issue #25: one numpy argmin over the kept boot times) picks what a
    plain scan for the smallest |t - t_query| picks, the first of equals, on random histories."""
    import random
    from types import SimpleNamespace

    from companion.inputs import Stamped

    rng = random.Random(1)
    for _ in range(500):
        h = HistoryInputs(1, 2, history_len=rng.choice([1, 3, 64]))
        for _ in range(rng.randint(0, 80)):
            t = rng.choice([round(rng.uniform(0, 5), 2), 1.0, 2.0])
            h._stored("ATTITUDE", Stamped(SimpleNamespace(t_boot_s=t), 0.0))
        q = rng.choice([rng.uniform(-1, 6), 1.5, 1.0, 2.0])
        best = None
        for s in h.history["ATTITUDE"]:
            if best is None or abs(s.sample.t_boot_s - q) < abs(best.sample.t_boot_s - q):
                best = s
        assert h.closest("ATTITUDE", q) is best
        assert h.closest("GLOBAL_POSITION_INT", q) is None
