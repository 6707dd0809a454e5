"""End to end: ``scenefix-sitl demo`` on a short scenario — both real processes, both fake
autopilots, MAVLink over real UDP — then ``scenefix-sitl evaluate`` on the run folder it wrote.

The scenario is short (CI time), so the thresholds are the demo's own (`DEFAULT_THRESHOLDS`), and
the numbers quoted in the README come from the full 120 s run.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path

import pytest

from sitl.cli import main as sitl_main
from sitl.evaluate import VEHICLES, evaluate_run


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "run"
    stdout, stderr = io.StringIO(), io.StringIO()  # not a terminal: progress comes as lines, as in a log
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        rc = sitl_main(["demo", "--out", str(out), "--duration-s", "24", "--seed", "0"])
    (out.parent / "stdout.txt").write_text(stdout.getvalue())
    (out.parent / "stderr.txt").write_text(stderr.getvalue())
    assert rc in (0, 1)  # 1 = a threshold broken: the assertions below say which
    return out


def test_demo_writes_the_run_folder_and_report(demo_dir):
    for name in ("run.json", "ground_autopilot.tlog", "uav_autopilot.tlog", "timeline.csv", "report.html",
                 "map.png", "errors.png", "sources.png", "gimbal.png"):
        assert (demo_dir / name).is_file(), name
    html = (demo_dir / "report.html").read_text()
    assert "ground" in html and "uav" in html and "errors.png" in html


def test_demo_says_its_cost_and_its_progress_in_a_log(demo_dir):
    """Issue #24: in a log (no terminal) the demo said nothing during the render and the loop."""
    said = (demo_dir.parent / "stdout.txt").read_text()
    progress = (demo_dir.parent / "stderr.txt").read_text().splitlines()
    assert re.search(r"cost: about \d+ s on 2 quiet cores .*up to \d+x that on a busy machine", said), said
    loop_wall_s = float(re.search(r"closed loop (\d+) s, total", said).group(1))
    assert "scenario render: ground frames: 121 / 121 frames (100 %), done in" in " ".join(progress)
    loop = [line for line in progress if line.startswith("closed loop: ")]
    assert loop[-1].startswith("closed loop: 24 / 24 sim s (100 %), done in")
    assert all(re.fullmatch(r"closed loop: \d+ / 24 sim s \(\d+ %\), .* so far, ETA .*", line) for line in loop[:-1])
    assert len(loop) <= loop_wall_s / 10 + 2  # a line per 10 s at most: no flood


def test_demo_accuracy_and_conformance(demo_dir):
    res = evaluate_run(demo_dir)
    assert res["conformance"] == {"ground": True, "uav": True}, res["violations"]
    assert res["ground"]["median_error_m"] <= 1.0, res["ground"]
    assert res["ground"]["p95_error_m"] <= 3.0, res["ground"]
    assert res["uav"]["median_error_m"] <= 2.0, res["uav"]
    # a 3D fix only once a start is confirmed by an independent photo or the UAV (a clean clone measured 0.65)
    assert res["ground"]["fix_share"] >= 0.5
    assert res["thresholds_broken"] == []
    # honest (issue #20): what each autopilot is told about the accuracy holds against the truth
    # (before: ground median error / horiz_accuracy 1.52 with 34.7 % beyond 2x, UAV 1.60 / 11 % on
    # the 120 s run; a consistent 2-D estimator: 0.83 and 2 %)
    for v in VEHICLES:
        assert res[v]["n_accuracy"] >= 20, res[v]
        assert res[v]["error_over_accuracy_median"] <= 1.0, (v, res[v])
        assert res[v]["beyond_2x_accuracy_share"] <= 0.05, (v, res[v])
    timeline = (demo_dir / "timeline.csv").read_text().splitlines()
    sources = {line.split(",")[2] for line in timeline[1:]}
    assert "other_vehicle" in sources  # the GPS-denied window: the ground positions the UAV


def test_evaluate_cli_json_contract(demo_dir, capsys):
    rc = sitl_main(["evaluate", str(demo_dir), "--json"])
    rec = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert set(rec) == {"ground", "uav", "conformance"}
    for v in VEHICLES:
        # the issue's keys, and the velocity's honesty (added with issue #21's speed claim)
        assert set(rec[v]) == {"median_error_m", "p95_error_m", "max_error_m", "fix_share",
                               "error_over_accuracy_median", "beyond_2x_accuracy_share",
                               "speed_error_over_accuracy_median", "speed_beyond_2x_accuracy_share"}
    assert rec["conformance"] == {"ground": True, "uav": True}


def test_evaluate_exits_non_zero_on_a_broken_threshold(demo_dir, capsys):
    original = (demo_dir / "run.json").read_text()
    run = json.loads(original)
    run["thresholds"] = {"ground": {"median_error_m": 0.001}}
    (demo_dir / "run.json").write_text(json.dumps(run))
    try:
        rc = sitl_main(["evaluate", str(demo_dir)])
        out = capsys.readouterr().out
        assert rc == 1 and "threshold broken: ground.median_error_m" in out
    finally:
        (demo_dir / "run.json").write_text(original)
