"""Fuzzing the file inputs (hypothesis): a scene database with random bytes flipped, and TOML
configurations with random values. Either they work, or they fail with the module's own clear
error; never another exception, never a NaN position."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.config import CompanionConfig
from shared.process.config import ConfigError, load_config
from shared.scenedb.build import FeatureSpec, PhotoSpec, build_database
from shared.scenedb.errors import SceneDatabaseError
from shared.scenedb.recognise import Recogniser
from shared.scenedb.store import SceneDatabase
from sitl.synthetic_scenes import render_scene


@pytest.fixture(scope="module")
def db_bytes(tmp_path_factory):
    specs = []
    for i in range(3):
        s = render_scene(300 + i, n_signs=2)
        specs.append(PhotoSpec(s.image_bgr, f"scene-{i}", 43.0 + i * 1e-3, 11.0, 90.0,
                               (FeatureSpec(s.boxes_px[0], 43.0 + i * 1e-3, 11.0001), FeatureSpec(s.boxes_px[1])),
                               name=f"img{i}.png"))
    path = tmp_path_factory.mktemp("fuzzdb") / "db.sqlite"
    build_database(specs, path, progress=False)
    query = render_scene(301, n_signs=2).image_bgr
    return path.read_bytes(), query


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                 HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n_flips=st.integers(1, 64), region=st.sampled_from(["header", "any", "tail"]))
def test_flipped_database_bytes_fail_clearly_or_still_work(db_bytes, tmp_path, seed, n_flips, region):
    data, query = db_bytes
    buf = bytearray(data)
    rng = np.random.default_rng(seed)
    lo, hi = {"header": (0, 100), "any": (0, len(buf)), "tail": (len(buf) // 2, len(buf))}[region]
    for i in rng.integers(lo, hi, size=n_flips):
        buf[i] ^= 1 << int(rng.integers(0, 8))
    path = tmp_path / f"db_{seed}_{n_flips}.sqlite"
    path.write_bytes(bytes(buf))
    try:
        with SceneDatabase(path) as db:
            res = Recogniser(db).recognise(query)
    except SceneDatabaseError as exc:
        assert str(path) in str(exc) or "scene database" in str(exc)
        return
    finally:
        path.unlink()
    if res.fix:
        assert math.isfinite(res.lat_deg) and math.isfinite(res.lon_deg)
        assert -90 <= res.lat_deg <= 90 and -180 <= res.lon_deg <= 180
    else:
        assert res.reason


VALUES = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
                   st.text(max_size=12), st.booleans(), st.lists(st.integers(-5, 5), max_size=3))
KEYS = st.sampled_from(["autopilot.connection", "autopilot.source_system", "autopilot.heartbeat_timeout_s",
                        "gimbal.rate_hz", "gimbal.model", "camera.width_px", "camera.hfov_deg", "tracking.kp",
                        "output.mode", "partner.sysid", "nonexistent.key", "autopilot.bogus"])


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, list):
        return "[" + ", ".join(str(x) for x in v) + "]"
    return str(v)


@settings(max_examples=80, deadline=None)
@given(items=st.lists(st.tuples(KEYS, VALUES), min_size=1, max_size=4))
def test_random_config_values_load_or_fail_with_the_key_named(items):
    overrides = [f"{k}={_toml_value(v)}" for k, v in items]
    try:
        cfg = load_config(CompanionConfig, None, overrides)
    except ConfigError as exc:
        assert any(k.split(".")[0] in str(exc) or k.split(".")[-1] in str(exc) for k, _ in items), str(exc)
        return
    assert cfg.autopilot.connection
    assert math.isfinite(cfg.autopilot.heartbeat_timeout_s) and cfg.autopilot.heartbeat_timeout_s > 0


def test_damaged_metadata_json_is_a_clear_database_error(db_bytes, tmp_path):
    """Found by the fuzzer: a flipped byte inside the stored feature configuration (JSON)."""
    import sqlite3

    path = tmp_path / "meta.sqlite"
    path.write_bytes(db_bytes[0])
    con = sqlite3.connect(path)
    con.execute("UPDATE meta SET value = ? WHERE key = 'feature_config'", ('{"detect_max_side_px" 320}',))
    con.commit()
    con.close()
    with pytest.raises(SceneDatabaseError, match="metadata"):
        SceneDatabase(path)
