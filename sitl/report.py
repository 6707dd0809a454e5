"""The run report: PNGs and ``report.html`` from a run folder (see :mod:`sitl.evaluate`).

- ``map.png``: both vehicles' true tracks and what their autopilots received.
- ``errors.png``: horizontal error over time per vehicle.
- ``gimbal.png``: the true target's distance from the UAV image centre (tracking error).
- ``sources.png``: who positioned whom over time (own scene fix / other vehicle / coasting / none).
"""

from __future__ import annotations

import csv
import html
import json
from pathlib import Path

import numpy as np

from sitl.evaluate import VEHICLES, estimates_ne_m, format_table, load_run, read_tlog, read_truth, vehicle_metrics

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
        ax.plot(ne[:, 1], ne[:, 0], color=VEHICLE_COLOURS[v], lw=1.0, alpha=0.5, label=f"{v} truth")
        if v in streams:
            _, p = estimates_ne_m(streams[v], origin)
            if len(p):
                ax.scatter(p[:, 1], p[:, 0], s=3, color=VEHICLE_COLOURS[v], marker="x", label=f"{v} estimate")
    ax.set_xlabel("East (m)")
    ax.set_ylabel("North (m)")
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("truth and what each autopilot received")
    written.append(run_dir / "map.png")
    _save(fig, written[-1])

    fig, ax = plt.subplots(figsize=(9, 3.5))
    for v in VEHICLES:
        if v in streams:
            _, t, err = vehicle_metrics(v, streams[v], origin, truth, t0, t1)
            ax.plot(t, err, ".", ms=2, color=VEHICLE_COLOURS[v], label=v)
    ax.set_xlabel("scenario time (s)")
    ax.set_ylabel("horizontal error (m)")
    ax.set_yscale("symlog", linthresh=1.0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right")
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
        f"<td>{'ok' if result['conformance'][v] else 'FAIL'}</td></tr>"
        for v in VEHICLES if v in result)
    viol = "".join(f"<li>{html.escape(v)}: {html.escape(x)}</li>" for v in VEHICLES
                   for x in result.get("violations", {}).get(v, []))
    broken = "".join(f"<li>{html.escape(b)}</li>" for b in result.get("thresholds_broken", []))
    imgs = "".join(f'<h2>{p.stem}</h2><img src="{p.name}" style="max-width:100%">' for p in written)
    extra = run.get("notes", [])
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>scenefix run report</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:auto}}td,th{{padding:2px 10px;text-align:right}}</style>
</head><body><h1>scenefix run report</h1>
<p>Scenario: <code>{html.escape(json.dumps(run.get("scenario", {})))}</code>; evaluated {t0:g}-{t1:g} s.</p>
<table><tr><th>vehicle</th><th>median m</th><th>p95 m</th><th>max m</th><th>fix share</th><th>conformance</th></tr>
{rows}</table>
<h2>Thresholds</h2>{"<ul>" + broken + "</ul>" if broken else "<p>all thresholds met</p>"}
{"<h2>Conformance violations</h2><ul>" + viol + "</ul>" if viol else ""}
{"<ul>" + "".join(f"<li>{html.escape(str(n))}</li>" for n in extra) + "</ul>" if extra else ""}
<pre>{html.escape(format_table(result))}</pre>
{imgs}</body></html>"""
    written.append(run_dir / "report.html")
    written[-1].write_text(page)
    return written


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.2f}"
