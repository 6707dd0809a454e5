"""``scenefix-sitl evaluate RUN_DIR``: accuracy of a closed-loop run from what the autopilots received.

A run folder (written by ``scenefix-sitl demo --out RUN_DIR``, or by any harness that follows the
same layout) holds:

- ``run.json``: ``version``; ``scenario_dir`` (relative path of the scenario folder with its
  ``world.json`` and ``truth.csv``); ``vehicles`` (``ground`` / ``uav`` ->
  ``{"autopilot_tlog": FILE}``, optionally ``"t_start_s"`` / ``"t_end_s"``: that vehicle's own window);
  ``t_start_s`` / ``t_end_s`` (evaluation window, scenario time);
  ``thresholds`` (see :func:`broken_thresholds`).
- ``*_autopilot.tlog``: everything the vehicle's (fake) autopilot received from our process; tlog
  timestamps = the scenario's epoch + ``t_s``.
- ``timeline.csv`` (optional): ``t_s, ground_source, uav_source, gimbal_px_err`` from the harness.
- ``ardupilot`` (optional, ``scenefix-sitl ardupilot`` runs on the real firmware): ``{vehicle:
  {"tlog": FILE}}``, what the firmware itself reported (EKF_STATUS_REPORT, GLOBAL_POSITION_INT) on
  the same clock. Then per vehicle :data:`AUTOPILOT_KEYS`: ``autopilot_accepted`` (EKF3 used our
  position: EKF_STATUS_REPORT flags bit 16 POS_HORIZ_ABS set and bit 128 CONST_POS_MODE clear, at
  least once), ``autopilot_accept_s`` (scenario time of the first such report, s from the window
  start; None when never), ``autopilot_median_error_m`` (the autopilot's own GLOBAL_POSITION_INT
  against the truth at arrival, while accepted), and ``autopilot_kept_share`` (share of the EKF
  reports after the first acceptance that still accept).

The errors are measured the way the autopilot sees them: each estimate it accepts as a fix
(GPS_INPUT with ``fix_type >= 3``; VISION_POSITION_ESTIMATE / ODOMETRY around the announced
SET_GPS_GLOBAL_ORIGIN) is compared with the vehicle's true position at the time it arrived, so
latency counts. ``fix_share`` is the share of the window in which the autopilot had a fix less
than :data:`FIX_MAX_AGE_S` old. Conformance is :func:`shared.mavlink.feed_conformance.check_stream` on the
recorded stream.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.geometry.geodesy import GeodeticOrigin, ned_from_geodetic
from shared.mavlink.feed_conformance import check_stream, pauses

RUN_VERSION = 1
FIX_MAX_AGE_S = 0.5
VEHICLES = ("ground", "uav")
METRIC_KEYS = ("median_error_m", "p95_error_m", "max_error_m", "fix_share")
ESTIMATE_TYPES = ("GPS_INPUT", "VISION_POSITION_ESTIMATE", "ODOMETRY", "SET_GPS_GLOBAL_ORIGIN")
AUTOPILOT_KEYS = ("autopilot_accepted", "autopilot_accept_s", "autopilot_median_error_m")
ACCURACY_KEYS = ("error_over_accuracy_median", "beyond_2x_accuracy_share")
"""Honesty of the claimed accuracy: every GPS_INPUT with fix_type >= 3 against the truth at its own
time_usec, error / horiz_accuracy (a consistent 2-D estimator: median ~0.83, ~2 % beyond 2x)."""
SPEED_ACCURACY_KEYS = ("speed_error_over_accuracy_median", "speed_beyond_2x_accuracy_share")
"""The same for the velocity: each such GPS_INPUT whose horizontal velocity is not ignored, the norm of
(vn, ve) minus the truth's velocity (the truth track's central difference over +/- TRUTH_VEL_HALF_S
around time_usec; not within that of the truth's ends) over ``speed_accuracy``. ArduPilot's EKF3
weights the velocity by that claim (or EK3_VELNE_M_NSE, whichever is larger)."""
TRUTH_VEL_HALF_S = 0.1
IGNORE_VEL_HORIZ = 8
FIRMWARE_TYPES = ("EKF_STATUS_REPORT", "GLOBAL_POSITION_INT")
EKF_POS_HORIZ_ABS = 16
EKF_CONST_POS_MODE = 128


class RunError(ValueError):
    """A run folder that cannot be evaluated (missing or malformed file), with the file named."""


@dataclass(frozen=True)
class TruthTrack:
    """True horizontal positions of both vehicles, NED (m) around the world origin."""

    t_s: np.ndarray
    ground_ne_m: np.ndarray
    uav_ne_m: np.ndarray

    def at(self, vehicle: str, t_s: float) -> np.ndarray:
        ne = self.ground_ne_m if vehicle == "ground" else self.uav_ne_m
        return np.array([np.interp(t_s, self.t_s, ne[:, 0]), np.interp(t_s, self.t_s, ne[:, 1])])

    def velocity_at(self, vehicle: str, t_s: float, half_s: float = TRUTH_VEL_HALF_S) -> np.ndarray:
        """The true horizontal velocity (NE, m/s): the central difference of :meth:`at` over +/- ``half_s``."""
        return (self.at(vehicle, t_s + half_s) - self.at(vehicle, t_s - half_s)) / (2.0 * half_s)


def read_truth(scenario_dir: Path) -> tuple[GeodeticOrigin, float, TruthTrack]:
    """``world.json`` origin + epoch and ``truth.csv`` of a scenario folder."""
    try:
        world = json.loads((scenario_dir / "world.json").read_text())
        o = world["origin"]
        origin = GeodeticOrigin(float(o["lat_deg"]), float(o["lon_deg"]), float(o["alt_m"]))
        epoch_us = float(world["scenario"]["epoch_unix_us"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise RunError(f"{scenario_dir / 'world.json'}: cannot read the origin and epoch ({exc})") from exc
    path = scenario_dir / "truth.csv"
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        t = np.array([float(r["t_s"]) for r in rows])
        # truth.csv carries ENU metres around the origin: NED = (N, E) = (n, e).
        g = np.array([[float(r["ground_n_m"]), float(r["ground_e_m"])] for r in rows])
        u = np.array([[float(r["uav_n_m"]), float(r["uav_e_m"])] for r in rows])
    except (OSError, ValueError, KeyError) as exc:
        raise RunError(f"{path}: cannot read the truth ({exc})") from exc
    if len(t) < 2:
        raise RunError(f"{path}: fewer than 2 rows")
    return origin, epoch_us, TruthTrack(t, g, u)


def read_tlog(path: Path, epoch_us: float, types=ESTIMATE_TYPES) -> list[tuple[float, str, dict]]:
    """Decoded messages of a tlog as ``(t_s, type, fields)`` with ``t_s`` = tlog time - epoch;
    bytes that do not parse are skipped, a truncated last record ends the stream."""
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    if not path.is_file():
        raise RunError(f"{path}: no such file")
    log = mavutil.mavlink_connection(str(path), robust_parsing=True)
    out: list[tuple[float, str, dict]] = []
    try:
        while True:
            try:
                m = log.recv_msg()
            except (OSError, ValueError, IndexError, TypeError):
                continue
            if m is None:
                break
            if m.get_type() in types:
                out.append((float(m._timestamp) - epoch_us / 1e6, m.get_type(), m.to_dict()))
    finally:
        log.close()
    return out


def estimates_ne_m(stream, origin: GeodeticOrigin) -> tuple[np.ndarray, np.ndarray]:
    """Times (s) and NED horizontal positions (m, around ``origin``) of the estimates an autopilot
    takes as a fix: GPS_INPUT with fix_type >= 3, vision estimates after an origin was announced
    (their NED is around that origin, re-expressed around ``origin``)."""
    t_out, p_out = [], []
    ext_origin = None
    for t, kind, f in stream:
        if kind == "SET_GPS_GLOBAL_ORIGIN":
            ext_origin = GeodeticOrigin(f["latitude"] * 1e-7, f["longitude"] * 1e-7, f["altitude"] * 1e-3)
        elif kind == "GPS_INPUT":
            if f["fix_type"] >= 3:
                ned = ned_from_geodetic(f["lat"] * 1e-7, f["lon"] * 1e-7, origin.alt_m, origin)
                t_out.append(t)
                p_out.append(ned[:2])
        elif kind in ("VISION_POSITION_ESTIMATE", "ODOMETRY") and ext_origin is not None:
            x, y = float(f["x"]), float(f["y"])
            if math.isfinite(x) and math.isfinite(y):
                shift = ned_from_geodetic(ext_origin.lat_deg, ext_origin.lon_deg, origin.alt_m, origin)
                t_out.append(t)
                p_out.append(np.array([x + shift[0], y + shift[1]]))
    return np.asarray(t_out, float), np.asarray(p_out, float).reshape(-1, 2)


def fix_share(times_s: np.ndarray, t0_s: float, t1_s: float, max_age_s: float = FIX_MAX_AGE_S) -> float:
    """Share of [t0, t1] during which the newest fix was at most ``max_age_s`` old."""
    if t1_s <= t0_s or len(times_s) == 0:
        return 0.0
    grid = np.arange(t0_s, t1_s, 0.05)
    ts = np.sort(times_s)
    idx = np.searchsorted(ts, grid, side="right") - 1
    ok = idx >= 0
    age = np.where(ok, grid - ts[np.clip(idx, 0, None)], np.inf)
    return float(np.mean(age <= max_age_s))


def vehicle_metrics(vehicle: str, stream, origin: GeodeticOrigin, truth: TruthTrack, t0_s: float,
                    t1_s: float) -> tuple[dict, np.ndarray, np.ndarray]:
    """Metrics of one vehicle; also returns the evaluated times and errors (for the plots)."""
    t, p = estimates_ne_m(stream, origin)
    sel = (t >= t0_s) & (t <= t1_s)
    t, p = t[sel], p[sel]
    err = np.array([float(np.hypot(*(p[i] - truth.at(vehicle, t[i])))) for i in range(len(t))])
    if len(err):
        m = {"median_error_m": float(np.median(err)), "p95_error_m": float(np.percentile(err, 95)),
             "max_error_m": float(err.max())}
    else:
        m = {"median_error_m": None, "p95_error_m": None, "max_error_m": None}
    m["fix_share"] = fix_share(t, t0_s, t1_s)
    m["n_estimates"] = int(len(err))
    return m, t, err


def accuracy_metrics(vehicle: str, stream, origin: GeodeticOrigin, truth: TruthTrack, epoch_us: float,
                     t0_s: float, t1_s: float) -> dict:
    """:data:`ACCURACY_KEYS` and :data:`SPEED_ACCURACY_KEYS` of one vehicle (None without a 3-D
    GPS_INPUT in [t0, t1]), and ``n_accuracy`` / ``n_speed_accuracy``: how many were compared. The
    truth is taken at each message's time_usec (its time of validity), not at its arrival."""
    ratios, speed_ratios = [], []
    for t, kind, f in stream:
        if kind != "GPS_INPUT" or f["fix_type"] < 3 or not t0_s <= t <= t1_s:
            continue
        t_valid = f["time_usec"] * 1e-6 - epoch_us * 1e-6
        speed_acc = float(f.get("speed_accuracy", 0.0))
        inside = truth.t_s[0] + TRUTH_VEL_HALF_S <= t_valid <= truth.t_s[-1] - TRUTH_VEL_HALF_S  # no clamped truth
        if not int(f.get("ignore_flags", 0)) & IGNORE_VEL_HORIZ and speed_acc > 0 and inside:
            v_err = np.array([f["vn"], f["ve"]], float) - truth.velocity_at(vehicle, t_valid)
            speed_ratios.append(float(np.hypot(*v_err)) / speed_acc)
        acc = float(f.get("horiz_accuracy", 0.0))
        if not acc > 0:
            continue
        ned = ned_from_geodetic(f["lat"] * 1e-7, f["lon"] * 1e-7, origin.alt_m, origin)
        ratios.append(float(np.hypot(*(ned[:2] - truth.at(vehicle, t_valid)))) / acc)
    r, rs = np.asarray(ratios, float), np.asarray(speed_ratios, float)
    return {"error_over_accuracy_median": float(np.median(r)) if r.size else None,
            "beyond_2x_accuracy_share": float((r > 2.0).mean()) if r.size else None,
            "n_accuracy": int(r.size),
            "speed_error_over_accuracy_median": float(np.median(rs)) if rs.size else None,
            "speed_beyond_2x_accuracy_share": float((rs > 2.0).mean()) if rs.size else None,
            "n_speed_accuracy": int(rs.size)}


