"""Whole-stream fuzzing: a recorded tlog mutated (bit flips, truncation, garbage between records,
shuffled and duplicated records, valid-but-absurd messages) and replayed through the real process
(:func:`sitl.replay.run_replay`, real UDP), then everything the process sent is checked.

A stream passes when the process did not crash and sent no non-finite number in anything that
carries a position, an accuracy or a health value (GPS_INPUT, VISION_POSITION_ESTIMATE, ODOMETRY,
SET_GPS_GLOBAL_ORIGIN, FOLLOW_TARGET, CAMERA_TRACKING_GEO_STATUS, CAMERA_FOV_STATUS,
NAMED_VALUE_FLOAT). Gimbal setpoints are not checked for NaN: MAVLink uses NaN there on purpose
("this axis unused", rate control with a NaN quaternion).
"""

from __future__ import annotations

import math
import os
import tempfile
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

MODES = ("flip", "truncate", "garbage", "shuffle", "duplicate", "absurd")
CHECKED = frozenset({"GPS_INPUT", "VISION_POSITION_ESTIMATE", "ODOMETRY", "SET_GPS_GLOBAL_ORIGIN", "FOLLOW_TARGET",
                     "CAMERA_TRACKING_GEO_STATUS", "CAMERA_FOV_STATUS", "NAMED_VALUE_FLOAT"})


def split_records(data: bytes) -> list[tuple[bytes, bytes]]:
    """tlog bytes -> (8-byte timestamp, frame) records, by MAVLink framing; stops at a cut frame."""
    out, i = [], 0
    while i + 9 < len(data):
        ts, magic = data[i:i + 8], data[i + 8]
        if magic == 0xFD:
            n = 12 + data[i + 9] + (13 if data[i + 10] & 1 else 0)
        elif magic == 0xFE:
            n = 8 + data[i + 9]
        else:
            break
        if i + 8 + n > len(data):
            break
        out.append((ts, data[i + 8:i + 8 + n]))
        i += 8 + n
    return out


