"""The run report: PNGs and ``report.html`` from a run folder (see :mod:`sitl.evaluate`).

- ``map.png``: both vehicles' true tracks and what their autopilots received.
- ``errors.png``: horizontal error over time per vehicle.
- ``gimbal.png``: the true target's distance from the UAV image centre (tracking error).
- ``sources.png``: who positioned whom over time (own scene fix / other vehicle / coasting / none).
"""

from __future__ import annotations

import csv
import html
from pathlib import Path

import numpy as np

from sitl.evaluate import (
    VEHICLES,
    autopilot_lines,
    estimates_ne_m,
    load_run,
    read_tlog,
    read_truth,
    vehicle_metrics,
)

SOURCE_COLOURS = {"own_fix": "#2ca02c", "other_vehicle": "#1f77b4", "coasting": "#ff7f0e", "none": "#d62728"}
VEHICLE_COLOURS = {"ground": "#1f77b4", "uav": "#d62728"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def read_timeline(path: Path) -> dict[str, list]:
    if not path.is_file():
        return {}
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: [r[k] for r in rows] for k in rows[0]}


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=110, metadata={"Software": None})
    _plt().close(fig)


def write_report(run_dir: str | Path, result: dict) -> list[Path]:
    """Write the PNGs and ``report.html`` into ``run_dir``; returns the files written."""
    plt = _plt()
    run_dir = Path(run_dir)
    run = load_run(run_dir)
    origin, epoch_us, truth = read_truth(run_dir / run.get("scenario_dir", "scenario"))
    t0 = float(run.get("t_start_s", truth.t_s[0]))
    t1 = float(run.get("t_end_s", truth.t_s[-1]))
    streams = {v: read_tlog(run_dir / s["autopilot_tlog"], epoch_us) for v, s in run.get("vehicles", {}).items()}
    written: list[Path] = []

    fig, ax = plt.subplots(figsize=(7, 7))
    for v in VEHICLES:
        ne = truth.ground_ne_m if v == "ground" else truth.uav_ne_m
        if v in streams:
            _, p = estimates_ne_m(streams[v], origin)
            if len(p):
                ax.scatter(p[:, 1], p[:, 0], s=10, color=VEHICLE_COLOURS[v], alpha=0.35, lw=0, zorder=1,
                           label=f"{v}: what its autopilot received")
        # the truth as a thin line on top of the estimates' dots: both stay visible
        ax.plot(ne[:, 1], ne[:, 0], color="k" if v == "ground" else "#7a0000", lw=0.8, zorder=3,
                label=f"{v}: truth")
    ax.set_xlabel("East (m)")
    ax.set_ylabel("North (m)")
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title("truth and what each autopilot received")
    fig.tight_layout()
    written.append(run_dir / "map.png")
    _save(fig, written[-1])

    from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator

    denied = [tuple(w) for w in run.get("gps_denied_windows_s", [])]
    limits = run.get("thresholds", {})
    fig, ax = plt.subplots(figsize=(9, 3.8))
    for k, (a, b) in enumerate(denied):
        ax.axvspan(a, b, color="0.85", zorder=0, label="UAV GPS denied" if k == 0 else None)
    top = 1.0
    for v in VEHICLES:
        if v in streams:
            _, t, err = vehicle_metrics(v, streams[v], origin, truth, t0, t1)
            if len(err):
                ax.plot(t, np.maximum(err, 0.01), ".", ms=2.5, color=VEHICLE_COLOURS[v], label=f"{v} error")
                top = max(top, float(err.max()))
        for key, style in (("median_error_m", "--"), ("p95_error_m", ":")):
            lim = limits.get(v, {}).get(key)
            if lim is not None:
                ax.axhline(lim, color=VEHICLE_COLOURS[v], ls=style, lw=1,
                           label=f"{v} {key.split('_')[0]} limit {lim:g} m")
                top = max(top, float(lim))
    ax.set_yscale("log")
    ticks = [t for t in (0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500) if t <= 2 * top]
    ax.yaxis.set_major_locator(FixedLocator(ticks))
    ax.yaxis.set_minor_locator(NullLocator())
    ax.yaxis.set_major_formatter(FuncFormatter(lambda y, _p: f"{y:g} m"))
    ax.set_ylim(0.01, 2 * top)
    ax.set_xlim(t0, t1)
    ax.set_xlabel("scenario time (s)")
    ax.set_ylabel("horizontal error")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=7, ncol=3)
    ax.set_title("error of what each autopilot received, against the truth")
    fig.tight_layout()
    written.append(run_dir / "errors.png")
    _save(fig, written[-1])

    tl = read_timeline(run_dir / "timeline.csv")
    if tl:
        t = np.array([float(x) for x in tl["t_s"]])
        if "gimbal_px_err" in tl:
            fig, ax = plt.subplots(figsize=(9, 3))
            px = np.array([float(x) if x not in ("", "nan") else np.nan for x in tl["gimbal_px_err"]])
            ax.plot(t, px, ".", ms=2, color="k")
            ax.set_xlabel("scenario time (s)")
            ax.set_ylabel("target from image centre (px)")
            ax.grid(True, alpha=0.3)
            fig.tight_layout()
            written.append(run_dir / "gimbal.png")
            _save(fig, written[-1])
        fig, ax = plt.subplots(figsize=(9, 2.4))
        for row, v in enumerate(VEHICLES):
            key = f"{v}_source"
            if key not in tl:
                continue
            src = tl[key]
            for name, colour in SOURCE_COLOURS.items():
                sel = np.array([s == name for s in src])
                if sel.any():
                    ax.scatter(t[sel], np.full(sel.sum(), row), s=12, marker="|", color=colour,
                               label=name if row == 0 else None)
        ax.set_yticks(range(len(VEHICLES)), VEHICLES)
        ax.set_ylim(-0.6, len(VEHICLES) - 0.4)
        ax.set_xlabel("scenario time (s)")
        handles = [plt.Line2D([], [], color=c, lw=4, label=n) for n, c in SOURCE_COLOURS.items()]
        ax.legend(handles=handles, loc="upper center", ncol=4, fontsize=8, bbox_to_anchor=(0.5, 1.35))
        fig.tight_layout()
        written.append(run_dir / "sources.png")
        _save(fig, written[-1])

    rows = "".join(
        f"<tr><td>{v}</td><td>{_fmt(result[v]['median_error_m'])}</td><td>{_fmt(result[v]['p95_error_m'])}</td>"
        f"<td>{_fmt(result[v]['max_error_m'])}</td><td>{result[v]['fix_share']:.1%}</td>"
        f"<td>{_fmt(result[v].get('error_over_accuracy_median'))}</td>"
        f"<td>{_pct(result[v].get('beyond_2x_accuracy_share'))}</td>"
        f"<td>{_fmt(result[v].get('speed_error_over_accuracy_median'))}</td>"
        f"<td>{_pct(result[v].get('speed_beyond_2x_accuracy_share'))}</td>"
        f"<td>{'ok' if result['conformance'][v] else 'FAIL'}</td></tr>"
        for v in VEHICLES if v in result)
    viol = "".join(f"<li>{html.escape(v)}: {html.escape(x)}</li>" for v in VEHICLES
                   for x in result.get("violations", {}).get(v, []))
    checks = "".join(f"<tr><td>{html.escape(c)}</td><td>{html.escape(got)}</td><td>{html.escape(lim)}</td>"
                     f"<td class='{'ok' if ok else 'bad'}'>{'met' if ok else 'BROKEN'}</td></tr>"
                     for c, got, lim, ok in threshold_rows(result, run.get("thresholds", {})))
    pauses = "".join(f"<li>{html.escape(line)}</li>" for line in pause_lines(result, denied))
    fw = "".join(f"<li>{html.escape(line)}</li>" for line in autopilot_lines(result))
    imgs = "".join(f'<h2>{_TITLES.get(p.stem, p.stem)}</h2><img src="{p.name}" alt="{p.stem}">' for p in written)
    extra = run.get("notes", [])
    scen = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>"
                   for k, v in run.get("scenario", {}).items())
    denied_txt = ", ".join(f"{a:g}-{b:g} s" for a, b in denied) or "none"
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>scenefix run report</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:auto;padding:0 1em;color:#222}}
td,th{{padding:3px 10px;text-align:right;border-bottom:1px solid #ddd}} table{{border-collapse:collapse}}
th{{background:#f4f4f4}} .ok{{color:#1a7f37;font-weight:bold}} .bad{{color:#c00;font-weight:bold}}
img{{max-width:100%;border:1px solid #eee}} .note{{color:#555;font-size:90%}}</style>
</head><body><h1>scenefix run report</h1>
<p>Evaluated {t0:g}-{t1:g} s of scenario time. UAV GPS denied: {denied_txt}. Errors are those of what each
autopilot received (GPS_INPUT at fix_type 3, or vision estimates), at arrival, against the simulator's truth.</p>
<h2>Scenario</h2><table>{scen}</table>
<h2>Accuracy</h2>
<table><tr><th>vehicle</th><th>median m</th><th>p95 m</th><th>max m</th><th>time with a fix</th>
<th>error / claimed accuracy, median</th><th>beyond 2x the claim</th>
<th>velocity error / claimed speed accuracy, median</th><th>velocity beyond 2x</th><th>stream conformance</th></tr>
{rows}</table>
<p class="note">A consistent estimator has an error / claimed accuracy median of about 0.83 and about 2 % of its
fixes beyond 2x its claim; larger means the accuracy sent to the autopilot is too optimistic.</p>
<h2>Thresholds</h2><table><tr><th>check</th><th>measured</th><th>limit</th><th></th></tr>{checks}</table>
{"<h2>Conformance violations</h2><ul>" + viol + "</ul>" if viol else ""}
{"<h2>The autopilot's EKF</h2><ul>" + fw + "</ul>" if fw else ""}
{"<h2>Pauses in the streams</h2><ul>" + pauses + "</ul>" if pauses else ""}
{"<ul>" + "".join(f"<li>{html.escape(str(n))}</li>" for n in extra) + "</ul>" if extra else ""}
{imgs}</body></html>"""
    written.append(run_dir / "report.html")
    written[-1].write_text(page)
    return written


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def _pct(x) -> str:
    return "-" if x is None else f"{x:.1%}"


_TITLES = {"map": "Map", "errors": "Error over time", "gimbal": "Gimbal: the ground vehicle's distance from the image "
           "centre", "sources": "Who positioned whom", "ardupilot": "The autopilot's own track"}


def threshold_rows(result: dict, thresholds: dict) -> list[tuple[str, str, str, bool]]:
    """(check, measured, limit, met) for every threshold of the run (what ``broken_thresholds`` tests)."""
    broken = set(result.get("thresholds_broken", []))
    rows = []
    for vehicle, limits in thresholds.items():
        if vehicle == "conformance":
            if limits:
                for v, ok in result.get("conformance", {}).items():
                    rows.append((f"{v} stream conformance", "ok" if ok else "violations", "conforms", bool(ok)))
            continue
        got = result.get(vehicle, {})
        for key, limit in limits.items():
            value = got.get(key)
            rel = ">=" if key == "fix_share" else "<="
            ok = not any(b.startswith(f"{vehicle}.{key} ") for b in broken) and value is not None
            rows.append((f"{vehicle} {key}", "-" if value is None else f"{value:.3g}", f"{rel} {limit:g}", ok))
    return rows


def pause_lines(result: dict, denied_windows_s) -> list[str]:
    """The streams' pauses >= 2 s, each said for what it is: a UAV pause outside its GPS-denied
    windows is the UAV on its own GPS again (scenefix has nothing to send it), not a fault."""
    out = []
    for v, ps in result.get("pauses", {}).items():
        for kind, a, b in ps:
            overlap = sum(max(0.0, min(b, w1) - max(a, w0)) for w0, w1 in denied_windows_s)
            inside = overlap > 0.5 * (b - a)  # most of the pause lies in a GPS-denied window
            why = ("while its GPS was denied: nothing scenefix was sure of" if v == "uav" and inside
                   else "the UAV on its own GPS: nothing to send (expected)" if v == "uav"
                   else "nothing scenefix was sure of")
            out.append(f"{v} {kind}: {a:.1f}-{b:.1f} s, {why}")
    return out