def autopilot_metrics(vehicle: str, stream, origin: GeodeticOrigin, truth: TruthTrack, t0_s: float,
                      t1_s: float) -> dict:
    """The firmware's own view (see the module notes): acceptance by its EKF and the error of its
    GLOBAL_POSITION_INT while it uses our position."""
    ekf = [(t, int(f["flags"])) for t, kind, f in stream if kind == "EKF_STATUS_REPORT" and t0_s <= t <= t1_s]
    accepts = [(t, bool(fl & EKF_POS_HORIZ_ABS) and not fl & EKF_CONST_POS_MODE) for t, fl in ekf]
    first = next((t for t, ok in accepts if ok), None)
    errs = []
    for t, kind, f in stream:
        if kind != "GLOBAL_POSITION_INT" or not t0_s <= t <= t1_s or first is None or t < first:
            continue
        k = int(np.searchsorted([a[0] for a in accepts], t, side="right")) - 1
        if k < 0 or not accepts[k][1]:
            continue
        ned = ned_from_geodetic(f["lat"] * 1e-7, f["lon"] * 1e-7, origin.alt_m, origin)
        errs.append(float(np.hypot(*(ned[:2] - truth.at(vehicle, t)))))
    after = [ok for t, ok in accepts if first is not None and t >= first]
    return {"autopilot_accepted": first is not None,
            "autopilot_accept_s": None if first is None else float(first - t0_s),
            "autopilot_median_error_m": float(np.median(errs)) if errs else None,
            "autopilot_kept_share": float(np.mean(after)) if after else 0.0,
            "autopilot_p95_error_m": float(np.percentile(errs, 95)) if errs else None}


