"""The driven-frame detector benchmark's own bookkeeping (``benchmarks.detector_drives``): seed
lists, road-sign passes and the label-found rule, against hand-worked cases."""

import argparse
from types import SimpleNamespace

import pytest

from benchmarks.detector_drives import _road_hits, parse_seeds, road_sign_passes


def test_parse_seeds_ranges_lists_and_order():
    assert parse_seeds("47-50") == [47, 48, 49, 50]
    assert parse_seeds("41,43, 45") == [41, 43, 45]
    assert parse_seeds("50,41-42") == [50, 41, 42]  # the given order decides the presets
    for bad in ("", "9-3", "a", "4-", "1.5"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_seeds(bad)


def test_road_sign_passes_split_on_gaps_of_more_than_three_labelled_frames():
    road = [False] * 20  # 20 labelled frames
    for k in (2, 3, 4, 7, 8, 13, 19):  # 4 -> 7: gap of 2 unlabelled, same pass; 8 -> 13: gap of 4, new pass
        road[k] = True
    assert road_sign_passes(road) == [[2, 3, 4, 7, 8], [13], [19]]
    assert road_sign_passes(road, gap=0) == [[2, 3, 4], [7, 8], [13], [19]]
    assert road_sign_passes([False] * 20) == []


def test_renders_are_reused_only_when_their_parameters_match(tmp_path):
    from benchmarks.detector_drives import RENDER_MARKER, render_drives

    (drive,) = render_drives(tmp_path, [3], 2.0)
    assert drive[:2] == (3, "street") and (drive[2] / "labels" / "data.yaml").is_file()
    stamp = (drive[2] / RENDER_MARKER).stat().st_mtime_ns
    assert render_drives(tmp_path, [3], 2.0) == [drive]  # reused, not rendered again
    assert (drive[2] / RENDER_MARKER).stat().st_mtime_ns == stamp
    with pytest.raises(SystemExit, match="holds another render"):
        render_drives(tmp_path, [3], 3.0)  # another duration in the same folder
    (tmp_path / "te_street_4").mkdir()
    with pytest.raises(SystemExit, match="holds another render"):
        render_drives(tmp_path, [4], 2.0)  # a folder that is not one of its renders


def test_a_road_sign_label_is_found_by_a_road_sign_box_at_the_threshold_and_iou_half():
    road, shop = 0, 1
    im = SimpleNamespace(  # two road-sign labels and one shop-sign label
        true_boxes=[[100, 100, 140, 120], [300, 100, 320, 112], [500, 50, 560, 80]], true_classes=[road, road, shop],
        pred_boxes=[[102, 101, 141, 121],   # road_sign on label 0 (IoU ~0.86), score above the threshold
                    [300, 100, 320, 112],   # road_sign on label 1, but under the threshold
                    [300, 100, 320, 112],   # shop_sign on label 1: the wrong class
                    [500, 50, 560, 80]],    # road_sign on the shop-sign label: no road-sign label there
        pred_classes=[road, road, shop, road], pred_scores=[0.9, 0.4, 0.9, 0.9])
    assert _road_hits(im, road, 0.5) == 1
    assert _road_hits(im, road, 0.3) == 2  # label 1 found once its box is over the threshold
    im.pred_boxes[0] = [120, 100, 160, 120]  # IoU 1/3 with label 0: not a match
    assert _road_hits(im, road, 0.5) == 0
    assert _road_hits(SimpleNamespace(true_boxes=[], true_classes=[], pred_boxes=[], pred_classes=[],
                                      pred_scores=[]), road, 0.5) == 0
