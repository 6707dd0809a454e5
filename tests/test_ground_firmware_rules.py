"""What the real ArduRover 4.7 firmware needs from the ground unit (issue #21, measured on SITL):
a start that does not stay provisional while the vehicle stands and looks around, ``gps_id`` from
the config, GPS_INPUT ``yaw`` not the camera head's, and no vision estimate at full weight once the
estimate is lost (ArduPilot ignores its covariance)."""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from ground.camera import ImuSample  # noqa: E402
from ground.config import load_ground_config  # noqa: E402
from ground.estimator import GroundEstimator  # noqa: E402
from ground.scene_fix import SceneFix  # noqa: E402
from shared.geometry.geodesy import GeodeticOrigin  # noqa: E402
from shared.mavlink.autopilot_feed import AutopilotFeed, FixHealth, PositionEstimate  # noqa: E402
from shared.process.config import ConfigError  # noqa: E402


def _imu(t0, n, gyro_z=0.0, dt=0.005):
    out = []
    for i in range(n):
        out += [ImuSample(t0 + i * dt, "accel", (0.0, 0.0, -9.80665)),
                ImuSample(t0 + i * dt, "gyro", (0.0, 0.0, gyro_z))]
    return out


class NullLink:
    """An autopilot link that sends nowhere and hears nothing (a GroundApp driven by hand)."""

    peers: dict = {}

    def send(self, _msg, **fields):
        pass

    def send_heartbeat(self):
        pass

    def poll(self):
        return []

    def close(self):
        pass


def _estimator(*over) -> GroundEstimator:
    return GroundEstimator(load_ground_config(None, ["vehicle.ground_alt_amsl_m=10.0", "vehicle.origin_lat_deg=32.06",
                                                     "vehicle.origin_lon_deg=118.79", *over]))


def _standing_pan(follow_gyro: bool, pan_rate=0.6, views=6):
    """Provisional start on two fixes of one photo, then the camera pans while the vehicle stands
    (odometer ~0) and each 0.1 s frame re-recognises the same photo: its heading follows the gyro
    (``follow_gyro``) or stays put (a homography that does not see the rotation)."""
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    h0 = math.radians(35.0)
    fix = SceneFix(1.25, np.array([2.0, 1.0]), np.eye(2) * 0.09, h0, math.radians(6.0), "eq8", "SC03", 2,
                   ranges_m=(8.0,), reference_image="SC03_E_035.jpg")
    est.add_scene_fix(fix, 1.25)
    est.add_imu(_imu(1.25, 20), 1.35)
    est.add_scene_fix(dataclasses.replace(fix, t_s=1.35), 1.35)
    assert est.initialised and not est.confirmed
    t, yaw = 1.35, h0
    results = []
    for _ in range(views):
        est.add_imu(_imu(t + 0.005, 20, gyro_z=pan_rate), t + 0.1)
        t, yaw = round(t + 0.1, 6), yaw + pan_rate * 0.1
        est.add_forward_speed(0.02, 0.1)
        view = dataclasses.replace(fix, t_s=t, heading_rad=yaw if follow_gyro else h0,
                                   pos_ne_m=fix.pos_ne_m + 0.05, ranges_m=(8.01,))
        results.append(est.add_scene_fix(view, t))
    return est, results, t


def test_standing_views_of_one_photo_that_follow_the_gyro_confirm_the_start():
    est, results, t = _standing_pan(follow_gyro=True)
    assert est.confirmed and est.counts["confirmed_standing"] == 1 and any(results)
    e = est.estimate(t, 1.7e9)
    assert e.health is FixHealth.HEALTHY  # a 3-D fix the autopilot can take, while standing


def test_standing_views_whose_heading_does_not_follow_the_gyro_stay_provisional():
    est, results, t = _standing_pan(follow_gyro=False)
    assert not est.confirmed and not any(results)
    assert est.estimate(t, 1.7e9).health is FixHealth.DEGRADED


def test_one_view_standing_still_is_one_observation():
    est, results, t = _standing_pan(follow_gyro=True, pan_rate=0.0, views=8)
    assert not est.confirmed and est.counts["still_confirm_one_view"] >= 1
    assert est.estimate(t, 1.7e9).health is FixHealth.DEGRADED


