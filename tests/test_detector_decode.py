"""The numpy decoder shared by every backend: letterbox, NMS, CenterNet and YOLOv8 layouts."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.detector.decode import (
    Detections,
    Letterbox,
    batched_nms,
    centernet_candidates,
    letterbox,
    local_maxima,
    nms,
    postprocess,
    to_tensor,
    yolov8_candidates,
)
from shared.detector.labels import read_yolo_labels
from shared.detector.meta import Normalisation
from shared.geometry.metrics import iou_matrix


def _brute_nms(boxes, scores, thr):
    keep = []
    for i in np.argsort(-scores, kind="stable"):
        if all(iou_matrix(boxes[i:i + 1], boxes[j:j + 1])[0, 0] <= thr for j in keep):
            keep.append(i)
    return keep


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 100_000), thr=st.sampled_from([0.3, 0.5, 0.7]))
def test_nms_equals_brute_force(seed, thr):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 30))
    xy = rng.uniform(0, 100, (n, 2))
    boxes = np.c_[xy, xy + rng.uniform(5, 40, (n, 2))]
    scores = rng.permutation(n) / max(n, 1) + 0.01  # distinct
    assert nms(boxes, scores, thr).tolist() == _brute_nms(boxes, scores, thr)


def test_batched_nms_keeps_other_classes():
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 10.5], [0, 0, 10, 10]], float)
    keep = batched_nms(boxes, np.array([0.9, 0.8, 0.7]), np.array([0, 0, 1]), 0.5)
    assert sorted(keep.tolist()) == [0, 2]


def test_letterbox_round_trip():
    img = np.random.default_rng(0).integers(0, 255, (720, 1280, 3), dtype=np.uint8)
    out, lb = letterbox(img, (640, 480))
    assert out.shape == (480, 640, 3) and lb.scale == pytest.approx(0.5) and (lb.pad_x, lb.pad_y) == (0, 60)
    assert (out[:60] == 114).all() and (out[-60:] == 114).all()
    boxes = np.array([[100.0, 200.0, 300.0, 260.0]])
    np.testing.assert_allclose(lb.to_source(lb.to_input(boxes)), boxes)
    x = to_tensor(out, Normalisation())
    assert x.shape == (1, 3, 480, 640) and x.dtype == np.float32
    np.testing.assert_allclose(x[0, :, 100, 100], out[100, 100, ::-1] / 255.0, rtol=1e-6)  # BGR -> RGB


def _centernet_map(nc=2, h=30, w=40, objects=()):
    out = np.zeros((1, nc + 4, h, w), np.float32)
    out[0, :nc] = 0.001
    for c, x, y, s, bw, bh, dx, dy in objects:
        out[0, c, y, x] = s
        out[0, c, y, x + 1] = s * 0.6  # a shoulder, not a peak
        out[0, nc:, y, x] = np.log(bw / 4), np.log(bh / 4), dx, dy
    return out


def test_centernet_decode_exact():
    out = _centernet_map(objects=[(1, 10, 5, 0.9, 32.0, 16.0, 0.25, 0.5), (0, 30, 20, 0.6, 8.0, 8.0, 0.0, 0.0)])
    boxes, scores, classes = centernet_candidates(out, 2, 4, conf=0.1)
    order = np.argsort(-scores)
    np.testing.assert_allclose(scores[order], [0.9, 0.6], rtol=1e-6)
    assert classes[order].tolist() == [1, 0]
    cx, cy = (10 + 0.25) * 4, (5 + 0.5) * 4
    np.testing.assert_allclose(boxes[order][0], [cx - 16, cy - 8, cx + 16, cy + 8], atol=1e-4)
    lb = Letterbox(0.5, 0.0, 4.0, 320, 200)
    det = postprocess(boxes, scores, classes, lb, ("a", "b"), conf=0.7)
    assert len(det) == 1 and det.names() == ["b"] and det.image_size == (320, 200)
    np.testing.assert_allclose(det.boxes[0], [(cx - 16) * 2, (cy - 8 - 4) * 2, (cx + 16) * 2, (cy + 8 - 4) * 2],
                               atol=1e-3)


def test_centernet_channel_check():
    with pytest.raises(ValueError, match="expected 3 classes"):
        centernet_candidates(np.zeros((1, 6, 4, 4), np.float32), 3, 4)


def test_local_maxima():
    heat = np.zeros((1, 5, 5), np.float32)
    heat[0, 2, 2], heat[0, 2, 3], heat[0, 0, 0] = 0.9, 0.5, 0.4
    m = local_maxima(heat)
    assert m[0, 2, 2] and not m[0, 2, 3] and m[0, 0, 0]


def test_yolov8_layout():
    n, nc = 50, 3
    out = np.zeros((1, 4 + nc, n), np.float32)
    out[0, :4] = np.array([[100, 100, 20, 10]], np.float32).T
    out[0, 4 + 2, 7] = 0.8  # anchor 7: class 2
    out[0, 4 + 0, 7] = 0.3  # and class 0 lower
    out[0, :4, 7] = [50, 60, 40, 20]
    out[0, 4 + 1, 9] = 0.6
    out[0, :4, 9] = [52, 61, 40, 20]
    boxes, scores, classes = yolov8_candidates(out, nc, conf=0.25)
    assert sorted(zip(classes.tolist(), np.round(scores, 3).tolist(), strict=True)) == [(1, 0.6), (2, 0.8)]
    b, s, c = yolov8_candidates(out, nc, conf=0.25, multi_label=True)
    assert sorted(c.tolist()) == [0, 1, 2]
    np.testing.assert_allclose(boxes[classes == 2][0], [30, 50, 70, 70])
    with pytest.raises(ValueError, match="has 3 classes"):
        yolov8_candidates(out, 2)


def test_detections_crops_and_yolo_lines(tmp_path):
    out = _centernet_map(objects=[(0, 10, 10, 0.9, 16.0, 12.0, 0.5, 0.5)])
    boxes, scores, classes = centernet_candidates(out, 2, 4, conf=0.1)
    det = postprocess(boxes, scores, classes, Letterbox(1.0, 0, 0, 160, 120), ("road_sign", "shop_sign"))
    img = np.zeros((120, 160, 3), np.uint8)
    (crop,) = det.crops(img, margin=0.0)
    assert crop.shape == (12, 16, 3)
    p = tmp_path / "p.txt"
    p.write_text("\n".join(det.to_yolo_lines()) + "\n")
    c, b, s = read_yolo_labels(p, 2, with_confidence=True)
    np.testing.assert_allclose(b[0] * [160, 120, 160, 120], det.boxes[0], atol=1e-3)
    assert c.tolist() == [0] and s[0] == pytest.approx(0.9, abs=1e-4)


def test_sign_regions_merge_one_sign_called_both_classes():
    # One sign scored as road (0.40) and as shop (0.25): one region, the better box. A second
    # sign elsewhere and a ground vehicle (not a sign class) on top of the first sign.
    boxes = np.array([[0, 186, 31, 207], [0, 183, 32, 206], [300, 100, 340, 130], [2, 185, 30, 205]], float)
    det = Detections(boxes, np.array([0.40, 0.25, 0.30, 0.90]), np.array([0, 1, 1, 2]),
                     ("road_sign", "shop_sign", "ground_vehicle"), (640, 480))
    # IoU of the first two: overlap 31 x 20 = 620 of 31 x 21 = 651 and 32 x 23 = 736 -> 620 / 767 = 0.81
    assert det.sign_regions() == [(0.0, 186.0, 31.0, 207.0), (300.0, 100.0, 340.0, 130.0)]
    assert det.sign_regions(iou_threshold=0.9) == [(0.0, 186.0, 31.0, 207.0), (300.0, 100.0, 340.0, 130.0),
                                                   (0.0, 183.0, 32.0, 206.0)]
    assert det.sign_regions(classes=("shop_sign",)) == [(300.0, 100.0, 340.0, 130.0), (0.0, 183.0, 32.0, 206.0)]
    assert det.select(np.zeros(4, bool)).sign_regions() == []
