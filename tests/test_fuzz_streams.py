"""Whole streams fuzzed and replayed through the real processes over UDP (a few dozen in CI; the
long run is ``python -m benchmarks robustness --streams 1000``): no crash, no non-finite number in
anything they send."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sitl.fuzz import MODES, fuzz_once, mutate, non_finite_outputs, split_records

SIM_LOG = Path(__file__).parent / "data" / "sim_uav_12s.tlog"


@pytest.mark.parametrize("mode", MODES)
def test_mutations_change_the_stream_but_keep_it_mostly_framed(mode):
    data = SIM_LOG.read_bytes()
    out = mutate(data, np.random.default_rng(1), mode)
    assert out != data
    if mode in ("shuffle", "duplicate", "absurd"):
        assert len(split_records(out)) >= len(split_records(data)) * 0.5


@pytest.mark.parametrize("target", ["companion", "ground"])
@pytest.mark.parametrize("mode", MODES)
def test_fuzzed_streams_through_the_process(tmp_path, target, mode):
    for seed in range(2):
        res = fuzz_once(SIM_LOG, target, seed, mode, workdir=tmp_path)
        assert res.crashed is None, res.crashed
        assert res.non_finite == [], res.non_finite[:5]
        if res.replay_error is None:
            assert res.played > 0 and res.sent > 0


def test_the_checker_finds_a_nan(tmp_path):
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from sitl.telemetry import TlogWriter

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    with TlogWriter(tmp_path / "x.tlog") as w:
        w.write(1.0, mavlink.MAVLink_named_value_float_message(1000, b"SF_SIGH", float("nan")).pack(mav))
        w.write(1.1, mavlink.MAVLink_gimbal_manager_set_attitude_message(1, 1, 12, 0, [float("nan")] * 4, 0.1, 0.0,
                                                                          0.0).pack(mav))
    assert non_finite_outputs(tmp_path / "x.tlog") == ["NAMED_VALUE_FLOAT.value = nan"]
