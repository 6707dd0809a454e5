"""YOLO datasets: data.yaml parsing and its errors, label/image errors naming file and line,
background images, augmentation keeping boxes on their objects, CenterNet targets."""

import cv2
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from shared.detector.data import (
    AugmentConfig,
    DatasetError,
    build_targets,
    check_images,
    label_path_for,
    list_images,
    load_data_yaml,
    load_split,
    parse_data_yaml,
    photometric,
    random_affine,
)
from shared.detector.labels import LabelFormatError
from sitl.synthetic_signs import write_dataset


def test_parse_yaml_forms():
    d = parse_data_yaml("# c\npath: ../ds  # root\ntrain: [a, 'b c']\nval: images/val\nnc: 2\n"
                        "names:\n  0: road_sign\n  1: 'shop sign'\n")
    assert d == {"path": "../ds", "train": ["a", "b c"], "val": "images/val", "nc": 2,
                 "names": {0: "road_sign", 1: "shop sign"}}
    assert parse_data_yaml("names: [x, y]\n")["names"] == ["x", "y"]
    assert parse_data_yaml("names: {0: x, 1: y}\n")["names"] == {0: "x", 1: "y"}
    assert parse_data_yaml("train:\n  - a\n  - b\n")["train"] == ["a", "b"]
    # block lists at the key's own indentation: what PyYAML's safe_dump writes
    assert parse_data_yaml("path: /\ntrain:\n- a\n- 'b c'\nval:\n- v\nnames:\n- x\n- y\n") == {
        "path": "/", "train": ["a", "b c"], "val": ["v"], "names": ["x", "y"]}
    # what the old hand-written subset refused: anchors, multi-line flow lists, block scalars
    assert parse_data_yaml("base: &b images\ntrain: *b\nnames: [\n  x,\n  y]\nnote: |\n  free text\n") == {
        "base": "images", "train": "images", "names": ["x", "y"], "note": "free text\n"}
    assert parse_data_yaml("") == {}
    with pytest.raises(DatasetError, match=r"data.yaml:1: expected 'key: value'"):
        parse_data_yaml("- a\n- b\n")
    with pytest.raises(DatasetError, match=r"data.yaml:2"):
        parse_data_yaml("val: images/val\n- a\n")
    with pytest.raises(DatasetError, match=r"data.yaml:2"):
        parse_data_yaml("names: [a]\nthis is not yaml\n")
    with pytest.raises(DatasetError, match="duplicate key"):
        parse_data_yaml("val: a\nval: b\n")


@pytest.fixture()
def ds(tmp_path):
    return write_dataset(tmp_path / "ds", n_train=6, n_val=3, size_wh=(96, 64), seed=3)


def test_load_dataset(ds):
    spec = load_data_yaml(ds)
    assert spec.names == ["road_sign", "shop_sign", "ground_vehicle"]
    train = load_split(spec, "train")
    assert len(train) == 6 and all(s.label_path.is_file() for s in train)
    assert label_path_for(train[0].image_path) == ds.parent / "labels" / "train" / "00000.txt"
    assert check_images(train) == (96, 64)
    with pytest.raises(DatasetError, match="no 'test' split"):
        list_images(spec, "test")


def test_missing_folder_named(ds):
    ds.write_text(ds.read_text().replace("images/val", "images/nowhere"))
    with pytest.raises(DatasetError, match=r"data.yaml: val: 'images/nowhere' -> .*nowhere does not exist"):
        load_data_yaml(ds)


def test_names_errors(tmp_path):
    p = tmp_path / "data.yaml"
    p.write_text("train: .\nval: .\n")
    with pytest.raises(DatasetError, match="no 'names'"):
        load_data_yaml(p)
    p.write_text("train: .\nval: .\nnc: 3\nnames: [a, b]\n")
    with pytest.raises(DatasetError, match="nc: 3 but 2 names"):
        load_data_yaml(p)
    p.write_text("train: .\nnames:\n  0: a\n  2: b\n")
    with pytest.raises(DatasetError, match="without gaps"):
        load_data_yaml(p)
    with pytest.raises(DatasetError, match="not found"):
        load_data_yaml(tmp_path / "absent.yaml")


def test_label_errors_name_file_and_line(ds):
    spec = load_data_yaml(ds)
    lab = ds.parent / "labels" / "train" / "00001.txt"
    lab.write_text("0 0.5 0.5 0.2 0.2\n1 1.3 0.5 0.2 0.2\n")
    with pytest.raises(LabelFormatError, match=r"00001.txt:2: cx, cy, w, h must lie in \[0, 1\]"):
        load_split(spec, "train")
    lab.write_text("7 0.5 0.5 0.2 0.2\n")
    with pytest.raises(LabelFormatError, match=r"00001.txt:1: unknown class id 7"):
        load_split(spec, "train")


