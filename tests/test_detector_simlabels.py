"""Detector training data from the simulator: the label rule of ``sitl.scenario.yolo_lines`` (signs
too small, seen edge-on or mostly hidden are not labelled) and the still views of
``sitl.simviews``."""

import numpy as np
import pytest

from shared.detector.labels import read_yolo_labels
from sitl.assets import SIGN_ID0, VEHICLE_ID0
from sitl.render import RenderResult
from sitl.scenario import yolo_lines
from sitl.simviews import write_views


class _Assets:
    id_info = {SIGN_ID0 + k: (kind, f"S{k:03d}") for k, kind in enumerate(["shop_sign", "road_sign"] * 4)}


def _frame(w, h):
    return np.full((h, w), -1, np.int32)


def _lines(ids, vehicle=False):
    h, w = ids.shape
    return yolo_lines(RenderResult(np.zeros((h, w, 3), np.uint8), np.zeros((h, w), np.float32), ids), _Assets(),
                      vehicle)


def test_label_rule_keeps_detectable_signs_only():
    ids = _frame(640, 480)
    ids[100:130, 50:150] = SIGN_ID0 + 0  # 100 x 30 px shop sign: labelled
    ids[200:212, 300:324] = SIGN_ID0 + 1  # 24 x 12 px road sign: labelled (12 px = the minimum side)
    ids[300:311, 300:340] = SIGN_ID0 + 3  # 40 x 11 px: too small
    for k in range(60):  # a thin diagonal sliver (a vertical sign seen from above): 60 x 30 box, 3 % filled
        ids[400 + k // 2, 400 + k] = SIGN_ID0 + 2
    ids[20:50, 500:600] = SIGN_ID0 + 4  # 100 x 30 box, 40 % visible: a tree hides its middle
    ids[20:50, 520:580] = 2000
    lines = _lines(ids)
    assert sorted(int(line.split()[0]) for line in lines) == [0, 1]
    got = {int(line.split()[0]): [float(v) for v in line.split()[1:]] for line in lines}
    np.testing.assert_allclose(got[1], [100 / 640, 115 / 480, 100 / 640, 30 / 480], atol=1e-6)  # shop_sign
    np.testing.assert_allclose(got[0], [312 / 640, 206 / 480, 24 / 640, 12 / 480], atol=1e-6)  # road_sign


def test_label_rule_scales_with_the_frame_width():
    ids = _frame(1280, 720)
    ids[100:120, 100:200] = SIGN_ID0 + 0  # 20 px high: under 24 px (12 px per 640 px) in a 1280-wide frame
    ids[300:330, 100:200] = SIGN_ID0 + 2  # 30 px high: labelled
    ids[500:560, 600:640] = VEHICLE_ID0  # the vehicle is labelled in UAV frames
    lines = _lines(ids, vehicle=True)
    assert sorted(int(line.split()[0]) for line in lines) == [1, 2]
    assert len(_lines(ids[:, :640].copy())) == 2  # the same signs in a 640-wide frame: both labelled


def test_simviews_writes_labelled_views_deterministically(tmp_path):
    a = write_views(tmp_path / "a", seed=1, preset="dark", other_fraction=0.5, max_scenes=1)
    b = write_views(tmp_path / "b", seed=1, preset="dark", other_fraction=0.5, max_scenes=1)
    assert a == b and a["views"] == 4 * 3 * 5 and a["images"] > 0
    files = sorted((tmp_path / "a" / "labels" / "train").glob("*.txt"))
    assert len(files) == a["images"]
    n = 0
    for f in files:
        assert (tmp_path / "b" / "labels" / "train" / f.name).read_text() == f.read_text()
        assert (tmp_path / "a" / "images" / "train" / f"{f.stem}.jpg").read_bytes() == \
            (tmp_path / "b" / "images" / "train" / f"{f.stem}.jpg").read_bytes()
        c, _, _ = read_yolo_labels(f, 3)
        assert len(c) and 2 not in c  # every kept view shows a sign; no vehicle in still views
        n += len(c)
    assert n == a["road_sign"] + a["shop_sign"]
    assert "train: images/train" in (tmp_path / "a" / "data.yaml").read_text()


def test_simviews_other_pans(tmp_path):
    c = write_views(tmp_path, seed=1, preset="street", other_fraction=1.0, max_scenes=1, pans_deg=(-50, 50))
    assert c["views"] == 4 * 3 * 2
    stems = [f.stem for f in (tmp_path / "images" / "train").glob("*.jpg")]
    assert stems and all(s.endswith(("_040", "_140")) for s in stems)  # pan + 90 in the name
    for bad in ((), (10.5,), (91,)):
        with pytest.raises(ValueError):
            write_views(tmp_path / "x", seed=1, pans_deg=bad, max_scenes=1)


def test_simviews_other_distances(tmp_path):
    c = write_views(tmp_path, seed=1, preset="street", other_fraction=1.0, max_scenes=1, pans_deg=(0,),
                    distances_m=(8, 44))
    assert c["views"] == 4 * 2
    stems = [f.stem for f in (tmp_path / "images" / "train").glob("*.jpg")]
    assert stems and all(s.rsplit("_", 2)[1] in ("8", "44") for s in stems)  # distance in the name
    for bad in ((), (10.5,), (0,)):
        with pytest.raises(ValueError):
            write_views(tmp_path / "x", seed=1, distances_m=bad, max_scenes=1)


@pytest.mark.parametrize("flag", ["--pans=-10,x", "--pans=100", "--distances=0", "--distances=5.5", "--distances=,"])
def test_simviews_cli_refuses_bad_pans_and_distances(tmp_path, flag, capsys):
    from sitl.simviews import main

    with pytest.raises(SystemExit) as exc:
        main(["--out", str(tmp_path / "v"), "--seed", "1", flag])
    assert exc.value.code == 2 and flag.split("=")[0] in capsys.readouterr().err
    assert not (tmp_path / "v").exists()  # refused before anything is written
