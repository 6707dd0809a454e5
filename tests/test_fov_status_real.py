"""Issue #10 through the real path: ``scenefix-sitl replay`` plays the ArduCopter 4.7 SITL gimbal
flight over UDP into the real companion, which publishes CAMERA_FOV_STATUS from telemetry alone;
the test reads OUT.tlog. In the ROI window (boot 131-165 s) the autopilot pointed its servo
gimbal at a known ground point: the image centre's ground points must land on it with the
``servo_joints`` model, and must not with ``stabilised`` (the wrong model for a servo mount).
Issue #21 item 3: with NO config (``gimbal.model = "auto"``, the default) the companion reads
``servo_joints`` from the recorded MNT1_TYPE = 1 PARAM_VALUE and gets the same accuracy."""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from shared.geometry.geodesy import GeodeticOrigin, ned_from_geodetic  # noqa: E402
from shared.geometry.rotations import R_from_quat  # noqa: E402
from sitl.cli import main as sitl_main  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mavlink"
GIMBAL = DATA / "ardupilot_sitl_copter_gimbal_flight.tlog"
ROI_LAT_DEG, ROI_LON_DEG = -35.3632161, 149.1653402  # DO_SET_ROI_LOCATION, alt 0 m above home
INT32_MIN = -(2**31)

pytestmark = pytest.mark.skipif(not GIMBAL.exists(), reason=f"real recording not present: {GIMBAL}")


def _fov_messages(path: Path) -> list:
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while (m := conn.recv_match(type="CAMERA_FOV_STATUS")) is not None:
        out.append(m)
    conn.close()
    return out


def _home_alt_m() -> float:
    conn = mavutil.mavlink_connection(str(GIMBAL), dialect="ardupilotmega")
    m = conn.recv_match(type="HOME_POSITION")
    conn.close()
    return m.altitude * 1e-3


def _roi_errors_m(msgs, home_alt_m: float) -> np.ndarray:
    roi = GeodeticOrigin(ROI_LAT_DEG, ROI_LON_DEG, home_alt_m)
    errs = []
    for m in msgs:
        if 131.0 <= m.time_boot_ms * 1e-3 <= 165.0:
            assert m.lat_image != INT32_MIN, "the ROI was below the horizon all the time"
            d = ned_from_geodetic(m.lat_image * 1e-7, m.lon_image * 1e-7, home_alt_m, roi)
            errs.append(math.hypot(d[0], d[1]))
    return np.asarray(errs)


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record) -> None:
        self.lines.append(record.getMessage())


@pytest.fixture(scope="module")
def servo_run(tmp_path_factory):
    """The whole flight with no config at all: the model comes from the autopilot."""
    tmp = tmp_path_factory.mktemp("fov")
    out = tmp / "OUT.tlog"
    buf = io.StringIO()
    lines = _Lines()
    logger = logging.getLogger("companion.gimbal_model_detect")
    old_level = logger.level
    logger.setLevel(logging.INFO)
    logger.addHandler(lines)
    try:
        with contextlib.redirect_stdout(buf):  # scenefix-sitl's entry point, in this process
            rc = sitl_main(["replay", str(GIMBAL), "--to", "companion", "--fast", "--record", str(out)])
    finally:
        logger.removeHandler(lines)
        logger.setLevel(old_level)
    assert rc == 0
    return out, buf.getvalue(), lines.lines


def test_no_config_detects_the_servo_mount_once_with_the_reason(servo_run):
    _, _, lines = servo_run
    decided = [t for t in lines if t.startswith("gimbal model ")]
    assert decided == ["gimbal model servo_joints: MNT1_TYPE = 1 (ArduPilot servo mount: its reports are "
                       "body-frame servo demands)"]


def test_servo_joints_boresight_lands_on_the_roi(servo_run):
    """No config: the issue measured 30.8 m median / 117.8 m p95 with the old default
    ``stabilised``; measured here 0.67 m median, 1.65 m p95 (auto -> servo_joints)."""
    out, stdout, _ = servo_run
    msgs = _fov_messages(out)
    home = _home_alt_m()
    errs = _roi_errors_m(msgs, home)
    assert len(errs) >= 34  # >= 1 Hz over the 34 s window
    # measured: 0.67 m median, 1.65 m p95 (the probe: 0.62 / 1.6)
    assert np.median(errs) < 1.0 and np.percentile(errs, 95) < 2.5, (np.median(errs), np.percentile(errs, 95))
    assert "CAMERA_FOV_STATUS" in stdout