def load_run(run_dir: Path) -> dict:
    path = run_dir / "run.json"
    try:
        run = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RunError(f"{path}: {exc}") from exc
    if not isinstance(run, dict) or run.get("version") != RUN_VERSION:
        raise RunError(f"{path}: run version {run.get('version') if isinstance(run, dict) else None!r}, "
                       f"this tool reads version {RUN_VERSION}")
    return run


def evaluate_run(run_dir: str | Path) -> dict:
    """The evaluate record: per vehicle ``median_error_m, p95_error_m, max_error_m, fix_share``
    (+ ``n_estimates``), ``conformance`` per vehicle (bool) with the ``violations``, and the
    ``thresholds_broken`` (strings; empty = pass)."""
    run_dir = Path(run_dir)
    run = load_run(run_dir)
    origin, epoch_us, truth = read_truth(run_dir / run.get("scenario_dir", "scenario"))
    t0 = float(run.get("t_start_s", truth.t_s[0]))
    t1 = float(run.get("t_end_s", truth.t_s[-1]))
    out: dict = {"conformance": {}, "violations": {}, "pauses": {}}
    for vehicle in VEHICLES:
        spec = run.get("vehicles", {}).get(vehicle)
        if spec is None:
            continue
        stream = read_tlog(run_dir / spec["autopilot_tlog"], epoch_us)
        # a vehicle's own window (the pair: the UAV's from its cut, the rover's to its last stop)
        v0, v1 = float(spec.get("t_start_s", t0)), float(spec.get("t_end_s", t1))
        metrics, _, _ = vehicle_metrics(vehicle, stream, origin, truth, v0, v1)
        metrics.update(accuracy_metrics(vehicle, stream, origin, truth, epoch_us, v0, v1))
        out[vehicle] = metrics
        violations = check_stream(stream)
        out["conformance"][vehicle] = not violations
        out["violations"][vehicle] = violations
        out["pauses"][vehicle] = pauses(stream)
        fw = run.get("ardupilot", {}).get(vehicle)
        if fw is not None:
            fw_stream = read_tlog(run_dir / fw["tlog"], epoch_us, FIRMWARE_TYPES)
            out[vehicle].update(autopilot_metrics(vehicle, fw_stream, origin, truth, v0, v1))
    out["thresholds_broken"] = broken_thresholds(out, run.get("thresholds", {}))
    return out


