"""Eq. 1-3 and mAP against hand-computed cases, and the score CLI on real files."""

import json
import math

import numpy as np
import pytest

from shared.detector.cli import main as detector_main
from shared.detector.labels import LabelFormatError, read_yolo_labels
from shared.geometry.metrics import (
    ImageDetections,
    average_precision,
    evaluate,
    f1_score,
    iou_matrix,
    match_detections,
    precision,
    recall,
)


def test_eq1_3():
    assert precision(8, 2) == pytest.approx(0.8)
    assert recall(8, 8) == pytest.approx(0.5)
    assert f1_score(0.8, 0.5) == pytest.approx(2 * 0.4 / 1.3)
    assert precision(0, 0) == 0.0 and recall(0, 0) == 0.0 and f1_score(0.0, 0.0) == 0.0


def test_iou_and_matching():
    a = [[0, 0, 2, 2]]
    b = [[1, 1, 3, 3], [0, 0, 2, 2], [5, 5, 6, 6]]
    np.testing.assert_allclose(iou_matrix(a, b), [[1 / 7, 1.0, 0.0]])
    # two predictions on one truth box: only the higher score is a TP
    tp = match_detections([[0, 0, 2, 2], [0, 0, 2, 2.1]], [0.3, 0.9], [[0, 0, 2, 2]], 0.5)
    assert list(tp) == [False, True]


def test_average_precision_hand_computed():
    # 2 truths; ranked: TP, FP, TP -> precision envelope 1.0 up to recall .5, 2/3 up to 1.0
    ap = average_precision([0.9, 0.8, 0.7], [True, False, True], 2)
    expected = (51 * 1.0 + 50 * (2 / 3)) / 101
    assert ap == pytest.approx(expected)
    assert average_precision([0.9], [True], 1) == pytest.approx(1.0)
    assert math.isnan(average_precision([], [], 0))


def test_evaluate_perfect_and_with_errors():
    truth = np.array([[0.1, 0.1, 0.3, 0.3], [0.5, 0.5, 0.7, 0.9]])
    perfect = ImageDetections(truth, np.array([0.9, 0.8]), np.array([0, 1]), truth, np.array([0, 1]))
    rep = evaluate([perfect], ["road_sign", "shop_sign"])
    assert rep.precision == rep.recall == rep.f1 == 1.0
    assert rep.map50 == pytest.approx(1.0) and rep.map50_95 == pytest.approx(1.0)
    # shop sign box shifted: IoU = 0.07 / 0.09 = 0.78, a TP at IoU 0.5..0.75, a miss at 0.8..0.95
    shifted = truth.copy()
    shifted[1] = [0.5, 0.55, 0.7, 0.95]
    fp = np.vstack([shifted, [[0.8, 0.0, 0.9, 0.1]]])
    im = ImageDetections(fp, np.array([0.9, 0.8, 0.5]), np.array([0, 1, 0]), truth, np.array([0, 1]))
    rep = evaluate([im], ["road_sign", "shop_sign"])
    assert rep.per_class["road_sign"]["fp"] == 1 and rep.per_class["road_sign"]["precision"] == 0.5
    assert rep.per_class["shop_sign"]["map50"] == pytest.approx(1.0)
    assert rep.per_class["shop_sign"]["map50_95"] == pytest.approx(0.6)
    assert rep.precision == pytest.approx(2 / 3) and rep.recall == 1.0


def test_label_errors_name_file_and_line(tmp_path):
    f = tmp_path / "a.txt"
    f.write_text("0 0.5 0.5 0.1 0.1\n7 0.5 0.5 0.1 0.1\n")
    with pytest.raises(LabelFormatError, match=r"a.txt:2: unknown class id 7"):
        read_yolo_labels(f, 2)
    f.write_text("0 1.5 0.5 0.1 0.1\n")
    with pytest.raises(LabelFormatError, match=r"a.txt:1: cx, cy, w, h must lie in \[0, 1\]"):
        read_yolo_labels(f, 2)
    f.write_text("")
    c, b, s = read_yolo_labels(f, 2)
    assert len(c) == 0 and b.shape == (0, 4)


def test_score_cli(tmp_path, capsys):
    truth, pred = tmp_path / "truth", tmp_path / "pred"
    truth.mkdir()
    pred.mkdir()
    (truth / "img1.txt").write_text("0 0.2 0.2 0.1 0.1\n1 0.6 0.6 0.2 0.2\n")
    (truth / "img2.txt").write_text("")  # background
    (truth / "img3.txt").write_text("1 0.5 0.5 0.2 0.2\n")  # no prediction file: a miss
    (pred / "img1.txt").write_text("0 0.2 0.2 0.1 0.1 0.9\n1 0.6 0.6 0.2 0.2 0.8\n")
    (pred / "img2.txt").write_text("0 0.8 0.8 0.1 0.1 0.7\n")
    assert detector_main(["score", "--pred", str(pred), "--truth", str(truth), "--names",
                          "road_sign,shop_sign", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"precision", "recall", "f1", "map50", "map50_95", "per_class"}
    assert out["precision"] == pytest.approx(2 / 3) and out["recall"] == pytest.approx(2 / 3)
    assert out["per_class"]["shop_sign"]["recall"] == pytest.approx(0.5)
    (pred / "orphan.txt").write_text("")
    assert detector_main(["score", "--pred", str(pred), "--truth", str(truth)]) == 2
    assert "without ground truth" in capsys.readouterr().err