def test_fov_status_fields_rate_and_no_ground_sentinel(servo_run):
    out, _, _ = servo_run
    msgs = _fov_messages(out)
    home = _home_alt_m()
    t = np.array([m.time_boot_ms * 1e-3 for m in msgs])
    # >= 1 Hz for the whole flight once the autopilot has a position (GPS from ~20 s of boot)
    for t0 in range(30, 245, 5):
        assert np.count_nonzero((t >= t0) & (t < t0 + 5)) >= 5, f"gap in CAMERA_FOV_STATUS at boot {t0} s"
    misses = 0
    for m in msgs:
        assert all(math.isfinite(c) for c in m.q) and abs(np.linalg.norm(m.q) - 1.0) < 1e-5
        assert math.isfinite(m.hfov) and math.isfinite(m.vfov) and m.hfov == pytest.approx(70.0, abs=0.01)
        boresight = R_from_quat(m.q)[:, 0]
        if m.lat_image == INT32_MIN:  # the spec's "at infinity": the line of sight misses the ground
            misses += 1
            assert m.lon_image == INT32_MIN and m.alt_image == INT32_MIN
            h = m.alt_camera * 1e-3 - home
            # at or above the horizontal, on the ground, or a hit beyond the horizon of a round earth
            assert boresight[2] <= 1e-6 or h <= 0.02 or h / boresight[2] > 0.99 * math.sqrt(2 * 6_371_000.0 * h)
        else:
            assert boresight[2] > 0  # looking down
            # home altitude: HOME_POSITION, or GLOBAL_POSITION_INT alt - relative_alt before the first one
            assert m.alt_image * 1e-3 == pytest.approx(home, abs=0.02)
            # the ground point lies along the boresight from the camera
            cam = GeodeticOrigin(m.lat_camera * 1e-7, m.lon_camera * 1e-7, m.alt_camera * 1e-3)
            d = ned_from_geodetic(m.lat_image * 1e-7, m.lon_image * 1e-7, m.alt_image * 1e-3, cam)
            if np.linalg.norm(d) > 5.0:  # in flight (on the ground degE7 / mm quantisation dominates)
                assert np.dot(d / np.linalg.norm(d), boresight) > 0.9999
    # the recording commands pitch 0 (54.9 s), +10 deg/s up (63.9 s), neutral / retract (168-174 s): misses exist
    assert misses > 20


def test_stabilised_model_fails_the_threshold_on_a_servo_mount(tmp_path):
    """The same window read with the horizon-referenced model (what most MAVLink gimbals need):
    wrong for this servo mount, the ROI is missed by metres (measured 13.9 m median, 94 m p95)."""
    from sitl.replay import run_replay

    out = tmp_path / "OUT.tlog"
    summary = run_replay(GIMBAL, "companion", out, overrides=['gimbal.model="stabilised"'], start_s=126.0,
                         duration_s=38.0)
    assert summary.played > 5000
    errs = _roi_errors_m(_fov_messages(out), _home_alt_m())
    assert len(errs) >= 34
    assert not (np.median(errs) < 1.0 and np.percentile(errs, 95) < 2.5)
    assert np.median(errs) > 5.0 and np.percentile(errs, 95) > 20.0


def test_auto_mid_flight_asks_the_autopilot_and_the_replay_answers_from_the_log(tmp_path):
    """Replayed from 126 s, the recorded PARAM_VALUE (2.7 s) is not played: the companion's own
    PARAM_REQUEST_READ(MNT1_TYPE) is answered with the log's copy, and the model is servo_joints."""
    from sitl.replay import run_replay

    out = tmp_path / "OUT.tlog"
    summary = run_replay(GIMBAL, "companion", out, start_s=126.0, duration_s=38.0)
    app = summary.process.app
    assert app.gimbal_model.model.value == "servo_joints" and app.gimbal_model.decisive
    assert "MNT1_TYPE = 1" in app.gimbal_model.reason
    errs = _roi_errors_m(_fov_messages(out), _home_alt_m())
    assert len(errs) >= 30
    assert np.median(errs) < 1.0, np.median(errs)
