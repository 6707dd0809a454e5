"""Ground camera adapters: the real D435 recording through pyrealsense2 (when the extra is
installed and the data present), and the in-memory port."""

from pathlib import Path

import numpy as np
import pytest

from ground.camera import CameraUnavailable, EndOfRecording, Frame, NumpyCamera, RealSenseCamera, optical_to_frd
from shared.geometry.camera import CameraIntrinsics
from shared.geometry.scene_geometry import depth_at_box_m

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
BAG = DATA / "realsense" / "d435_single_depth_color_640x480.bag"


def _rs_or_skip():
    pytest.importorskip("pyrealsense2", reason="the realsense extra is not installed or lacks libusb-1.0",
                        exc_type=ImportError)
    if not BAG.exists():
        pytest.skip(f"real recording not present: {BAG}")


def test_real_d435_bag_unaligned_depth_is_raw_times_scale():
    _rs_or_skip()
    cam = RealSenseCamera(bag=BAG, align=False)
    try:
        frame = cam.read(timeout_s=5.0)
    finally:
        cam.close()
    assert frame is not None
    assert frame.depth_raw.shape == (480, 640) and frame.depth_raw.dtype == np.uint16
    assert frame.depth_scale_m == pytest.approx(0.001, rel=1e-4)
    # values documented for this recording: 1.54 m at the centre pixel, 93 % valid, depth intrinsics
    assert frame.depth_raw[240, 320] * frame.depth_scale_m == pytest.approx(1.54, abs=0.001)
    assert (frame.depth_raw > 0).mean() == pytest.approx(0.933, abs=0.01)
    assert frame.intrinsics.fx_px == pytest.approx(390.43, abs=0.01)
    assert frame.intrinsics.cx_px == pytest.approx(331.39, abs=0.01)
    z = depth_at_box_m(frame.depth_raw, (310, 230, 330, 250), frame.depth_scale_m, window_px=3)
    assert z == pytest.approx(1.54, abs=0.02)


def test_real_d435_bag_aligned_to_colour():
    _rs_or_skip()
    cam = RealSenseCamera(bag=BAG, align=True)
    try:
        frame = cam.read(timeout_s=5.0)
        try:  # the recording holds one colour frame: a timeout or its end, no crash
            assert cam.read(timeout_s=1.0) is None
        except EndOfRecording:
            pass
    finally:
        cam.close()
    assert frame.color_bgr.shape == (480, 640, 3)
    assert frame.intrinsics.fx_px == pytest.approx(613.2, abs=0.1)  # colour intrinsics after alignment
    valid = frame.depth_raw[frame.depth_raw > 0] * frame.depth_scale_m
    assert 0.5 < (frame.depth_raw > 0).mean() <= 1.0 and 0.3 < np.median(valid) < 5.0


def test_missing_bag_is_a_clear_error(tmp_path):
    pytest.importorskip("pyrealsense2", reason="the realsense extra is not installed or lacks libusb-1.0",
                        exc_type=ImportError)
    with pytest.raises(CameraUnavailable, match="not found"):
        RealSenseCamera(bag=tmp_path / "nope.bag")


def test_numpy_camera_and_frame_checks():
    intr = CameraIntrinsics(615.0, 615.0, 320.0, 240.0, 640, 480)
    f = Frame(0.0, np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.uint16), 0.001, intr)
    cam = NumpyCamera([f, f])
    assert cam.read(0.1) is f and cam.read(0.1) is f and cam.read(0.1) is None
    cam.close()
    with pytest.raises(CameraUnavailable):
        cam.read(0.1)
    with pytest.raises(ValueError, match="aligned"):
        Frame(0.0, np.zeros((480, 640, 3), np.uint8), np.zeros((240, 320), np.uint16), 0.001, intr)
    assert optical_to_frd((1.0, -9.8, 0.5)) == (0.5, 1.0, -9.8)  # D435i at rest: gravity along -y (up)
