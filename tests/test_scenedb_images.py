"""Bad and unusual images: empty, unreadable, 16-bit, grayscale, BGRA, float, huge."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from shared.scenedb.errors import ImageError
from shared.scenedb.features import FeatureConfig, extract, root_sift
from shared.scenedb.images import load_gray, to_gray_u8
from sitl.synthetic_scenes import render_scene


@pytest.fixture(scope="module")
def scene_bgr():
    return render_scene(5, n_signs=2).image_bgr


def test_empty_and_unreadable_files(tmp_path):
    empty = tmp_path / "empty.jpg"
    empty.write_bytes(b"")
    with pytest.raises(ImageError, match="empty file"):
        load_gray(empty)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 50)
    with pytest.raises(ImageError, match="not a readable image"):
        load_gray(junk)
    with pytest.raises(FileNotFoundError, match="image not found"):
        load_gray(tmp_path / "missing.png")


@pytest.mark.parametrize("shape", [(0, 0), (0, 10, 3), (10,)])
def test_empty_arrays(shape):
    with pytest.raises(ImageError):
        to_gray_u8(np.zeros(shape, np.uint8))


def test_unsupported_channels():
    with pytest.raises(ImageError, match="channel"):
        to_gray_u8(np.zeros((10, 10, 2), np.uint8))


def test_16bit_gray_bgra_float_agree(tmp_path, scene_bgr):
    gray = cv2.cvtColor(scene_bgr, cv2.COLOR_BGR2GRAY)
    ref = extract(gray)
    assert len(ref) > 100
    # 16-bit PNG using only 12 bits: stretched back to 8 bits.
    p16 = tmp_path / "deep.png"
    cv2.imwrite(str(p16), (gray.astype(np.uint16) * 16))
    g16 = load_gray(p16)
    assert g16.gray_u8.dtype == np.uint8 and g16.gray_u8.max() == 255
    variants = {
        "16bit": p16,
        "bgra": np.dstack([scene_bgr, np.full(gray.shape, 255, np.uint8)]),
        "float": scene_bgr.astype(np.float32) / 255.0,
        "gray3d": gray[:, :, None],
    }
    for name, v in variants.items():
        f = extract(v)
        assert abs(len(f) - len(ref)) < 0.2 * len(ref), name


def test_huge_image_is_downscaled(scene_bgr):
    big = cv2.resize(scene_bgr, (8000, 6000), interpolation=cv2.INTER_LINEAR)
    img = load_gray(big, max_side_px=2000)
    assert max(img.gray_u8.shape) == 2000 and img.original_width_px == 8000
    assert img.scale == pytest.approx(0.25, rel=1e-3)
    f = extract(big, FeatureConfig(max_keypoints=300))
    assert 0 < len(f) <= 300
    # Keypoints are reported in the original (8000 x 6000) pixel grid.
    assert f.xy_px[:, 0].max() > 4000 and f.xy_px[:, 0].max() < 8000


def test_keypoint_coordinates_survive_downscale(scene_bgr):
    # The same keypoints found at full and at reduced detection resolution coincide in
    # original pixels (within the keypoint localisation error).
    full = extract(scene_bgr, FeatureConfig(detect_max_side_px=None, max_keypoints=500))
    half = extract(scene_bgr, FeatureConfig(detect_max_side_px=320, max_keypoints=500))
    d = np.linalg.norm(half.xy_px[:, None, :] - full.xy_px[None, :, :], axis=2).min(axis=1)
    assert np.median(d) < 1.0


def test_blank_image_has_no_keypoints():
    f = extract(np.full((480, 640), 128, np.uint8))
    assert len(f) == 0 and f.sift_u8.shape == (0, 128)


def test_root_sift_unit_norm():
    d = np.random.default_rng(0).integers(0, 255, (50, 128)).astype(np.float32)
    r = root_sift(d)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1.0, atol=1e-5)
    with pytest.raises(ValueError):
        root_sift(np.zeros((3, 64)))


def test_limit_blas_threads():
    from shared.scenedb.threads import limit_blas_threads

    assert isinstance(limit_blas_threads(1), bool)
    with pytest.raises(ValueError):
        limit_blas_threads(0)
