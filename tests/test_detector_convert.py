"""``scenefix-detector convert``: COCO JSON and the GTSDB ``gt.txt`` form -> the YOLO folders the
detector reads (shared/detector/convert.py)."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.detector.cli import main
from shared.detector.convert import ConvertError, coco_to_yolo, gtsdb_to_yolo, parse_class_map
from shared.detector.data import load_data_yaml, load_split

NAMES = ["road_sign", "shop_sign", "ground_vehicle"]
REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real_signs" / "gtsdb"


def _image(path: Path, w=200, h=100):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.zeros((h, w, 3), np.uint8))


def _coco(tmp_path, with_size=True):
    _image(tmp_path / "src" / "a.jpg")
    _image(tmp_path / "src" / "b.jpg")
    im = [{"id": 1, "file_name": "a.jpg"}, {"id": 2, "file_name": "b.jpg"}]
    if with_size:
        for i in im:
            i.update(width=200, height=100)
    d = {"images": im, "categories": [{"id": 7, "name": "shop_sign"}, {"id": 9, "name": "tree"}],
         "annotations": [{"image_id": 1, "category_id": 7, "bbox": [20, 10, 40, 30]},
                         {"image_id": 1, "category_id": 9, "bbox": [0, 0, 5, 5]},
                         {"image_id": 1, "category_id": 7, "bbox": [0, 0, 9, 9], "iscrowd": 1}]}
    p = tmp_path / "ann.json"
    p.write_text(json.dumps(d))
    return p


@pytest.mark.parametrize("with_size", [True, False])
def test_coco_boxes_become_normalised_yolo_lines(tmp_path, with_size):
    res = coco_to_yolo(_coco(tmp_path, with_size), tmp_path / "src", tmp_path / "out", NAMES)
    assert (res.images, res.boxes, res.skipped) == (2, 1, 2)  # tree unmapped, crowd skipped
    cls, cx, cy, w, h = (float(v) for v in (tmp_path / "out/labels/a.txt").read_text().split())
    assert cls == 1 and (cx, cy, w, h) == pytest.approx((0.2, 0.25, 0.2, 0.3))
    assert (tmp_path / "out/labels/b.txt").read_text() == ""  # a background
    spec = load_data_yaml(res.data_yaml)
    samples = load_split(spec, "train")
    assert spec.names == NAMES and len(samples) == 2 and sum(len(s.classes) for s in samples) == 1


def test_coco_class_map_by_name_id_and_wildcard(tmp_path):
    cmap = parse_class_map(["tree=ground_vehicle", "7=road_sign"], NAMES)
    res = coco_to_yolo(_coco(tmp_path), tmp_path / "src", tmp_path / "out", NAMES, cmap, copy=True)
    assert res.boxes == 2 and not (tmp_path / "out/images/a.jpg").is_symlink()
    assert sorted(line.split()[0] for line in (tmp_path / "out/labels/a.txt").read_text().splitlines()) == ["0", "2"]
    with pytest.raises(ConvertError, match="SOURCE=CLASS"):
        parse_class_map(["tree=bush"], NAMES)


def test_coco_errors_name_the_file(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text('{"images": []}')
    with pytest.raises(ConvertError, match="bad.json"):
        coco_to_yolo(p, tmp_path, tmp_path / "o", NAMES)
    p.write_text(json.dumps({"images": [{"id": 1, "file_name": "missing.jpg", "width": 9, "height": 9}],
                             "annotations": []}))
    with pytest.raises(ConvertError, match="missing.jpg"):
        coco_to_yolo(p, tmp_path, tmp_path / "o", NAMES)


def test_gtsdb_inclusive_corners_backgrounds_and_ppm_names(tmp_path):
    _image(tmp_path / "img" / "00000.jpg", 1360, 800)
    _image(tmp_path / "img" / "00001.jpg", 1360, 800)
    gt = tmp_path / "gt.txt"
    gt.write_text("00000.ppm;774;411;815;446;11\n00000.ppm;10;10;29;29;40\n")
    res = gtsdb_to_yolo(gt, tmp_path / "img", tmp_path / "out", NAMES)
    assert (res.images, res.boxes) == (2, 2)
    first = [float(v) for v in (tmp_path / "out/labels/00000.txt").read_text().splitlines()[0].split()]
    assert first == pytest.approx([0, 0.584559, 0.53625, 0.030882, 0.045], abs=1e-6)  # 42 x 36 px
    assert (tmp_path / "out/labels/00001.txt").read_text() == ""
    res = gtsdb_to_yolo(gt, tmp_path / "img", tmp_path / "out2", NAMES, parse_class_map(["11=road_sign"], NAMES))
    assert (res.boxes, res.skipped) == (1, 1)
    gt.write_text("00000.ppm;774;411;815\n")
    with pytest.raises(ConvertError, match=r"gt.txt:1"):
        gtsdb_to_yolo(gt, tmp_path / "img", tmp_path / "out3", NAMES)


def test_cli_convert(tmp_path, capsys):
    assert main(["convert", "coco", str(_coco(tmp_path)), "--images", str(tmp_path / "src"),
                 "--out", str(tmp_path / "out")]) == 0
    assert "2 images, 1 boxes" in capsys.readouterr().out
    assert main(["convert", "coco", str(_coco(tmp_path)), "--images", str(tmp_path / "src"),
                 "--out", str(tmp_path / "out"), "--map", "x=nothing"]) == 2


@pytest.mark.skipif(not (REAL / "gt.txt").is_file(), reason=f"{REAL} (shared data) is not here")
def test_real_gtsdb_gt_txt_gives_the_shipped_yolo_labels(tmp_path):
    res = gtsdb_to_yolo(REAL / "gt.txt", REAL / "images", tmp_path / "out", NAMES)
    assert (res.images, res.boxes) == (600, 852)
    for lp in sorted((REAL / "labels").glob("*.txt")):
        mine = np.array([[float(v) for v in ln.split()] for ln in (tmp_path / "out/labels" / lp.name).read_text()
                         .splitlines()]).reshape(-1, 5)
        theirs = np.array([[float(v) for v in ln.split()] for ln in lp.read_text().splitlines()]).reshape(-1, 5)
        np.testing.assert_allclose(mine, theirs, atol=2e-6, err_msg=lp.name)
