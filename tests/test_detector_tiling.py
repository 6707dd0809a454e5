"""Tiled detection of frames larger than the network input (shared/detector/tiling.py) and the
real-photo split (shared/detector/realdata.py)."""

from pathlib import Path

import numpy as np
import pytest

from shared.detector.decode import Detections
from shared.detector.meta import ModelMeta
from shared.detector.tiling import TiledDetector, tile_origins

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real_signs"


def test_tile_origins_cover_with_overlap():
    for length, tile in ((1360, 640), (800, 480), (1280, 640), (720, 480), (640, 640), (500, 640)):
        xs = tile_origins(length, tile, 128)
        assert xs[0] == 0 and xs[-1] + tile >= length
        if len(xs) > 1:
            assert xs[-1] + tile == length
            assert min(a + tile - b for a, b in zip(xs, xs[1:], strict=False)) >= 128
    assert tile_origins(1360, 640, 128) == [0, 360, 720] and tile_origins(800, 480, 128) == [0, 320]


class _Fake:
    """Finds bright squares: one box per white blob, score 0.9; records the frames it saw."""

    backend = "fake"
    class_names = ("road_sign", "shop_sign", "ground_vehicle")
    input_size = (640, 480)
    meta = ModelMeta(class_names, (640, 480), min_side_per_640_px={"road_sign": 10.0})

    def __init__(self):
        self.seen = []

    def thresholds(self, conf=None):
        return np.full(3, 0.25 if conf is None else conf)

    def detect(self, img, conf=None, iou=0.5, max_det=100, min_size=True):
        import cv2

        self.seen.append(img.shape[:2])
        n, _lab, stats, _c = cv2.connectedComponentsWithStats((img[:, :, 0] > 200).astype(np.uint8))
        b = np.array([[x, y, x + w, y + h] for x, y, w, h, _a in stats[1:]], float).reshape(-1, 4)
        if min_size:  # as DetectorBase: the floor scaled to this frame's width
            b = b[np.minimum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]) >= 10.0 * img.shape[1] / 640]
        return Detections(b, np.full(len(b), 0.9), np.zeros(len(b), int), self.class_names,
                          (img.shape[1], img.shape[0]))


def test_tiled_detector_finds_each_sign_once_in_native_pixels():
    img = np.zeros((800, 1360, 3), np.uint8)
    signs = [(100, 100, 116, 116), (630, 300, 660, 330), (1300, 700, 1340, 740), (20, 20, 26, 26)]
    for x0, y0, x1, y1 in signs:
        img[y0:y1, x0:x1] = 255
    fake = _Fake()
    det = TiledDetector(fake)
    d = det.detect(img)
    assert len(fake.seen) == det.n_passes(1360, 800) == 7  # whole frame + 3 x 2 tiles
    got = sorted(map(tuple, d.boxes.astype(int).tolist()))
    # the 6 px square is under the 10 px floor in the tiles; the whole frame's boxes merge with the tiles'
    assert got == sorted(signs[:3]) and d.image_size == (1360, 800)


def test_small_frames_go_through_unchanged():
    fake = _Fake()
    TiledDetector(fake).detect(np.zeros((480, 640, 3), np.uint8))
    assert fake.seen == [(480, 640)]


@pytest.mark.skipif(not (REAL / "gtsdb" / "images").is_dir(), reason=f"{REAL} (shared data) is not here")
def test_real_split_is_fixed_and_disjoint():
    from shared.detector.realdata import split_files

    for which, n_train, n_val in (("gtsdb", 480, 120), ("signboards", 144, 35)):
        tr, va = split_files(REAL / which, which, "train"), split_files(REAL / which, which, "val")
        assert (len(tr), len(va)) == (n_train, n_val) and not {p.stem for p in tr} & {p.stem for p in va}
    assert split_files(REAL / "gtsdb", "gtsdb", "val")[0].stem == "00480"
