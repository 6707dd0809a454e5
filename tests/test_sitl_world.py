"""The synthetic world: determinism, layout invariants, scenes and signs."""

from __future__ import annotations

import numpy as np
import pytest

from shared.geometry.geodesy import enu_from_geodetic
from sitl import textures
from sitl.world import PRESETS, generate_world, quad_normal


def test_same_seed_same_world_and_different_seed_different_world():
    a = generate_world(5, "street").dumps()
    b = generate_world(5, "street").dumps()
    c = generate_world(6, "street").dumps()
    assert a == b
    assert a != c


def test_unknown_preset_is_rejected_with_the_choices():
    with pytest.raises(ValueError, match="unknown preset 'foggy'.*street"):
        generate_world(0, "foggy")


@pytest.mark.parametrize("preset", PRESETS)
def test_scenes_have_one_to_five_features_in_priority_order(preset):
    w = generate_world(2, preset)
    assert len(w.scenes) == 9
    for sc in w.scenes:
        assert 1 <= len(sc["sign_ids"]) <= 5
        signs = [w.sign_by_id(s) for s in sc["sign_ids"]]
        assert [s["priority"] for s in signs] == list(range(1, len(signs) + 1))
        # unique shop signs first, then road signs, chain signs last
        rank = [2 if s["chain"] else (1 if s["kind"] == "road_sign" else 0) for s in signs]
        assert rank == sorted(rank)
    chain = [s for s in w.signs if s["chain"]]
    assert len(chain) >= 2, "the chain-store sign must repeat"
    unique_texts = [s["text"] for s in w.signs if not s["chain"]]
    assert len(set(unique_texts)) == len(unique_texts)


def test_chain_signs_share_one_texture_and_unique_signs_differ():
    w = generate_world(2, "street")
    chain = [s for s in w.signs if s["chain"]]
    t0 = textures.sign_texture(chain[0], chain[0]["texture_seed"])
    t1 = textures.sign_texture(chain[1], chain[1]["texture_seed"])
    assert np.array_equal(t0, t1)
    uniq = [s for s in w.signs if not s["chain"]][:2]
    ua = textures.sign_texture(uniq[0], uniq[0]["texture_seed"])
    ub = textures.sign_texture(uniq[1], uniq[1]["texture_seed"])
    assert ua.shape != ub.shape or not np.array_equal(ua, ub)


def test_signs_face_the_street_and_wgs84_corners_round_trip():
    w = generate_world(1, "street")
    d = w.to_json_dict()
    for s in d["signs"]:
        c = np.array(s["corners_enu_m"])
        n = quad_normal(c)
        assert np.allclose(n, s["normal_enu"], atol=1e-6)
        # width / height as specified
        assert np.linalg.norm(c[1] - c[0]) == pytest.approx(s["width_m"], abs=1e-3)
        assert np.linalg.norm(c[3] - c[0]) == pytest.approx(s["height_m"], abs=1e-3)
        lat, lon, alt = np.array(s["corners_wgs84"]).T
        back = enu_from_geodetic(lat, lon, alt, w.origin)
        assert np.allclose(back, c, atol=2e-3)
        # the sign's front faces away from the building it hangs on, towards a street
        centre = np.array(s["centre_enu_m"][:2])
        B = w.block_m
        dist_to_street = min(abs(centre[0] - round(centre[0] / B) * B), abs(centre[1] - round(centre[1] / B) * B))
        assert dist_to_street < w.street_half_width_m + w.sidewalk_m + 0.1


def test_tallest_building_is_reported_and_occluded_preset_places_blocking_trees():
    w = generate_world(3, "occluded")
    assert 8.0 <= w.tallest_building_m <= 30.0
    blocking = [t for t in w.trees if t["occludes"]]
    assert blocking, "the occluded preset must hide some signs behind trees"
    assert not [t for t in generate_world(3, "street").trees if t["occludes"]]