def broken_thresholds(result: dict, thresholds: dict) -> list[str]:
    """``thresholds``: ``{vehicle: {metric: limit}}``; errors are upper limits, ``fix_share`` a
    lower limit; ``{"conformance": true}`` requires every stream to conform."""
    broken = []
    for vehicle, limits in thresholds.items():
        if vehicle == "conformance":
            if limits:
                broken += [f"conformance: {v} stream does not conform" for v, ok in result["conformance"].items()
                           if not ok]
            continue
        got = result.get(vehicle)
        if got is None:
            broken.append(f"{vehicle}: no stream recorded")
            continue
        for key, limit in limits.items():
            value = got.get(key)
            if key == "fix_share":
                if value is None or value < limit:
                    broken.append(f"{vehicle}.{key} = {value} < {limit}")
            elif value is None or value > limit:
                broken.append(f"{vehicle}.{key} = {value} > {limit}")
    return broken


def json_record(result: dict) -> dict:
    """The ``--json`` object: ``ground`` / ``uav`` with the four metric keys, the position's and the
    velocity's honesty (:data:`ACCURACY_KEYS`, :data:`SPEED_ACCURACY_KEYS`), the ``autopilot_*`` keys of a
    run on the real firmware; ``conformance``."""
    keys = METRIC_KEYS + ACCURACY_KEYS + SPEED_ACCURACY_KEYS + AUTOPILOT_KEYS + ("autopilot_kept_share",)
    rec = {v: {k: result[v][k] for k in keys if k in result[v]} for v in VEHICLES if v in result}
    rec["conformance"] = dict(result["conformance"])
    return rec


