"""The ground process on a tiled scene database (issue 26): in the closed loop on the simulated
clock (``sitl.ground_loop``), its tile window swaps tiles in the background as the rover drives,
and every camera frame is still processed (none missed, no error)."""

from __future__ import annotations

import csv

import pytest

from shared.scenedb.build import parse_manifest
from shared.scenedb.parallel import build_parallel
from shared.scenedb.tiles import Catalogue, TiledRecogniser
from sitl.ground_loop import start_ground_loop
from sitl.scenario import ScenarioConfig, generate_scenario

DURATION_S = 20.0
TILE_DEG = 0.0003  # ~33 m north-south: the 20 s drive crosses several tiles


@pytest.fixture(scope="module")
def tiled_scenario(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiles_scenario")
    generate_scenario(ScenarioConfig(out=out, seed=3, duration_s=DURATION_S, ground_fps=2.0, uav_fps=1.0,
                                     uav_width_px=160, uav_height_px=96, label_every=1000))
    photos = parse_manifest(out / "survey" / "manifest.csv", out / "survey")
    build_parallel(photos, out / "tiles", tiles=True, tile_deg=TILE_DEG, workers=0, progress=False)
    return out, out / "tiles"


def test_tile_swaps_while_the_ground_process_runs_miss_no_frame(tiled_scenario):
    root, tiles = tiled_scenario
    cat = Catalogue.load(tiles)
    assert len(cat.tiles) >= 3
    run = start_ground_loop(root, tiles, overrides=["scene.tile_window_m=90.0"], uav_fixes=True)
    try:
        rec = run.app.fixer.recogniser
        assert isinstance(rec, TiledRecogniser)
        run.run_until(DURATION_S)
        window = rec.window
        assert window.swaps >= 2, (window.swaps, window.tiles, window.last_error)
        assert window.last_error is None
        with open(root / "frames" / "ground" / "index.csv", newline="") as fh:
            n_frames = sum(1 for r in csv.DictReader(fh) if float(r["t_s"]) <= DURATION_S + 1e-9)
        counts = run.app.counts
        assert counts["frames"] == n_frames and counts["vision_errors"] == 0, dict(counts)
        assert sum(run.app.fixer.counts.values()) >= n_frames  # every frame went through the scene stages
        assert len(window.tiles) < len(cat.tiles)  # a window, not the whole database
    finally:
        run.close()
