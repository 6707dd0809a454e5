"""ArUco target detection on rendered UAV views of a roof marker."""

import math

import cv2
import numpy as np
import pytest

from companion.marker import MarkerDetector
from shared.geometry.camera import CameraIntrinsics, pixel_from_ned_point

CAM = CameraIntrinsics.from_hfov(1280, 720, math.radians(70))


def render_view(detector, yaw, pitch, uav_ned, marker_ned, side_m=0.8, seed=0):
    """Project a flat roof marker (side ``side_m``) through the camera model into a noisy
    ground image; returns the image and the true projected centre."""
    tex = detector.render(200)
    tex = cv2.copyMakeBorder(tex, 20, 20, 20, 20, cv2.BORDER_CONSTANT, value=255)  # white quiet zone
    full_m = side_m * 240 / 200
    h = full_m / 2
    corners = np.array([[h, -h, 0], [h, h, 0], [-h, h, 0], [-h, -h, 0]]) + marker_ned  # N-E square
    uv, ok = pixel_from_ned_point(corners, uav_ned, CAM, yaw, pitch)
    assert ok.all()
    src = np.float32([[0, 0], [239, 0], [239, 239], [0, 239]])
    H = cv2.getPerspectiveTransform(src, uv.astype(np.float32))
    rng = np.random.default_rng(seed)
    img = rng.integers(60, 140, (CAM.height_px, CAM.width_px), dtype=np.uint8)
    warped = cv2.warpPerspective(tex, H, (CAM.width_px, CAM.height_px), flags=cv2.INTER_LINEAR, borderValue=0)
    mask = cv2.warpPerspective(np.full_like(tex, 255), H, (CAM.width_px, CAM.height_px), borderValue=0)
    img = np.where(mask > 128, warped, img).astype(np.uint8)
    img = cv2.GaussianBlur(img, (3, 3), 0.6)
    centre, _ = pixel_from_ned_point(np.asarray(marker_ned, dtype=float), uav_ned, CAM, yaw, pitch)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), centre


@pytest.mark.parametrize("yaw_deg, pitch_deg, east_m", [(0, -60, 0.0), (30, -45, 2.0), (200, -80, -1.0)])
def test_marker_centre_within_a_pixel(yaw_deg, pitch_deg, east_m):
    det = MarkerDetector("4x4_50", marker_id=7)
    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    uav = np.array([0.0, 0.0, -25.0])
    horiz = 25.0 / math.tan(-pitch)
    marker = np.array([horiz * math.cos(yaw), horiz * math.sin(yaw) + east_m, 0.0])
    img, centre = render_view(det, yaw, pitch, uav, marker, side_m=1.0)
    found = det.detect(img)
    assert len(found) == 1 and found[0].marker_id == 7
    assert math.hypot(found[0].centre_px[0] - centre[0], found[0].centre_px[1] - centre[1]) < 1.0


def test_other_ids_and_bad_images():
    det = MarkerDetector(marker_id=3)
    img, _ = render_view(MarkerDetector(marker_id=7), 0.0, math.radians(-60), np.array([0, 0, -25.0]),
                         np.array([25 / math.tan(math.radians(60)), 0, 0]), side_m=1.0)
    assert det.detect(img) == []
    assert MarkerDetector(marker_id=None).detect(img)[0].marker_id == 7
    with pytest.raises(ValueError, match="empty"):
        det.detect(np.zeros((0, 0), np.uint8))
    with pytest.raises(ValueError, match="8-bit"):
        det.detect(np.zeros((10, 10), np.uint16))
    with pytest.raises(ValueError, match="dictionary"):
        MarkerDetector("7x7")