def test_a_moving_vehicle_is_not_confirmed_by_one_photo():
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    fix = SceneFix(1.25, np.array([2.0, 1.0]), np.eye(2) * 0.09, 0.6, math.radians(6.0), "eq8", "S", 2,
                   ranges_m=(8.0,), reference_image="p.jpg")
    est.add_scene_fix(fix, 1.25)
    est.add_scene_fix(dataclasses.replace(fix, t_s=1.35), 1.35)
    t = 1.35
    for _ in range(6):
        est.add_imu(_imu(t + 0.005, 20, gyro_z=0.6), t + 0.1)
        t = round(t + 0.1, 6)
        est.add_forward_speed(2.0, 0.1)  # driving
        est.add_scene_fix(dataclasses.replace(fix, t_s=t), t)
    assert not est.confirmed


def _estimate(health=FixHealth.HEALTHY) -> PositionEstimate:
    return PositionEstimate(1.74e9, 5_000_000, 32.0613, 118.7976, 10.0, (1.0, 2.0, 0.0), np.diag([0.3, 0.4, 0.25]),
                            (1.5, -0.5, 0.0), np.eye(3) * 0.01, 0.0, 0.0, math.radians(100.0), 0.05, health)


@pytest.mark.parametrize("gps_id", [0, 1])
def test_gps_input_gps_id_comes_from_the_config(gps_id):
    cfg = load_ground_config(None, [f"autopilot.gps_id={gps_id}"])
    sent = []
    AutopilotFeed(lambda n, f: sent.append((n, f)), "gps_input", 2, gps_id=cfg.autopilot.gps_id).publish(
        _estimate(), None)
    assert sent[0][1]["gps_id"] == gps_id


def test_gps_id_beyond_two_receivers_is_refused():
    with pytest.raises(ConfigError, match="gps_id"):
        load_ground_config(None, ["autopilot.gps_id=2"])


def test_the_ground_units_gps_input_yaw_is_unknown_not_the_camera_heads():
    """The EKF's heading is the D435i head's (it pans at stops): GPS_INPUT yaw 0 = unknown."""
    from ground.app import GroundApp

    class _Link:
        sent = []

        def send(self, _msg, **fields):
            self.sent.append((_msg, fields))

        def poll(self):
            return []

        def close(self):
            pass

    link = _Link()
    cfg = load_ground_config(None, ['camera.source="external"', 'partner.connection=""',
                                    "vehicle.ground_alt_amsl_m=10"])
    app = GroundApp(cfg, camera=object(), autopilot_link=link, recogniser=False)
    app.output.publish(_estimate(), None)
    g = [f for n, f in link.sent if n == "GPS_INPUT"][0]
    assert g["yaw"] == 0 and g["fix_type"] == 3


def test_vision_is_withheld_while_lost_and_resumes_with_a_reset():
    sent = []
    feed = AutopilotFeed(lambda n, f: sent.append((n, f)), "vision", 2, withhold_vision_when_lost=True)
    o = GeodeticOrigin(32.06, 118.79, 10.0)
    feed.publish(_estimate(), o, 0)
    feed.publish(_estimate(FixHealth.LOST), o, 0)
    feed.publish(_estimate(FixHealth.LOST), o, 0)
    feed.publish(_estimate(FixHealth.DEGRADED), o, 0)
    vpe = [f for n, f in sent if n == "VISION_POSITION_ESTIMATE"]
    assert len(vpe) == 2 and feed.withheld == 2
    assert vpe[0]["reset_counter"] == 0 and vpe[1]["reset_counter"] == 1  # the position may have jumped
    # the companion's feed (default) is unchanged
    sent.clear()
    AutopilotFeed(lambda n, f: sent.append((n, f)), "vision", 1).publish(_estimate(FixHealth.LOST), o, 0)
    assert [n for n, _ in sent] == ["SET_GPS_GLOBAL_ORIGIN", "VISION_POSITION_ESTIMATE"]


