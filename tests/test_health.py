"""Health reporting: status line content, NAMED_VALUE_FLOAT / STATUSTEXT through real pymavlink."""

from __future__ import annotations

import math
import os

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from shared.geometry.accuracy import horizontal_accuracy_m  # noqa: E402
from shared.process.health import HealthReporter, HealthSnapshot, named_value_floats, status_line, statustext  # noqa: E402


def snap(t, source="own_fix", sigma=0.8, reason=""):
    return HealthSnapshot("ground", t, source, sigma, 0.3, 0.1, None, dropped=2, counters={"fixes": 5},
                          reason=reason)


def _wire(name, fields):
    mav = mavlink.MAVLink(None, srcSystem=2, srcComponent=191)
    buf = getattr(mavlink, f"MAVLink_{name}_message")(**fields).pack(mav)
    return mavlink.MAVLink(None).parse_buffer(buf)[0]


def test_status_line_names_source_accuracy_ages_and_reason():
    line = status_line(snap(1.0, "coasting", None, reason="no scene match: below threshold"))
    assert line == ("ground src=coasting sig=- meas=0.3s ap=0.1s partner=- drop=2 fixes=5 "
                    "(no scene match: below threshold)")


def test_named_values_are_finite_and_fit_mavlink():
    fields = named_value_floats(snap(1.0, sigma=float("nan")), 61_000)
    names = [f["name"] for f in fields]
    assert names == [b"SF_SRC", b"SF_SIGH", b"SF_AGE", b"SF_APAGE", b"SF_PTAGE", b"SF_DROP"]
    for f in fields:
        m = _wire("named_value_float", f)
        assert m.name == f["name"].decode() and math.isfinite(m.value)
    assert dict(zip(names, [f["value"] for f in fields], strict=True))[b"SF_SIGH"] == -1.0  # NaN never sent
    long = statustext("x" * 80, "warning")
    assert _wire("statustext", long).text == "x" * 50


def test_reporter_rate_and_source_change_texts():
    rep = HealthReporter(period_s=1.0, min_text_interval_s=2.0)
    lines, texts = 0, []
    for k in range(100):  # 10 s at 10 Hz; source flips at 3.0 s and 3.5 s and 8 s
        t = k * 0.1
        src = "own_fix" if t < 3.0 or 3.5 <= t < 8.0 else "coasting"
        line, nvf, text = rep.update(snap(t, src), int(t * 1000))
        lines += line is not None
        assert (line is None) == (nvf == [])
        if text:
            texts.append((round(t, 1), _wire("statustext", text).text))
    assert lines == 10
    assert texts == [(3.0, "scenefix ground: own_fix->coasting"), (5.0, "scenefix ground: coasting->own_fix"),
                     (8.0, "scenefix ground: own_fix->coasting")]
    with pytest.raises(ValueError, match="source"):
        HealthSnapshot("ground", 0.0, "gps", None, None, None, None)


def test_companion_reports_health_to_the_autopilot():
    """Closed loop: the fake autopilot receives SF_* NAMED_VALUE_FLOATs at 1 Hz and a STATUSTEXT when
    the UAV loses its GPS and the ground unit starts positioning it."""
    from sitl.assets import WorldAssets
    from sitl.closed_loop import start_closed_loop
    from sitl.trajectory import simulate_truth
    from sitl.world import generate_world

    world = generate_world(0, "street")
    truth = simulate_truth(world, 20.0, 50.0, 0)
    run = start_closed_loop(world, truth, WorldAssets(world), gps_denied_windows_s=[(4.0, 20.0)], fps=5.0)
    run.ap.received.setdefault("NAMED_VALUE_FLOAT", [])
    run.ap.received.setdefault("STATUSTEXT", [])
    try:
        run.run_until(9.0)
    finally:
        run.close()
    nvf = run.ap.received["NAMED_VALUE_FLOAT"]
    src = [m for m in nvf if m["name"] == "SF_SRC"]
    assert 7 <= len(src) <= 10  # 1 Hz over 9 s
    assert src[0]["value"] == 1.0 and src[-1]["value"] == 2.0  # own GPS, then positioned by the ground
    assert all(math.isfinite(m["value"]) for m in nvf)
    texts = [m["text"] for m in run.ap.received["STATUSTEXT"]]
    assert any("own_fix->other_vehicle" in t for t in texts), texts


