"""The driven-frame detector benchmark's own bookkeeping (``benchmarks.detector_drives``): seed
lists and road-sign passes, against hand-worked cases."""

import argparse

import pytest

from benchmarks.detector_drives import parse_seeds, road_sign_passes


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
