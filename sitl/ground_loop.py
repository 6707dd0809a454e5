"""Closed-loop runs of the real ground process (:class:`ground.app.GroundApp`) against a fake rover
autopilot over real UDP, on one simulated clock, for a ``scenefix-sitl scenario`` folder.

The ground process reads the scenario's D435i frames, depth and IMU through its camera port
(:class:`ground.sources.ScenarioCamera`), recognises scenes in a database built from the
scenario's survey, and sends GPS_INPUT / VISION_POSITION_ESTIMATE to :class:`sitl.fake_rover.FakeRover`
(which records what arrives) and FOLLOW_TARGET to the emulated UAV. :class:`UavEmulator` plays the
UAV companion: CAMERA_TRACKING_GEO_STATUS from the ground vehicle's true position plus realistic
noise (a slowly varying bias and white noise, ~1-2 m) on its own UDP socket, as
:mod:`sitl.closed_loop` plays the ground for the companion. ``ground`` never imports ``sitl``.

``python -m sitl.ground_loop --scenario DIR [--uav-fixes] [--out DIR]`` runs one and prints the
errors; it writes ``ground_loop.png`` (truth vs estimate) and ``ground_loop.json``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from ground.app import GroundApp  # noqa: E402
from ground.config import load_ground_config  # noqa: E402
from ground.sources import ScenarioCamera, ScenarioFaults  # noqa: E402
from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_enu, ned_from_geodetic  # noqa: E402
from shared.mavlink.feed_conformance import check_stream  # noqa: E402
from shared.mavlink.link import SimClock  # noqa: E402
from shared.mavlink.mavlink_decode import CAMERA_TRACKING_STATUS_FLAGS_ACTIVE  # noqa: E402
from sitl.closed_loop import free_udp_port  # noqa: E402
from sitl.fake_rover import FakeRover  # noqa: E402
from sitl.telemetry import BOOT_OFFSET_S, EPOCH_UNIX_US  # noqa: E402


class ScenarioTruth:
    """``truth.csv`` of a scenario: the ground vehicle's ENU position and velocity at 100 Hz."""

    def __init__(self, scenario_dir: str | Path) -> None:
        with (Path(scenario_dir) / "truth.csv").open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        self.t_s = np.array([float(r["t_s"]) for r in rows])
        self.pos_en = np.array([[float(r["ground_e_m"]), float(r["ground_n_m"])] for r in rows])
        self.vel_en = np.array([[float(r["ground_ve_mps"]), float(r["ground_vn_mps"])] for r in rows])
        self.stopped = np.array([int(r["ground_stopped"]) for r in rows])

    def index(self, t_s: float) -> int:
        return int(min(max(np.searchsorted(self.t_s, t_s - 1e-9), 0), len(self.t_s) - 1))


class UavEmulator:
    """The UAV companion's CAMERA_TRACKING_GEO_STATUS at ``rate_hz`` from sysid ``sysid``: the true
    ground position + a Gauss-Markov error (``sigma_m``, correlation ``tau_s``) + white noise
    (``white_m``); ``h_acc`` reported as the DRMS of the two. ``outages_s``: windows with no fix
    (the marker lost). Records the FOLLOW_TARGET it receives."""

    def __init__(self, truth: ScenarioTruth, origin: GeodeticOrigin, port: int, rate_hz: float = 5.0,
                 sigma_m: float = 1.0, white_m: float = 0.7, tau_s: float = 5.0, seed: int = 0, sysid: int = 1,
                 outages_s=()) -> None:
        self.truth, self.origin = truth, origin
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=1)
        self.period_s = 1.0 / rate_hz
        self.sigma_m, self.white_m, self.tau_s = sigma_m, white_m, tau_s
        self.rng = np.random.default_rng([seed, 123])
        self.bias = self.rng.normal(0.0, sigma_m, 2)
        self.t_bias_s = 0.0
        self.outages_s = [tuple(w) for w in outages_s]
        self.next_s = 0.0
        self.sent = 0
        self.fix_errors_m: list[float] = []
        """Horizontal error of every fix sent (m): what the ground is given to be positioned by."""
        self.follow_targets: list = []

    def step(self, t_s: float) -> None:
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                break
            if m.get_type() == "FOLLOW_TARGET":
                self.follow_targets.append((t_s, m.to_dict()))
        if t_s + 1e-9 < self.next_s:
            return
        self.next_s += self.period_s
        if any(a <= t_s < b for a, b in self.outages_s):
            return
        dt = t_s - self.t_bias_s
        a = math.exp(-dt / self.tau_s)
        self.bias = a * self.bias + math.sqrt(1 - a * a) * self.rng.normal(0.0, self.sigma_m, 2)
        self.t_bias_s = t_s
        k = self.truth.index(t_s)
        err_en = self.bias + self.rng.normal(0.0, self.white_m, 2)
        self.fix_errors_m.append(float(np.hypot(*err_en)))
        e, n = self.truth.pos_en[k] + err_en
        lat, lon, alt = geodetic_from_enu([e, n, 0.0], self.origin)
        ve, vn = self.truth.vel_en[k] + self.rng.normal(0.0, 0.3, 2)
        h_acc = math.sqrt(2.0 * (self.sigma_m ** 2 + self.white_m ** 2))
        self.conn.mav.send(self.conn.mav.camera_tracking_geo_status_encode(
            tracking_status=CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, lat=int(round(float(lat) * 1e7)),
            lon=int(round(float(lon) * 1e7)), alt=float(alt),
            h_acc=h_acc, v_acc=1.0, vel_n=float(vn), vel_e=float(ve), vel_d=0.0, vel_acc=0.5, dist=50.0, hdg=0.0,
            hdg_acc=math.pi, camera_device_id=0))
        self.sent += 1

    def close(self) -> None:
        self.conn.close()