def test_a_fix_of_an_older_frame_is_brought_forward_by_the_ins():
    est = _estimator()
    est.add_imu(_imu(0.0, 250), 1.25)
    fix = SceneFix(1.25, np.array([2.0, 1.0]), np.eye(2) * 0.09, 0.6, math.radians(6.0), "eq8", "S", 2,
                   reference_image="p.jpg")
    assert est.bring_forward(fix, est.motion_snapshot()) is fix  # not running: nothing to bring it by
    est.add_scene_fix(fix, 1.25)
    est.add_scene_fix(dataclasses.replace(fix, reference_image="q.jpg"), 1.25)
    snap = est.motion_snapshot()
    est.ekf._ekf.x[0:2, 0] += (0.8, -0.3)  # the INS moved meanwhile (as the IMU of the next frames would)
    est.ekf._ekf.x[4, 0] += 0.05
    moved = est.bring_forward(fix, snap)
    assert moved.pos_ne_m == pytest.approx(fix.pos_ne_m + (0.8, -0.3)) and moved.heading_rad == pytest.approx(0.65)
    assert np.all(np.diag(moved.cov_ne_m2) >= np.diag(fix.cov_ne_m2))
    est.fusion.initialise(np.zeros(2), 1.0, 0.0, 0.1, 2.0, "a restart")
    assert est.bring_forward(fix, snap) is fix  # a restart in between: the two times are not linked


def test_in_real_time_slow_scene_stages_do_not_hold_up_the_imu_and_odometer():
    """The scene stages run in their own thread on the newest frame: every frame still goes
    through the IMU path (the issue measured 3.4 of 5 frames/s processed in real time). No wall-clock
    ratio: the scene stage is held inside its first frame until 20 more frames went through the IMU
    path, which happens only if the two threads are independent (a time-out otherwise). How many
    frames the real process keeps up with on this machine, and how many it drops: ``python -m
    benchmarks ground_latency``."""
    import threading

    from ground.app import GroundApp
    from ground.camera import Frame
    from ground.scene_fix import FrameOutcome, StageTimes

    HELD_FOR_FRAMES = 20

    class _SlowFixer:
        counts: dict = {}

        def __init__(self):
            self.calls, self.threads = 0, set()
            self.inside, self.release = threading.Event(), threading.Event()
            self.frame_times = []

        def process(self, frame, origin_for, prior, prior_sigma, heading):
            self.calls += 1
            self.threads.add(threading.current_thread().name)
            self.frame_times.append(frame.t_s)
            if self.calls == 1:
                self.inside.set()
                self.release.wait(60.0)  # a time-out, not a measurement
            return FrameOutcome(None, "no_scene", StageTimes())

    class _Camera:
        connected = True

        def __init__(self):
            self.t, self.app, self.frames_at_inside, self.held_frames, self.newest_at_release = 0.0, None, None, 0, None

        def read(self, timeout_s):
            fixer, counts = self.app.fixer, self.app.counts
            if fixer.inside.is_set() and not fixer.release.is_set():
                if self.frames_at_inside is None:
                    self.frames_at_inside = counts["frames"]
                self.held_frames = counts["frames"] - self.frames_at_inside
                if self.held_frames >= HELD_FOR_FRAMES:
                    self.newest_at_release = self.t
                    fixer.release.set()
            if fixer.release.is_set() and fixer.calls >= 2:
                self.app.stop()  # the scene thread took its next frame after the hold: enough
            threading.Event().wait(0.002)  # a frame's worth of yielding (no pacing is asserted)
            self.t += 0.02
            return Frame(self.t, np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.uint16), 0.001, None,
                         tuple(_imu(self.t - 0.02, 4)))

        def close(self):
            pass

    cfg = load_ground_config(None, ['camera.source="external"', 'partner.connection=""',
                                    "vehicle.ground_alt_amsl_m=10", "ekf.depth_odometry=false"])
    cam = _Camera()
    app = GroundApp(cfg, camera=cam, autopilot_link=NullLink(), recogniser=False)
    app.fixer = _SlowFixer()
    cam.app = app
    app.run(120.0)  # a time-out on a loaded machine: the camera stops the run once the scene stage moved on
    app.close()
    assert app.fixer.threads == {"ground-scene"}
    assert cam.held_frames >= HELD_FOR_FRAMES, f"{cam.held_frames} frames while the scene stage was held"
    assert app.counts["scene_frames_superseded"] > 0  # the scene thread always took the newest frame
    assert app.fixer.calls >= 2 and app.fixer.frame_times[1] >= cam.newest_at_release - 0.02 - 1e-9