def test_background_and_missing_labels(ds):
    spec = load_data_yaml(ds)
    (ds.parent / "labels" / "train" / "00002.txt").write_text("")  # empty: a background image
    (ds.parent / "labels" / "train" / "00003.txt").unlink()  # missing: background, logged
    s = {p.image_path.stem: p for p in load_split(spec, "train")}
    assert len(s["00002"].classes) == 0 and len(s["00003"].classes) == 0
    for f in (ds.parent / "labels" / "val").glob("*.txt"):
        f.unlink()
    with pytest.raises(DatasetError, match="val split: none of its 3 images has a label file"):
        load_split(spec, "val")  # a whole split is never silently empty


def test_corrupt_image_named(ds):
    spec = load_data_yaml(ds)
    bad = ds.parent / "images" / "train" / "00004.png"
    bad.write_bytes(b"\x89PNG not really")
    with pytest.raises(DatasetError, match=r"00004.png: cannot decode image"):
        check_images(load_split(spec, "train"))
    (ds.parent / "images" / "train" / "empty.png").write_bytes(b"")
    with pytest.raises(DatasetError, match=r"2 unreadable image\(s\)"):
        check_images(load_split(spec, "train"))


def test_empty_split_is_error(tmp_path):
    (tmp_path / "images" / "train").mkdir(parents=True)
    p = tmp_path / "data.yaml"
    p.write_text("train: images/train\nnames: [a]\n")
    with pytest.raises(DatasetError, match="train split has no images"):
        list_images(load_data_yaml(p), "train")


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000))
@example(seed=5061)  # found by hypothesis in make test: the edge sliver above
def test_affine_boxes_follow_objects(seed):
    """A white box on black, warped: the transformed label box still covers the white pixels."""
    rng = np.random.default_rng(seed)
    img = np.zeros((96, 128, 3), np.uint8)
    x1, y1 = int(rng.integers(10, 70)), int(rng.integers(10, 50))
    x2, y2 = x1 + int(rng.integers(12, 40)), y1 + int(rng.integers(12, 30))
    img[y1:y2, x1:x2] = 255
    cfg = AugmentConfig(min_visible=0.0)
    out, boxes, classes = random_affine(img, np.array([[x1, y1, x2, y2]], float), np.array([1]), rng, cfg,
                                        pad_value=0)
    ys, xs = np.nonzero(out[..., 0] > 128)
    if len(xs) < 4:  # pushed out of the frame: no box either, or only a sliver
        assert len(boxes) == 0 or (boxes[0, 2] - boxes[0, 0]) * (boxes[0, 3] - boxes[0, 1]) < 30
        return
    if min(xs.max() - xs.min(), ys.max() - ys.min()) + 1 <= 2:
        # a sliver at the edge, at most 2 pixels across (seed 5061: 2 columns x 42 rows): random_affine drops a
        # box clipped to under 2 px (its rule), which may still light 2 pixel columns; kept, it is that sliver
        assert len(boxes) == 0 or min(boxes[0, 2] - boxes[0, 0], boxes[0, 3] - boxes[0, 1]) < 3
        return
    assert len(boxes) == 1 and classes[0] == 1
    bx1, by1, bx2, by2 = boxes[0]
    assert abs(xs.min() - bx1) <= 1.5 and abs(xs.max() + 1 - bx2) <= 1.5
    assert abs(ys.min() - by1) <= 1.5 and abs(ys.max() + 1 - by2) <= 1.5


def test_photometric_dark_and_occlusion():
    rng = np.random.default_rng(0)
    img = np.full((64, 64, 3), 128, np.uint8)
    cfg = AugmentConfig(gain=(0.25, 0.3), bias=(-50, -40), occlusion_p=1.0, blur_p=0.0, noise_p=0.0, hsv_p=0.0,
                        gamma=(1.0, 1.0))
    out = photometric(img, rng, cfg, np.array([[10, 10, 50, 50]], float))
    assert out.dtype == np.uint8 and out.shape == img.shape
    assert np.median(out) < 40  # darkened


def test_targets_peak_and_regression():
    heat, reg, mask = build_targets(np.array([[40.0, 20.0, 72.0, 36.0]]), np.array([2]), 3, (16, 24), 4)
    cy, cx = np.unravel_index(np.argmax(heat[2]), heat[2].shape)
    assert heat[2, cy, cx] == 1.0 and (cx, cy) == (14, 7) and heat[:2].max() == 0
    assert mask.sum() == 1 and mask[7, 14] == 1
    np.testing.assert_allclose(reg[:, 7, 14], [np.log(8.0), np.log(4.0), 0.0, 0.0], atol=1e-6)
    assert heat[2, 7, 16] < 1.0 and heat[2, 7, 16] > 0.0  # the Gaussian spreads along the box
    assert cv2.countNonZero((heat[2] > 0.01).astype(np.uint8)) > 5