def test_uav_never_claims_better_than_the_ground_it_is_positioned_from():
    """The ground unit's error is common to every look: with a FOLLOW_TARGET of 8 m sigma, the UAV's
    GPS_INPUT reports at least that and never a healthy 3D fix (repeated looks do not average it away)."""
    from sitl.assets import WorldAssets
    from sitl.closed_loop import start_closed_loop
    from sitl.trajectory import simulate_truth
    from sitl.world import generate_world

    world = generate_world(0, "street")
    truth = simulate_truth(world, 20.0, 50.0, 0)
    run = start_closed_loop(world, truth, WorldAssets(world), gps_denied_windows_s=[(2.0, 20.0)], fps=5.0,
                            ground_sigma_m=8.0)
    try:
        run.run_until(10.0)
    finally:
        run.close()
    msgs = run.ap.received["GPS_INPUT"]
    assert len(msgs) > 20
    assert all(m["horiz_accuracy"] >= 8.0 * math.sqrt(2) - 1e-3 for m in msgs)
    assert not any(m["fix_type"] >= 3 for m in msgs)
    # and the status line says the accuracy the autopilot is told, not the UAV EKF's own (it said 1.5-1.9 m
    # in a pair run on the firmware while GPS_INPUT claimed 6.8-8.0 m)
    snap = run.app.health_snapshot(run.clock.monotonic_s())
    assert snap.sigma_h_m == pytest.approx(msgs[-1]["horiz_accuracy"], rel=0.05)
    assert snap.sigma_h_m > horizontal_accuracy_m(run.app.solver.ekf.cov_position_ne_m2) + 5.0


def test_one_fix_health_policy_for_both_processes():
    """Issue #20: the companion's rule was literals (1 s, 5 m: HDOP 5 against EKF3's 2.5 gate);
    both processes now take :class:`shared.process.health.FixHealthPolicy` from their config."""
    import math

    import pytest

    from companion.config import OutputConfig
    from ground.config import EkfConfig
    from shared.mavlink.autopilot_feed import FixHealth
    from shared.process.health import FixHealthPolicy

    p = FixHealthPolicy(2.5, 10.0, 1.0, 2.0)
    assert p.classify(2.5, 1.0) is FixHealth.HEALTHY
    assert p.classify(2.6, 0.1) is FixHealth.DEGRADED  # beyond EKF3's HDOP gate: not a 3-D fix
    assert p.classify(0.5, 1.5) is FixHealth.DEGRADED
    assert p.classify(0.5, 0.1, trusted=False) is FixHealth.DEGRADED
    assert p.classify(0.5, 2.1) is FixHealth.LOST
    assert p.classify(10.1, 0.1) is FixHealth.LOST
    assert p.classify(math.nan, 0.1) is FixHealth.LOST
    assert p.classify(0.5, math.inf) is FixHealth.LOST
    # the companion's 3-D fix now within the same 2.5 m as the ground's (it was 5 m)
    assert OutputConfig().health_policy.healthy_max_hacc_m == EkfConfig().health_policy.healthy_max_hacc_m == 2.5
    assert OutputConfig().health_policy.classify(4.0, 0.1) is FixHealth.DEGRADED
    for bad in ({"healthy_max_hacc_m": 6.0}, {"lost_max_hacc_m": 2.0}, {"healthy_max_fix_age_s": 0.0},
                {"healthy_max_fix_age_s": 3.0, "lost_max_fix_age_s": 2.0}, {"lost_max_hacc_m": math.nan}):
        with pytest.raises(ValueError):
            FixHealthPolicy(**bad)
    with pytest.raises(ValueError, match="healthy_max_hacc_m"):
        OutputConfig(healthy_max_hacc_m=5.5)