def autopilot_lines(result: dict) -> list[str]:
    """What the real firmware did with our stream (runs on ArduPilot SITL), one line per vehicle."""
    def f(x, fmt="{:.2f}"):
        return "-" if x is None else fmt.format(x)

    lines = []
    for v in VEHICLES:
        m = result.get(v, {})
        if "autopilot_accepted" not in m:
            continue
        if not m["autopilot_accepted"]:
            lines.append(f"{v}: the autopilot's EKF never accepted our position")
            continue
        lines.append(f"{v}: the autopilot's EKF accepted our position at {f(m['autopilot_accept_s'], '{:.1f}')} s, "
                     f"kept it {f(m['autopilot_kept_share'], '{:.0%}')} of the reports after; its own position "
                     f"{f(m['autopilot_median_error_m'])} m median from truth")
    return lines


def format_table(result: dict) -> str:
    def f(x, fmt="{:.2f}"):
        return "-" if x is None else fmt.format(x)

    lines = [f"{'vehicle':<8} {'median m':>9} {'p95 m':>8} {'max m':>8} {'fix share':>10} {'n':>6}  conformance"]
    for v in VEHICLES:
        if v not in result:
            continue
        m = result[v]
        lines.append(f"{v:<8} {f(m['median_error_m']):>9} {f(m['p95_error_m']):>8} {f(m['max_error_m']):>8} "
                     f"{f(m['fix_share'], '{:.1%}'):>10} {m['n_estimates']:>6}  "
                     f"{'ok' if result['conformance'][v] else 'FAIL: ' + '; '.join(result['violations'][v][:3])}")
    for v in VEHICLES:
        m = result.get(v, {})
        if m.get("error_over_accuracy_median") is not None:
            lines.append(f"{v}: error / claimed horiz_accuracy median {m['error_over_accuracy_median']:.2f}, "
                         f"{m['beyond_2x_accuracy_share']:.1%} beyond 2x (of {m['n_accuracy']} 3-D fixes; a consistent "
                         "estimator: ~0.83 and ~2 %)")
        if m.get("speed_error_over_accuracy_median") is not None:
            lines.append(f"{v}: velocity error / claimed speed_accuracy median "
                         f"{m['speed_error_over_accuracy_median']:.2f}, "
                         f"{m['speed_beyond_2x_accuracy_share']:.1%} beyond 2x (of {m['n_speed_accuracy']})")
    lines += autopilot_lines(result)
    for v, ps in result.get("pauses", {}).items():
        if ps:
            lines.append(f"{v}: pauses >= 2 s (the sender stopped: nothing to send or nothing it was sure of): "
                         + ", ".join(f"{a:.1f}-{b:.1f} s" for _k, a, b in ps))
    return "\n".join(lines)