@dataclass
class GroundLoopRun:
    app: GroundApp
    rover: FakeRover
    camera: ScenarioCamera
    clock: SimClock
    truth: ScenarioTruth
    origin: GeodeticOrigin
    uav: UavEmulator | None = None
    t_s: float = 0.0
    scene_fix_times_s: list = field(default_factory=list)
    hooks: list = field(default_factory=list)

    def run_until(self, t_end_s: float, dt_s: float = 0.01) -> None:
        last_fix = self.app.estimator.last_scene_fix_s
        while self.t_s < t_end_s - 1e-9:
            self.t_s = round(self.t_s + dt_s, 6)
            self.rover.step(self.t_s)
            self.clock.set(self.t_s)
            for hook in self.hooks:
                hook(self)
            if self.uav is not None:
                self.uav.step(self.t_s)
            self.app.step()
            f = self.app.estimator.last_scene_fix_s
            if f is not None and f != last_fix:
                self.scene_fix_times_s.append(f)
                last_fix = f

    def close(self) -> None:
        self.app.close()
        self.rover.close()
        if self.uav is not None:
            self.uav.close()

    # --- measurements ---------------------------------------------------------------------------
    def gps_input(self) -> list[dict]:
        return self.rover.received["GPS_INPUT"]

    def errors_m(self, kind: str = "GPS_INPUT", min_fix_type: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(t_s, horizontal error m) of every estimate the rover received, against truth."""
        ts, errs = [], []
        for m in self.rover.received[kind]:
            k = self.truth.index(m["t_s"])
            if kind == "GPS_INPUT":
                if m["fix_type"] < min_fix_type:
                    continue
                ned = ned_from_geodetic(m["lat"] * 1e-7, m["lon"] * 1e-7, self.origin.alt_m, self.origin)
                e, n = ned[1], ned[0]
            else:
                n, e = self._vision_en(m)
            te, tn = self.truth.pos_en[k]
            ts.append(m["t_s"])
            errs.append(math.hypot(e - te, n - tn))
        return np.asarray(ts), np.asarray(errs)

    def _vision_en(self, m) -> tuple[float, float]:
        """VISION_POSITION_ESTIMATE is NED from the announced origin."""
        o = self.rover.received["SET_GPS_GLOBAL_ORIGIN"][0]
        vo = GeodeticOrigin(o["latitude"] * 1e-7, o["longitude"] * 1e-7, o["altitude"] * 1e-3)
        lat, lon, _ = geodetic_from_enu([m["y"], m["x"], 0.0], vo)
        ned = ned_from_geodetic(lat, lon, self.origin.alt_m, self.origin)
        return float(ned[0]), float(ned[1])

    def longest_fix_gap(self, t_from_s: float) -> tuple[float, float, float]:
        """(start, end, length s) of the longest stretch without an accepted scene fix after ``t_from_s``."""
        times = [t for t in self.scene_fix_times_s if t >= t_from_s]
        edges = [t_from_s, *times, self.t_s]
        gaps = [(a, b, b - a) for a, b in zip(edges[:-1], edges[1:], strict=True)]
        return max(gaps, key=lambda g: g[2]) if gaps else (t_from_s, self.t_s, self.t_s - t_from_s)

    def conformance(self) -> list[str]:
        return check_stream(self.rover.stream())

    def summary(self) -> dict:
        ts, errs = self.errors_m()
        _, errs3 = self.errors_m(min_fix_type=3)
        fix_types = [m["fix_type"] for m in self.gps_input()]
        c = self.app.estimator.counts
        out = {"duration_s": self.t_s, "gps_input_messages": len(errs),
               "fix_type_counts": {str(k): fix_types.count(k) for k in sorted(set(fix_types))},
               "scene_fixes_accepted": c["scene_accepted"], "scene_fixes_refused": c["scene_rejected"],
               "uav_fixes_accepted": c["uav_accepted"], "uav_fixes_refused": c["uav_rejected"],
               "frames": self.app.counts["frames"], "relocalisations": c["relocalisations"],
               "provisional_starts": c["provisional_starts"], "provisional_restarts": c["provisional_restarts"],
               "confirmed_starts": c["confirmed_starts"],
               "scene_outcomes": dict(self.app.fixer.counts) if self.app.fixer else {}}
        ts3, _ = self.errors_m(min_fix_type=3)
        period_s = 1.0 / self.app.cfg.autopilot.rate_hz
        out["fix3_share"] = float(len(ts3) * period_s / self.t_s) if self.t_s > 0 else 0.0
        if len(ts3):
            out["first_fix3_s"] = float(ts3[0])
            # the overconfidence measure: time spent claiming a 3D fix while more than 3 m off
            out["fix3_over_3m_s"] = float(np.count_nonzero(errs3 > 3.0) * period_s)
            out["max_error_fix3_m"] = float(np.max(errs3))
        if len(errs):
            out.update(first_estimate_s=float(ts[0]), median_error_m=float(np.median(errs)),
                       p95_error_m=float(np.percentile(errs, 95)), max_error_m=float(np.max(errs)))
        if len(errs3):
            out.update(median_error_fix3_m=float(np.median(errs3)), p95_error_fix3_m=float(np.percentile(errs3, 95)))
        if len(ts):
            a, b, length = self.longest_fix_gap(float(ts[0]))
            sel = (ts >= a) & (ts <= b)
            out.update(longest_scene_gap_s=[a, b, length],
                       max_error_in_longest_gap_m=float(np.max(errs[sel])) if sel.any() else None)
        out["conformance_violations"] = self.conformance()
        return out

    def plot(self, path: str | Path, title: str = "") -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        ts, errs = self.errors_m()
        est = []
        for m in self.gps_input():
            ned = ned_from_geodetic(m["lat"] * 1e-7, m["lon"] * 1e-7, self.origin.alt_m, self.origin)
            est.append((ned[1], ned[0], m["fix_type"]))
        est = np.asarray(est) if est else np.zeros((0, 3))
        k1 = self.truth.index(self.t_s)
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 5.5))
        ax1.plot(self.truth.pos_en[:k1, 0], self.truth.pos_en[:k1, 1], "k-", lw=2, label="truth")
        for ft, colour in ((3, "tab:green"), (2, "tab:orange"), (1, "tab:red")):
            sel = est[:, 2] == ft if len(est) else []
            if len(est) and np.any(sel):
                ax1.plot(est[sel, 0], est[sel, 1], ".", ms=2, color=colour, label=f"GPS_INPUT fix_type {ft}")
        ax1.set_xlabel("East (m)")
        ax1.set_ylabel("North (m)")
        ax1.axis("equal")
        ax1.legend(loc="best", fontsize=8)
        ax1.set_title("truth vs estimate (what the rover received)")
        ax2.plot(ts, errs, "-", lw=1)
        for t in self.scene_fix_times_s:
            ax2.axvline(t, color="tab:green", alpha=0.25, lw=0.8)
        ax2.set_xlabel("t (s)")
        ax2.set_ylabel("horizontal error (m)")
        ax2.set_title("error; green lines = scene fixes fused")
        if len(errs):
            ax2.set_ylim(0, max(5.0, float(np.percentile(errs, 99)) * 1.1))
        fig.suptitle(title)
        fig.tight_layout()
        fig.savefig(path, dpi=110, metadata={"Software": None})
        plt.close(fig)


def start_ground_loop(scenario_dir: str | Path, database: str | Path | None, overrides=(), uav_fixes: bool = False,
                      uav_sigma_m: float = 1.0, uav_white_m: float = 0.7, uav_rate_hz: float = 5.0,
                      uav_outages_s=(), faults: ScenarioFaults | None = None, rover_down_s=(),
                      mode: str = "gps_input", seed: int = 0, recogniser=None) -> GroundLoopRun:
    """Build the fake rover, the UAV emulator (``uav_fixes``), the scenario camera and the real
    ground process (config defaults for the scenario + ``overrides``)."""
    root = Path(scenario_dir)
    world = json.loads((root / "world.json").read_text())
    o = world["origin"]
    origin = GeodeticOrigin(o["lat_deg"], o["lon_deg"], o["alt_m"])
    rover = FakeRover(down_windows_s=rover_down_s)
    partner_port = free_udp_port()
    base = [f'autopilot.connection="udpout:127.0.0.1:{rover.port}"', 'camera.source="external"',
            f'autopilot.mode="{mode}"', f"vehicle.ground_alt_amsl_m={float(o['alt_m'])!r}",
            f'partner.connection="udpin:127.0.0.1:{partner_port}"']
    if database:
        base.append(f'scene.database="{Path(database).as_posix()}"')
    manifest = root / "survey" / "manifest.csv"
    if manifest.is_file():
        base.append(f'scene.reference_poses="{manifest.as_posix()}"')
    cfg = load_ground_config(None, base + list(overrides))
    clock = SimClock(t0_unix_s=EPOCH_UNIX_US * 1e-6, t0_monotonic_s=0.0)
    camera = ScenarioCamera(root, clock, t0_s=0.0, faults=faults or ScenarioFaults())
    app = GroundApp(cfg, clock, camera, recogniser=recogniser)
    truth = ScenarioTruth(root)
    uav = UavEmulator(truth, origin, partner_port, uav_rate_hz, uav_sigma_m, uav_white_m, seed=seed,
                      outages_s=uav_outages_s) if uav_fixes else None
    return GroundLoopRun(app, rover, camera, clock, truth, origin, uav)


def ensure_database(scenario_dir: str | Path, out: str | Path | None = None, progress: bool = True) -> Path:
    """The scene database of a scenario's survey (built once, next to it by default; ``progress``:
    the build's progress bar). The build's summary goes to stderr: the harnesses' ``--json`` prints one
    object on stdout (``scenefix-sitl ardupilot --firmware-flown --json`` had the database table before it)."""
    import contextlib

    root = Path(scenario_dir)
    db = Path(out) if out else root / "scenes.sqlite"
    if not db.is_file():
        from shared.scenedb.cli import main as db_main

        with contextlib.redirect_stdout(sys.stderr):
            rc = db_main(["build", "--manifest", str(root / "survey" / "manifest.csv"), "--out", str(db),
                          "--images-root", str(root / "survey"), *([] if progress else ["--quiet"])])
        if rc:
            raise RuntimeError(f"scenefix-db build failed ({rc})")
    return db


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl.ground_loop", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", required=True, help="a scenefix-sitl scenario folder")
    p.add_argument("--db", default=None, help="scene database (default: built from the survey into the folder)")
    p.add_argument("--uav-fixes", action="store_true", help="emulate the UAV's CAMERA_TRACKING_GEO_STATUS")
    p.add_argument("--uav-sigma-m", type=float, default=1.0)
    p.add_argument("--mode", default="gps_input", choices=("gps_input", "vision", "odometry"))
    p.add_argument("--duration-s", type=float, default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="the folder (created) for ground_loop.png / ground_loop.json")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    import logging

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    db = Path(args.db) if args.db else ensure_database(args.scenario)
    run = start_ground_loop(args.scenario, db, args.overrides, args.uav_fixes, args.uav_sigma_m, mode=args.mode)
    try:
        duration = args.duration_s or run.camera.duration_s
        run.run_until(duration)
        summary = run.summary()
        if args.mode != "gps_input":
            _, ev = run.errors_m("VISION_POSITION_ESTIMATE" if args.mode == "vision" else "ODOMETRY")
            summary["vision_median_error_m"] = float(np.median(ev)) if len(ev) else None
        summary["boot_offset_s"] = BOOT_OFFSET_S
        print(json.dumps(summary, indent=1))
        if args.out:
            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            (out / "ground_loop.json").write_text(json.dumps(summary, indent=1))
            ts, errs = run.errors_m()
            g = run.gps_input()
            with (out / "ground_loop_series.csv").open("w") as fh:
                fh.write("t_s,fix_type,horiz_accuracy_m,error_m\n")
                for t, m, err in zip(ts, g, errs, strict=True):
                    fh.write(f"{t:.2f},{m['fix_type']},{m['horiz_accuracy']:.2f},{err:.2f}\n")
            run.plot(out / "ground_loop.png", f"{Path(args.scenario).name}: uav_fixes={args.uav_fixes}")
    finally:
        run.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
