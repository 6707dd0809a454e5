"""A conformance checker for what scenefix sends to an autopilot, written from ArduPilot's rules
(``../shared/docs/MAVLINK.md``), for recorded GPS_INPUT / VISION_POSITION_ESTIMATE / ODOMETRY
streams. It reads decoded messages, not our builders, so it checks the bytes that went out.

Input: an iterable of ``(t_host_s, msg_type, fields)`` with ``fields`` a dict of the decoded
message's fields (``msg.to_dict()`` of pymavlink works). Output: a list of violation strings;
an empty list means the stream conforms.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

GPS_INPUT_MAX_GAP_S = 0.215  # ArduPilot marks GPS_INPUT unhealthy above ~215 ms between messages
VISION_MAX_GAP_S = 0.300  # external navigation health timeout
EKF_MAX_HACC_M = 5.0
EKF_MIN_SATS = 6
STATIONARY_EPS_MPS = 1e-6
PAUSE_S = 2.0
"""A gap at least this long is a deliberate pause (the sender had nothing it was sure of, e.g. the
companion while the UAV has its own GPS): the autopilot falls back, which is the intent. Gaps
between the health limit and this are jitter or stalls while streaming: violations."""


def _non_finite(fields: dict) -> list[str]:
    bad = []
    for k, v in fields.items():
        vals = v if isinstance(v, (list, tuple)) else [v]
        if any(isinstance(x, float) and not math.isfinite(x) for x in vals):
            bad.append(k)
    return bad


def check_stream(messages: Iterable[tuple[float, str, dict]]) -> list[str]:
    """Check a recorded output stream; returns the violations found (empty = conforms)."""
    out: list[str] = []
    gps_t: list[float] = []
    vis: dict[str, tuple[list[float], list[int]]] = {}
    origin_seen_at = None
    last_reset: dict[str, int] = {}
    moving_with_zero_velocity = 0
    for t, kind, f in messages:
        bad = _non_finite(f)
        if bad and kind in ("GPS_INPUT", "VISION_POSITION_ESTIMATE", "ODOMETRY", "SET_GPS_GLOBAL_ORIGIN"):
            out.append(f"{kind} at t={t:.3f}s: non-finite fields {bad}")
            continue
        if kind == "SET_GPS_GLOBAL_ORIGIN":
            if origin_seen_at is None:
                origin_seen_at = t
            if not (-900_000_000 <= f["latitude"] <= 900_000_000) or f["latitude"] == f["longitude"] == 0:
                out.append(f"SET_GPS_GLOBAL_ORIGIN at t={t:.3f}s: implausible latitude/longitude (degE7)")
        elif kind == "GPS_INPUT":
            gps_t.append(t)
            if f["gps_id"] != 0:
                out.append(f"GPS_INPUT at t={t:.3f}s: gps_id {f['gps_id']} (ArduPilot needs 0)")
            if f["fix_type"] >= 3 and f["time_week"] <= 0:
                out.append(f"GPS_INPUT at t={t:.3f}s: time_week 0 with a 3D fix (no jitter correction)")
            if not 0 <= f["time_week_ms"] < 604_800_000:
                out.append(f"GPS_INPUT at t={t:.3f}s: time_week_ms {f['time_week_ms']} out of range")
            if not (-900_000_000 <= f["lat"] <= 900_000_000 and -1_800_000_000 <= f["lon"] <= 1_800_000_000):
                out.append(f"GPS_INPUT at t={t:.3f}s: lat/lon out of range (degE7 expected)")
            if f["fix_type"] >= 2 and f["lat"] == 0 and f["lon"] == 0:
                out.append(f"GPS_INPUT at t={t:.3f}s: a fix at lat = lon = 0")
            if not 0 <= f["yaw"] <= 36000:
                out.append(f"GPS_INPUT at t={t:.3f}s: yaw {f['yaw']} not in cdeg 0..36000")
            if f["fix_type"] >= 3:
                if f["ignore_flags"] & 64 or f["horiz_accuracy"] <= 0:
                    out.append(f"GPS_INPUT at t={t:.3f}s: 3D fix without a horizontal accuracy")
                if f["satellites_visible"] < EKF_MIN_SATS:
                    out.append(f"GPS_INPUT at t={t:.3f}s: {f['satellites_visible']} satellites < {EKF_MIN_SATS}"
                               " (EKF3 will not align)")
                if f["ignore_flags"] & 2:
                    out.append(f"GPS_INPUT at t={t:.3f}s: HDOP ignore flag set")
            if not f["ignore_flags"] & 8 and max(abs(f["vn"]), abs(f["ve"]), abs(f["vd"])) < STATIONARY_EPS_MPS:
                moving_with_zero_velocity += 1
        elif kind in ("VISION_POSITION_ESTIMATE", "ODOMETRY"):
            if origin_seen_at is None or origin_seen_at > t:
                out.append(f"{kind} at t={t:.3f}s before any SET_GPS_GLOBAL_ORIGIN")
                origin_seen_at = -math.inf  # report once
            us = f["usec"] if kind == "VISION_POSITION_ESTIMATE" else f["time_usec"]
            vis.setdefault(kind, ([], []))[0].append(t)
            vis[kind][1].append(us)
            if kind == "ODOMETRY" and (f["frame_id"] != 20 or f["child_frame_id"] != 12):
                out.append(f"ODOMETRY at t={t:.3f}s: frame_id {f['frame_id']} / child {f['child_frame_id']} "
                           "(ArduPilot drops anything but 20 / 12)")
            cov = f["covariance"] if kind == "VISION_POSITION_ESTIMATE" else f["pose_covariance"]
            if any(c < 0 for c in (cov[0], cov[6], cov[11])):
                out.append(f"{kind} at t={t:.3f}s: negative position variance")
            rc = f["reset_counter"]
            if kind in last_reset and (rc - last_reset[kind]) % 256 > 128:
                out.append(f"{kind} at t={t:.3f}s: reset_counter went backwards ({last_reset[kind]} -> {rc})")
            last_reset[kind] = rc
    if moving_with_zero_velocity:
        out.append(f"GPS_INPUT: {moving_with_zero_velocity} messages send vn = ve = vd = 0 without the "
                   "velocity ignore flags (asserts a stationary vehicle)")
    out += _rate_violations("GPS_INPUT", gps_t, GPS_INPUT_MAX_GAP_S)
    for kind, (vis_t, vis_us) in vis.items():
        out += _rate_violations(kind, vis_t, VISION_MAX_GAP_S)
        if len(vis_us) < 2:
            continue
        d_us = np.diff(np.asarray(vis_us, dtype=float))
        d_host = np.diff(np.asarray(vis_t, dtype=float))
        if np.any(d_us <= 0):
            out.append(f"{kind} timestamps are not strictly increasing")
        elif np.median(d_host) > 0:
            ratio = float(np.median(d_us) / (np.median(d_host) * 1e6))
            if not 0.5 <= ratio <= 2.0:
                out.append(f"{kind} timestamps advance {ratio:.3g}x the host clock: not microseconds")
    return out


def _rate_violations(name: str, times: list[float], max_gap_s: float) -> list[str]:
    if len(times) < 2:
        return []
    gaps = np.diff(np.asarray(times, dtype=float))
    stalls = gaps[(gaps > max_gap_s) & (gaps < PAUSE_S)]
    out = []
    if len(stalls):
        out.append(f"{name}: {len(stalls)} gaps longer than {max_gap_s * 1000:.0f} ms while streaming "
                   f"(max {stalls.max() * 1000:.0f} ms)")
    return out


def pauses(messages, kinds=("GPS_INPUT", "VISION_POSITION_ESTIMATE", "ODOMETRY")) -> list[tuple[str, float, float]]:
    """The deliberate pauses (gaps >= :data:`PAUSE_S`) of each estimate stream: (kind, t0, t1)."""
    times: dict[str, list[float]] = {}
    for t, kind, _f in messages:
        if kind in kinds:
            times.setdefault(kind, []).append(t)
    out = []
    for kind, ts in times.items():
        for a, b in zip(ts[:-1], ts[1:], strict=True):
            if b - a >= PAUSE_S:
                out.append((kind, a, b))
    return out