def _absurd_frames(rng: np.random.Generator, t_boot_ms: int, sysid: int) -> list[bytes]:
    """Valid MAVLink with values no sensor produces (the issue's list and more)."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    nan = float("nan")
    picks = [
        mavlink.MAVLink_follow_target_message(t_boot_ms, 7, 1_000_000_000, 1_187_000_000, 10.0, [0.0] * 3, [0.0] * 3,
                                              [1.0, 0, 0, 0], [0.0] * 3, [0.0] * 3, 0),
        mavlink.MAVLink_gimbal_device_attitude_status_message(0, 0, t_boot_ms, 12, [0.0] * 4, nan, nan, nan, 0,
                                                              nan, nan, 1),
        mavlink.MAVLink_distance_sensor_message(t_boot_ms, 20, 4000, 0, 0, 0, 25, 0),
        mavlink.MAVLink_distance_sensor_message(t_boot_ms, 20, 4000, 4000, 0, 0, 25, 0),
        mavlink.MAVLink_attitude_message(t_boot_ms, nan, 0.1, float("inf"), 0.0, 0.0, 0.0),
        mavlink.MAVLink_global_position_int_message(t_boot_ms, 2_000_000_000, 0, 10**9, -10**9, 0, 0, 0, 40000),
        mavlink.MAVLink_highres_imu_message(t_boot_ms * 1000, 1e9, 0, -9.8, nan, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_attitude_message(max(t_boot_ms - 10**6, 0), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),  # time back
        mavlink.MAVLink_system_time_message(0, t_boot_ms),
    ]
    k = int(rng.integers(1, 4))
    return [picks[int(i)].pack(mav) for i in rng.choice(len(picks), size=k, replace=False)]


def mutate(data: bytes, rng: np.random.Generator, mode: str, sysid: int = 1) -> bytes:
    """One mutated copy of a tlog's bytes."""
    if mode == "flip":
        buf = bytearray(data)
        n = int(rng.integers(1, max(2, len(buf) // 2000)))
        for i in rng.integers(0, len(buf), size=n):
            buf[i] ^= 1 << int(rng.integers(0, 8))
        return bytes(buf)
    if mode == "truncate":
        return data[: int(rng.integers(len(data) // 10, len(data)))]
    recs = split_records(data)
    if not recs:
        return data
    if mode == "garbage":
        out = []
        for ts, frame in recs:
            out.append(ts + frame)
            if rng.random() < 0.02:
                out.append(rng.integers(0, 256, size=int(rng.integers(1, 200)), dtype=np.uint8).tobytes())
        return b"".join(out)
    if mode == "shuffle":  # local reordering: blocks of up to 20 records permuted within windows
        idx = np.arange(len(recs))
        for start in range(0, len(idx), 20):
            window = idx[start:start + 20].copy()
            rng.shuffle(window)
            idx[start:start + 20] = window
        return b"".join(recs[i][0] + recs[i][1] for i in idx)
    if mode == "duplicate":
        out = []
        for ts, frame in recs:
            out.append(ts + frame)
            if rng.random() < 0.1:
                out.append(ts + frame)
        return b"".join(out)
    if mode == "absurd":
        out = []
        t_boot_ms = 0
        for ts, frame in recs:
            out.append(ts + frame)
            try:
                msgs = mavlink.MAVLink(None).parse_buffer(frame) or []
            except mavlink.MAVError:
                msgs = []
            for m in msgs:
                t_boot_ms = int(getattr(m, "time_boot_ms", t_boot_ms) or t_boot_ms)
            if rng.random() < 0.03:
                out += [ts + f for f in _absurd_frames(rng, t_boot_ms, sysid)]
        return b"".join(out)
    raise ValueError(f"unknown mode {mode!r}: one of {', '.join(MODES)}")


def non_finite_outputs(record_path: Path) -> list[str]:
    """Messages the process sent (its recorded tlog) with a non-finite number where none may be."""
    bad = []
    data = Path(record_path).read_bytes() if Path(record_path).is_file() else b""
    parser = mavlink.MAVLink(None)
    for _ts, frame in split_records(data):
        try:
            msgs = parser.parse_buffer(frame) or []
        except mavlink.MAVError as exc:
            bad.append(f"unparseable frame from the process: {exc}")
            continue
        for m in msgs:
            if m.get_type() not in CHECKED:
                continue
            for name, v in m.to_dict().items():
                vals = v if isinstance(v, list) else [v]
                if any(isinstance(x, float) and not math.isfinite(x) for x in vals):
                    bad.append(f"{m.get_type()}.{name} = {v}")
    return bad


@dataclass
class FuzzResult:
    seed: int
    mode: str
    target: str
    crashed: str | None = None
    replay_error: str | None = None
    non_finite: list = field(default_factory=list)
    played: int = 0
    sent: int = 0

    @property
    def ok(self) -> bool:
        return self.crashed is None and not self.non_finite


def fuzz_once(base_log: Path, target: str, seed: int, mode: str, workdir: Path | None = None,
              max_duration_s: float | None = None) -> FuzzResult:
    """Mutate ``base_log`` once and replay it through ``target``; a :class:`ReplayError` (a file
    that is no longer a log at all) is the expected clean refusal, anything else is a crash."""
    from sitl.replay import ReplayError, run_replay

    rng = np.random.default_rng([seed, MODES.index(mode)])
    res = FuzzResult(seed, mode, target)
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        src = Path(tmp) / "fuzzed.tlog"
        src.write_bytes(mutate(Path(base_log).read_bytes(), rng, mode))
        out = Path(tmp) / "out.tlog"
        try:
            summary = run_replay(src, target, record_path=out, duration_s=max_duration_s)
            res.played, res.sent = summary.played, summary.recorded
        except ReplayError as exc:
            res.replay_error = str(exc)
        except Exception:  # the point: anything else is a crash
            res.crashed = traceback.format_exc(limit=6)
        res.non_finite = non_finite_outputs(out)
    return res
