"""Both processes tell their autopilot link what they read (issue #25): the link skips the rest
before decoding. Guarded here: every message name the companion's and the ground's handlers
compare a message's type with is in what they declare; a replay behaves the same, byte for byte,
with and without the skipping; SCALED_IMU is skipped only while HIGHRES_IMU flows."""

from __future__ import annotations

import ast
import os
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from sitl.replay import CompanionTarget, GroundTarget, load_log, run_replay  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SIM_LOG = ROOT / "tests" / "data" / "sim_uav_12s.tlog"
MESSAGE_NAMES = {cls.msgname for cls in mavlink.mavlink_map.values()}


def _compared_names(path: Path) -> set[str]:
    """Message names a module compares a type with (``kind == "X"``, ``get_type() in (...)``,
    dict keys and tuples of names next to a comparison), read with ``ast``."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Compare):
            for side in [node.left, *node.comparators]:
                for c in ast.walk(side):
                    if isinstance(c, ast.Constant) and isinstance(c.value, str) and c.value in MESSAGE_NAMES:
                        names.add(c.value)
    return names


def _app(kind: str):
    captured = {}

    class Keep(CompanionTarget if kind == "companion" else GroundTarget):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            captured["app"] = self.app
    Keep.name = kind
    run_replay(None, Keep, None, replay_log=load_log(SIM_LOG), duration_s=0.5)
    return captured["app"]


def test_the_companion_declares_every_message_its_handlers_compare_with():
    app = _app("companion")
    reads = app.loop.autopilot_reads()
    assert reads is not None and {"HIGHRES_IMU", "ATTITUDE", "GIMBAL_DEVICE_ATTITUDE_STATUS"} <= reads
    compared = set()
    for path in sorted((ROOT / "companion").glob("*.py")):  # every module: a new handler anywhere is seen
        compared |= _compared_names(path)
    # companion/echo.py compares the name of what the companion itself *sends* (its GPS_INPUT, to
    # recognise the autopilot's echo of it): never read from the autopilot
    missing = compared - reads - {"GPS_INPUT"}
    assert not missing, f"compared with but not declared as read (the link would skip them): {sorted(missing)}"
    link = app.autopilot_link
    assert link._read_ids is not None and mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW not in link._read_ids


def test_the_ground_declares_every_message_its_poll_compares_with():
    from ground.app import AUTOPILOT_READS

    tree = ast.parse((ROOT / "ground" / "app.py").read_text())
    poll = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == "_poll_links")
    compared = set()
    for node in ast.walk(poll):
        if isinstance(node, ast.Compare):
            compared |= {c.value for side in [node.left, *node.comparators] for c in ast.walk(side)
                         if isinstance(c, ast.Constant) and c.value in MESSAGE_NAMES}
    # CAMERA_TRACKING_GEO_STATUS comes on the partner link, which decodes everything
    assert compared - {"CAMERA_TRACKING_GEO_STATUS"} <= AUTOPILOT_READS
    assert _app("ground").autopilot_link._read_ids is not None


@pytest.mark.parametrize("kind", ["companion", "ground"])
def test_a_replay_is_byte_identical_with_and_without_the_skipping(kind, tmp_path):
    class DecodeAll(CompanionTarget if kind == "companion" else GroundTarget):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.app.autopilot_link.read_only(None)  # the link as before issue #25
    DecodeAll.name = kind
    rlog = load_log(SIM_LOG)
    runs = []
    for target in (kind, DecodeAll):
        out = tmp_path / f"{getattr(target, '__name__', target)}.tlog"
        s = run_replay(None, target, out, replay_log=rlog)
        app = s.process.app
        runs.append((out.read_bytes(), s.target_lines, sum(app.autopilot_link.skipped.values()),
                     getattr(getattr(app, "inputs", None), "duplicate_imu", None)))
    (skip_bytes, skip_lines, skipped, dup), (all_bytes, all_lines, none_skipped, dup_all) = runs
    assert skip_bytes == all_bytes and skip_lines == all_lines and dup == dup_all
    assert skipped > 0 and none_skipped == 0


def test_scaled_imu_is_skipped_only_while_highres_imu_flows():
    from companion.inputs import VehicleInputs

    inputs = VehicleInputs(autopilot_sysid=1, partner_sysid=2)
    assert not inputs.skip_duplicate_scaled_imu(1, 10.0)  # no HIGHRES_IMU yet: SCALED_IMU is the IMU
    hi = mavlink.MAVLink_highres_imu_message(10_000_000, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0, 0, 0, 1013.0, 0.0,
                                             0.0, 20.0, 0x3F, 0)
    hi._header.srcSystem = 1
    inputs.handle(hi, 10.0)
    assert inputs.skip_duplicate_scaled_imu(1, 10.5) and inputs.duplicate_imu == 1
    assert not inputs.skip_duplicate_scaled_imu(3, 10.5)  # another system's: handle() ignores it, not counted
    assert not inputs.skip_duplicate_scaled_imu(1, 11.0)  # HIGHRES_IMU silent for 1 s: decoded again
    assert inputs.duplicate_imu == 1
