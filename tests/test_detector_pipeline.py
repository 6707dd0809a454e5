"""The detector end to end on a tiny synthetic dataset: training overfits it, checkpoints are
versioned, resume is exact, ONNX matches torch, one decoder serves our ONNX model and a
YOLOv8-layout ONNX graph, and the CLI (train / eval --json / export / predict + score)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from shared.detector.backends import OnnxDetector, YoloV8OnnxDetector, load_detector
from shared.detector.cli import main as detector_main
from shared.detector.data import load_data_yaml, load_split, read_image
from shared.detector.export import export_module, export_onnx
from shared.detector.meta import FORMAT_VERSION, CheckpointError
from shared.detector.model import load_checkpoint
from shared.detector.torch_backend import TorchDetector
from shared.detector.train import TrainConfig, last_path, train
from sitl.synthetic_signs import write_dataset

SIZE = (128, 96)


def _needs_onnx():
    pytest.importorskip("onnx", reason="ONNX export needs the 'onnx' package (a pyproject dependency)")


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """The CI box is small and shared: one torch thread is faster and deterministic."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """32 images; val is the train folder so the kept checkpoint is the most overfitted one."""
    root = tmp_path_factory.mktemp("tiny")
    yml = write_dataset(root, n_train=32, n_val=8, size_wh=SIZE, seed=11, max_objects=3, min_px=14)
    (root / "overfit.yaml").write_text(yml.read_text().replace("val: images/val", "val: images/train"))
    return root


@pytest.fixture(scope="module")
def trained(tiny):
    cfg = TrainConfig(data=str(tiny / "overfit.yaml"), out=str(tiny / "m.pt"), epochs=14, imgsz=SIZE, batch=4,
                      lr=6e-3, seed=0, augment=False, progress=False, warmup_epochs=0.5)
    return train(cfg)


@pytest.fixture(scope="module")
def onnx_path(trained, tiny):
    _needs_onnx()
    path, meta, diff = export_onnx(trained.out, tiny / "m.onnx")
    assert diff < 1e-4, diff
    return path


def test_training_learns_and_overfits(trained, tiny):
    losses = [h["loss"] for h in trained.history]
    assert losses[-1] < 0.35 * losses[0], losses
    m = trained.best_metrics
    assert m["map50"] >= 0.8 and m["f1"] >= 0.7, m
    assert 2e5 < trained.params < 2e6
    model, meta, extra = load_checkpoint(trained.out)
    assert meta.class_names == ("road_sign", "shop_sign", "ground_vehicle") and meta.input_size == SIZE
    assert meta.format_version == FORMAT_VERSION and extra["epoch"] == trained.best_epoch
    assert last_path(trained.out).is_file()


def test_checkpoint_refusals(trained, tmp_path):
    ck = torch.load(trained.out, weights_only=True)
    ck["format_version"] = FORMAT_VERSION + 1
    torch.save(ck, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match=r"future.pt: checkpoint format version 2, this scenefix reads version 1"):
        load_checkpoint(tmp_path / "future.pt")
    torch.save({"model": "yolo"}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="foreign.pt: not a scenefix-detector model"):
        load_checkpoint(tmp_path / "foreign.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt: not a scenefix-detector checkpoint"):
        load_detector(tmp_path / "junk.pt")
    assert detector_main(["eval", "--model", str(tmp_path / "future.pt"), "--data", "x.yaml"]) == 2


def test_resume_is_exact(tiny, tmp_path):
    """Deterministic: an interrupted run resumed equals an uninterrupted one, bit for bit."""
    kw = dict(data=str(tiny / "data.yaml"), epochs=3, imgsz=(64, 64), batch=8, seed=5, progress=False)
    train(TrainConfig(out=str(tmp_path / "a.pt"), **kw))
    train(TrainConfig(out=str(tmp_path / "b.pt"), stop_after_epoch=1, **kw))
    train(TrainConfig(out=str(tmp_path / "b.pt"), **kw), resume=True)
    a = torch.load(last_path(tmp_path / "a.pt"), weights_only=True)
    b = torch.load(last_path(tmp_path / "b.pt"), weights_only=True)
    assert a["extra"]["epoch"] == b["extra"]["epoch"] == 2
    for k, v in a["state_dict"].items():
        assert torch.equal(v, b["state_dict"][k]), k
    with pytest.raises(CheckpointError, match="nothing to resume"):
        train(TrainConfig(out=str(tmp_path / "c.pt"), **kw), resume=True)


def test_onnx_backend_matches_torch(trained, onnx_path, tiny):
    torch_det = TorchDetector.from_checkpoint(trained.out)
    ort_det = load_detector(onnx_path)
    assert isinstance(ort_det, OnnxDetector) and ort_det.class_names == torch_det.class_names
    for s in load_split(load_data_yaml(tiny / "data.yaml"), "val")[:4]:
        img = read_image(s.image_path)
        rt, _ = torch_det.raw(img)
        ro, _ = ort_det.raw(img)
        np.testing.assert_allclose(ro, rt, atol=2e-4)
        dt, do = torch_det.detect(img, conf=0.2), ort_det.detect(img, conf=0.2)
        assert dt.classes.tolist() == do.classes.tolist()
        np.testing.assert_allclose(do.boxes, dt.boxes, atol=0.05)


class FakeYoloV8(torch.nn.Module):
    """Our network re-laid out as a YOLOv8 export: (1, 4 + nc, N) with cx, cy, w, h in input
    pixels and per-class scores (heatmap peaks; zero elsewhere)."""

    def __init__(self, net, nc, stride):
        super().__init__()
        self.net, self.nc, self.stride = net, nc, stride

    def forward(self, x):
        out = self.net(x)
        heat = out[:, :self.nc]
        peaks = heat * (heat == torch.nn.functional.max_pool2d(heat, 3, 1, 1)).float()
        _, _, h, w = heat.shape
        ys = torch.arange(h, dtype=torch.float32).view(1, h, 1).expand(1, h, w)
        xs = torch.arange(w, dtype=torch.float32).view(1, 1, w).expand(1, h, w)
        s = self.stride
        lw = out[:, self.nc].clamp(-10, 10)
        lh = out[:, self.nc + 1].clamp(-10, 10)
        cx = (xs + out[:, self.nc + 2]) * s
        cy = (ys + out[:, self.nc + 3]) * s
        box = torch.stack([cx, cy, torch.exp(lw) * s, torch.exp(lh) * s], dim=1)
        return torch.cat([box, peaks], dim=1).flatten(2)


def test_yolov8_layout_graph_decodes_like_ours(trained, onnx_path, tiny):
    _needs_onnx()
    model, meta, _ = load_checkpoint(trained.out)
    w, h = meta.input_size
    names = "{0: 'road_sign', 1: 'shop_sign', 2: 'ground_vehicle'}"  # as Ultralytics writes it
    yp = export_module(FakeYoloV8(model, meta.num_classes, meta.stride), torch.zeros(1, 3, h, w),
                       tiny / "fake_yolov8.onnx", {"names": names, "imgsz": f"[{h}, {w}]"}, output_name="output0")
    y = load_detector(yp)
    assert isinstance(y, YoloV8OnnxDetector) and y.class_names == meta.class_names and y.input_size == (w, h)
    y.multi_label = True  # CenterNet peaks are per class, as our decoder takes them
    ours = load_detector(onnx_path)
    n_total = 0
    for s in load_split(load_data_yaml(tiny / "data.yaml"), "val"):
        img = read_image(s.image_path)
        a, b = ours.detect(img, conf=0.05), y.detect(img, conf=0.05)
        assert len(a) == len(b)
        oa, ob = np.lexsort((-a.scores, a.classes)), np.lexsort((-b.scores, b.classes))
        assert a.classes[oa].tolist() == b.classes[ob].tolist()
        np.testing.assert_allclose(a.boxes[oa], b.boxes[ob], atol=0.05)
        np.testing.assert_allclose(a.scores[oa], b.scores[ob], atol=1e-4)
        n_total += len(a)
    assert n_total > 0


def test_cli_eval_json_plots_and_predict_score(onnx_path, trained, tiny, tmp_path, capsys):
    yml = str(tiny / "overfit.yaml")
    assert detector_main(["eval", "--model", str(onnx_path), "--data", yml, "--json", "--plots",
                          str(tmp_path / "plots")]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert set(rep) == {"precision", "recall", "f1", "map50", "map50_95", "per_class"}
    assert set(rep["per_class"]) == {"road_sign", "shop_sign", "ground_vehicle"}
    assert rep["map50"] >= 0.8
    assert rep["map50"] == pytest.approx(trained.best_metrics["map50"], abs=0.02)  # onnx == torch
    for png in ("f1_confidence.png", "pr_curve.png"):
        data = (tmp_path / "plots" / png).read_bytes()
        assert data[:4] == b"\x89PNG" and len(data) > 5000
    # predict -> YOLO prediction files -> score gives the same mAP as eval
    pred = tmp_path / "pred"
    assert detector_main(["predict", "--model", str(onnx_path), "--source", str(tiny / "images" / "train"),
                          "--out", str(pred), "--conf", "0.001"]) == 0
    assert detector_main(["score", "--pred", str(pred), "--truth", str(tiny / "labels" / "train"), "--json"]) == 0
    rep2 = json.loads(capsys.readouterr().out)
    assert rep2["map50"] == pytest.approx(rep["map50"], abs=0.01)


def test_cli_train_and_export(tiny, tmp_path, capsys):
    _needs_onnx()
    out = tmp_path / "cli.pt"
    assert detector_main(["train", "--data", str(tiny / "data.yaml"), "--out", str(out), "--epochs", "1",
                          "--imgsz", "64,64", "--seed", "1", "--no-progress", "--threads", "1",
                          "--min-visible", "0.2"]) == 0
    assert "best epoch 1" in capsys.readouterr().out
    from shared.detector.model import read_checkpoint

    assert read_checkpoint(out)["extra"]["config"]["aug"]["min_visible"] == 0.2  # the recipe is in the model
    assert detector_main(["export", "--model", str(out), "--out", str(tmp_path / "cli.onnx")]) == 0
    assert "max |onnxruntime - torch|" in capsys.readouterr().out
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"path: {tiny}\ntrain: images/train\nval: images/missing\nnames: [a, b, c]\n")
    assert detector_main(["train", "--data", str(bad), "--out", str(tmp_path / "x.pt")]) == 2
    assert "val: 'images/missing'" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()
    assert detector_main(["train", "--data", str(tiny / "data.yaml"), "--out", str(tmp_path / "x.pt"),
                          "--min-visible", "1.5"]) == 2
    assert "--min-visible must be in [0, 1)" in capsys.readouterr().err


def test_crop_keeps_a_cut_box_down_to_min_visible():
    from shared.detector.train import _crop

    img = np.zeros((100, 200, 3), np.uint8)
    boxes = np.array([[150.0, 10.0, 190.0, 30.0]])  # 40 x 20 px; the 100 x 100 crops cut it at x0 + 100

    def visible_fractions(min_visible):
        rng = np.random.default_rng(0)  # the same 300 crops for every setting
        out = []
        for _ in range(300):
            crop, b, _ = _crop(img, boxes, np.array([1]), (100, 100), rng, min_visible)
            assert crop.shape == (100, 100, 3)
            out.append((b[0, 2] - b[0, 0]) * (b[0, 3] - b[0, 1]) / 800.0 if len(b) else 0.0)
        return np.array(out)

    default, keep_all = visible_fractions(0.35), visible_fractions(0.0)
    cut = (keep_all > 0) & (keep_all < 0.35)  # crops that leave 2 px to 35 % of the box
    assert cut.sum() >= 5  # measured: 9 of the 300
    assert np.all(default[cut] == 0.0)  # dropped by the default rule: taught as background
    assert np.all(default[~cut] == keep_all[~cut])  # every other crop the same



def test_onnx_inference_does_not_import_torch(onnx_path, tiny):
    img = next((tiny / "images" / "val").glob("*.png"))
    code = ("import sys, cv2\nfrom shared.detector.backends import load_detector\n"
            f"d = load_detector({str(onnx_path)!r})\nr = d.detect(cv2.imread({str(img)!r}))\n"
            "import shared.detector.cli, shared.detector.evaluation, shared.detector.plots\n"
            "assert 'torch' not in sys.modules, 'torch imported'\nprint(len(r))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).parents[1])
    assert res.returncode == 0, res.stderr


def test_repeat_factor_sampling():
    from shared.detector.data import Sample
    from shared.detector.train import epoch_order, repeat_factors

    def s(classes):
        return Sample(Path("x.png"), Path("x.txt"), np.array(classes, dtype=int), np.zeros((len(classes), 4)))

    samples = [s([1])] * 8 + [s([0, 1])] + [s([])]  # class 0 in 10 % of the images
    r = repeat_factors(samples, 3, 0.4)
    assert r[:8] == pytest.approx([1.0] * 8) and r[8] == pytest.approx(2.0) and r[9] == 1.0
    r[8] = 2.0
    order = epoch_order(np.random.default_rng(0), r)
    assert sorted(order.tolist()) == list(range(8)) + [8, 8, 9]
    assert repeat_factors(samples, 3, 0.0).tolist() == [1.0] * 10


def test_min_side_after_augment_drops_only_the_signs_made_too_small():
    import dataclasses

    from shared.detector.model import default_meta
    from shared.detector.train import _apply_min_side

    meta = dataclasses.replace(default_meta(["road_sign", "shop_sign", "ground_vehicle"], (640, 480)),
                               min_side_per_640_px={"road_sign": 12.0, "shop_sign": 12.0})
    boxes = np.array([[0, 0, 11.9, 30], [0, 0, 12, 12], [5, 5, 10, 10], [0, 0, 40, 20]], float)
    b, c = _apply_min_side(boxes, np.array([0, 1, 2, 1]), meta)
    assert c.tolist() == [1, 2, 1] and b[0].tolist() == [0, 0, 12, 12]  # ground_vehicle has no minimum
    small = dataclasses.replace(meta, input_size=(320, 240))  # the rule is per 640 px of input width
    assert _apply_min_side(np.array([[0, 0, 6, 6]], float), np.array([0]), small)[1].tolist() == [0]
    assert TrainConfig(data="x", out="y").min_side_after_augment is False  # the older recipes' behaviour


def test_calibrated_thresholds_and_min_side_are_carried_and_used(trained, onnx_path, tiny, tmp_path, capsys):
    import dataclasses

    from shared.detector.evaluation import best_f1_thresholds, evaluate_at, predict_samples
    from shared.detector.model import save_checkpoint

    model, meta, extra = load_checkpoint(trained.out)
    assert set(meta.conf_thresholds) == set(meta.class_names)  # train calibrated every class on val
    assert all(0.05 <= c <= 1.0 for c in meta.conf_thresholds.values())
    ort_det = load_detector(onnx_path)
    assert ort_det.meta.conf_thresholds == meta.conf_thresholds  # export carries them
    assert ort_det.thresholds().tolist() == [meta.conf_thresholds[n] for n in meta.class_names]
    assert ort_det.thresholds(0.3).tolist() == [0.3] * 3
    samples = load_split(load_data_yaml(tiny / "overfit.yaml"), "val")
    img = read_image(samples[0].image_path)
    d = ort_det.detect(img)  # default: the model's own thresholds
    thr = ort_det.thresholds()
    assert all(s >= thr[c] for s, c in zip(d.scores, d.classes, strict=True))
    # the thresholds are the F1 peaks on val, and F1 there is what evaluate_at reports
    images = predict_samples(TorchDetector(model, meta), samples)
    cal = best_f1_thresholds(images, meta.class_names)
    assert {k: c for k, (c, _f) in cal.items()} == meta.conf_thresholds
    rep = evaluate_at(images, meta.class_names, [meta.conf_thresholds[n] for n in meta.class_names])
    for n, (c, f1) in cal.items():
        assert rep.per_class[n]["f1"] == pytest.approx(f1, abs=1e-9) and rep.per_class[n]["conf"] == c
    # a minimum side (px per 640 px of frame width) drops smaller boxes of that class only; the cut and
    # the boxes it is checked on come from the same backend (torch and onnxruntime boxes differ in
    # the last float32 digits, and a box at the cut would land on either side)
    all_d = TorchDetector(model, meta).detect(img, conf=0.05, min_size=False)
    side = np.minimum(all_d.boxes[:, 2] - all_d.boxes[:, 0], all_d.boxes[:, 3] - all_d.boxes[:, 1])
    shop = list(meta.class_names).index("shop_sign")
    cut = float(np.median(side)) * 640.0 / img.shape[1]
    strict = dataclasses.replace(meta, min_side_per_640_px={"shop_sign": cut})
    save_checkpoint(tmp_path / "strict.pt", model, strict, extra)
    sd = TorchDetector.from_checkpoint(tmp_path / "strict.pt")
    got = sd.detect(img, conf=0.05)
    gside = np.minimum(got.boxes[:, 2] - got.boxes[:, 0], got.boxes[:, 3] - got.boxes[:, 1])
    cut_px = cut * img.shape[1] / 640.0
    # the cut applies to the model's boxes before they are clipped to the frame: a smaller kept box
    # must be one the frame's border clipped
    h, w = img.shape[:2]
    b = got.boxes
    at_border = (b[:, 0] <= 1) | (b[:, 1] <= 1) | (b[:, 2] >= w - 1) | (b[:, 3] >= h - 1)
    small = (gside < cut_px * (1 - 1e-4)) & (got.classes == shop)
    assert not (small & ~at_border).any(), gside[small]
    assert (got.classes != shop).sum() == (all_d.classes != shop).sum()  # other classes untouched
    if (side[all_d.classes == shop] < cut_px * 0.99).any():
        assert (got.classes == shop).sum() < (all_d.classes == shop).sum()
    assert len(sd.detect(img, conf=0.05, min_size=False)) == len(all_d)
    # the CLI: calibrate rewrites the thresholds; eval reports P/R/F1 at them
    assert detector_main(["calibrate", "--model", str(trained.out), "--data", str(tiny / "overfit.yaml"),
                          "--out", str(tmp_path / "cal.pt")]) == 0
    assert "confidence thresholds from the F1 peak" in capsys.readouterr().out
    assert load_checkpoint(tmp_path / "cal.pt")[1].conf_thresholds == meta.conf_thresholds
    assert detector_main(["eval", "--model", str(tmp_path / "cal.pt"), "--data", str(tiny / "overfit.yaml"),
                          "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert {n: ev["per_class"][n]["conf"] for n in meta.class_names} == meta.conf_thresholds
    # --classes: only those thresholds are chosen, the others kept (and --tile on frames the input's size)
    import dataclasses

    from shared.detector.model import save_checkpoint

    model, _m, extra = load_checkpoint(tmp_path / "cal.pt")
    odd = {n: 0.9 for n in meta.class_names}
    save_checkpoint(tmp_path / "odd.pt", model, dataclasses.replace(meta, conf_thresholds=odd), extra)
    one = meta.class_names[0]
    assert detector_main(["calibrate", "--model", str(tmp_path / "odd.pt"), "--data", str(tiny / "overfit.yaml"),
                          "--classes", one, "--tile"]) == 0
    capsys.readouterr()
    assert load_checkpoint(tmp_path / "odd.pt")[1].conf_thresholds == {**odd, one: meta.conf_thresholds[one]}


def test_metadata_without_thresholds_reads_and_bad_values_are_refused():
    from shared.detector.meta import DEFAULT_CONF, ModelMeta
    from shared.detector.model import default_meta

    d = default_meta(("a", "b"), (64, 64)).to_dict()
    del d["conf_thresholds"], d["min_side_per_640_px"]  # an earlier version-1 file
    m = ModelMeta.from_dict(d)
    assert m.conf_for("a") == DEFAULT_CONF and m.min_side_px("a", 1280) == 0.0
    m = ModelMeta.from_dict({**d, "conf_thresholds": {"a": 0.4}, "min_side_per_640_px": {"b": 12}})
    assert m.conf_for("a") == 0.4 and m.conf_for("b") == DEFAULT_CONF and m.min_side_px("b", 1280) == 24.0
    assert ModelMeta.from_json(m.to_json()) == m
    with pytest.raises(CheckpointError, match="conf_thresholds"):
        ModelMeta.from_dict({**d, "conf_thresholds": {"zebra": 0.4}}, "x.pt")
    with pytest.raises(CheckpointError, match="min_side_per_640_px"):
        ModelMeta.from_dict({**d, "min_side_per_640_px": {"a": "big"}}, "x.pt")
