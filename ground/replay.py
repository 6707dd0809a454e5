"""``scenefix-ground --frames DIR``: the whole ground pipeline on a folder of photos (a survey walk
with a phone), with no autopilot connected, and a record of what it would have sent.

The photos (:class:`ground.sources.FolderCamera`: name order, ``timestamps.csv`` / EXIF / a fixed
rate, no depth, no IMU) go through the real :class:`ground.app.GroundApp` (detector -> scene
recogniser -> camera position -> estimator -> autopilot feed) on a simulated clock: each photo at
its own time, the outputs at ``autopilot.rate_hz`` in between, as fast as the machine computes
(the result does not depend on how fast that is). The autopilot link is a :class:`RecordingLink`:

- ``OUT/autopilot.tlog``: every message the autopilot would have received (MAVLink 2, as a
  ground station's telemetry log: open it with MAVExplorer / pymavlink);
- ``OUT/positions.jsonl``: one JSON line per position message (GPS_INPUT, VISION_POSITION_ESTIMATE,
  ODOMETRY, SET_GPS_GLOBAL_ORIGIN) with its fields, plus ``lat_deg`` / ``lon_deg`` for GPS_INPUT;
- ``OUT/frames.jsonl``: one line per photo: its time, what the scene stage made of it (``fix_photo``
  or ``fix`` with the fix's position and sigma, or why not: ``no_scene:<recogniser reason>``,
  ``unreadable``; ``"fix"`` true or false, as ``scenefix-db locate --json`` says it), and the
  position sent after it (or null);
- ``OUT/summary.json``: the counts that are printed at the end.

Nothing is sent anywhere; the UAV link is off (a walk has no partner).
"""

from __future__ import annotations

import json
import logging
import struct
from collections import Counter
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from ground.sources import open_folder_camera
from shared.geometry.accuracy import horizontal_accuracy_m
from shared.geometry.geodesy import geodetic_from_ned
from shared.mavlink.link import MAV_AUTOPILOT_INVALID, MAV_STATE_ACTIVE, MAV_TYPE_ONBOARD_CONTROLLER, SimClock

log = logging.getLogger(__name__)

POSITION_MESSAGES = ("GPS_INPUT", "VISION_POSITION_ESTIMATE", "ODOMETRY", "SET_GPS_GLOBAL_ORIGIN")


def _json_value(v):
    if isinstance(v, bytes | bytearray):
        return v.decode("utf-8", "replace").rstrip("\x00")
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, list | tuple):
        return [_json_value(x) for x in v]
    return v


class RecordingLink:
    """The autopilot link of a dry run: every message is encoded as the real link would (a field
    out of range fails here too), written with its time to ``OUT/autopilot.tlog``, and the position
    messages also to ``OUT/positions.jsonl``; nothing is received (``poll`` is empty)."""

    def __init__(self, out_dir: Path, clock, source_system: int, source_component: int) -> None:
        self.clock = clock
        self.mav = mavlink2.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        self.tlog_path = out_dir / "autopilot.tlog"
        self.positions_path = out_dir / "positions.jsonl"
        self._tlog = self.tlog_path.open("wb")
        self._positions = self.positions_path.open("w")
        self.sent: Counter = Counter()
        self.peers: dict = {}
        self.rejected: Counter = Counter()
        self.last_gps_input: dict | None = None

    def poll(self, max_messages: int = 200) -> list:  # noqa: ARG002 - nobody is there to answer
        return []

    def send(self, msg_name: str, **fields) -> None:
        msg = getattr(self.mav, f"{msg_name.lower()}_encode")(**fields)
        t_unix_s = self.clock.unix_s()
        self._tlog.write(struct.pack(">Q", int(round(t_unix_s * 1e6))) + msg.pack(self.mav))
        name = msg_name.upper()
        self.sent[name] += 1
        if name in POSITION_MESSAGES:
            rec = {"t_s": round(self.clock.monotonic_s(), 6), "msg": name}
            rec.update({k: _json_value(v) for k, v in fields.items()})
            if name == "GPS_INPUT":
                rec["lat_deg"], rec["lon_deg"] = fields["lat"] * 1e-7, fields["lon"] * 1e-7
                self.last_gps_input = rec
            self._positions.write(json.dumps(rec) + "\n")

    def send_heartbeat(self) -> None:
        self.send("HEARTBEAT", type=MAV_TYPE_ONBOARD_CONTROLLER, autopilot=MAV_AUTOPILOT_INVALID, base_mode=0,
                  custom_mode=0, system_status=MAV_STATE_ACTIVE)

    def heartbeat_age_s(self, sysid: int, compid: int) -> None:  # noqa: ARG002
        return None

    def close(self) -> None:
        for fh in (self._tlog, self._positions):
            if not fh.closed:
                fh.close()


def _sent_record(app, now_s: float) -> dict | None:
    """The position published at ``now_s`` (None when nothing went out then)."""
    if not app.published or abs(app.published[-1][0] - now_s) > 1e-9:
        return None
    est = app.published[-1][1]
    h_acc = horizontal_accuracy_m(est.cov_pos_ned_m2)
    return {"lat_deg": est.lat_deg, "lon_deg": est.lon_deg, "h_acc_m": round(h_acc, 3),
            "fix_type": int(est.health.value), "health": est.health.name.lower()}


def _fix_record(app, outcome) -> dict:
    fix = outcome.fix
    rec = {"fix": fix is not None, "reason": outcome.reason}
    if fix is not None and app.estimator.origin is not None:
        lat, lon, _ = geodetic_from_ned(np.array([fix.pos_ne_m[0], fix.pos_ne_m[1], 0.0]), app.estimator.origin)
        rec.update(fix_lat_deg=float(lat), fix_lon_deg=float(lon), fix_method=fix.method, scene_id=fix.scene_id,
                   reference_image=fix.reference_image,
                   fix_sigma_m=round(horizontal_accuracy_m(fix.cov_ne_m2), 3))
    return rec


def run_frames(cfg, out_dir: str | Path, recogniser=None, detector=None) -> dict:
    """Play ``cfg.camera.frames_dir`` through the ground process (see the module notes); write
    ``out_dir`` and return the summary. ``recogniser`` / ``detector`` may be injected (tests)."""
    from ground.app import GroundApp

    if recogniser is None and not cfg.scene.database:
        raise ValueError("--frames needs a scene database: --db DB.sqlite or scene.database in the config")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    clock = SimClock()
    camera = open_folder_camera(cfg.camera, clock, t0_s=0.0)
    ap = cfg.autopilot
    sink = RecordingLink(out, clock, ap.source_system, ap.source_component)
    app = None
    reasons: Counter = Counter()
    records = 0
    try:
        app = GroundApp(cfg, clock=clock, camera=camera, autopilot_link=sink, recogniser=recogniser,
                        detector=detector)
        # the photos' own spacing is not a stalled camera
        gaps_s = [b - a for a, b in zip(camera.times_s, camera.times_s[1:], strict=False)]
        app.camera.stall_timeout_s = max([app.camera.stall_timeout_s] + [g + 1.0 for g in gaps_s])
        period_s = 1.0 / ap.rate_hz
        n_skipped = 0
        with (out / "frames.jsonl").open("w") as frames_fh:
            tail = 0  # output steps after the last photo, so that what it gave is sent
            while tail < 2:
                frames_before, outcome_before = app.counts["frames"], app.last_outcome
                errors_before = app.counts["vision_errors"]
                app.step()
                now_s = clock.monotonic_s()
                for name, t_s, why in camera.skipped[n_skipped:]:
                    frames_fh.write(json.dumps({"image": name, "t_s": t_s, "fix": False, "reason": why,
                                                "sent": None}) + "\n")
                    reasons[why] += 1
                    records += 1
                n_skipped = len(camera.skipped)
                if app.counts["frames"] > frames_before:
                    rec = {"image": camera.last_image, "t_s": camera.times_s[camera.next_index - 1]}
                    if app.last_outcome is not outcome_before:
                        rec.update(_fix_record(app, app.last_outcome))
                    else:
                        rec["fix"] = False
                        rec["reason"] = "vision_error" if app.counts["vision_errors"] > errors_before \
                            else "not_matched (scene.every_n_frames)"
                    rec["sent"] = _sent_record(app, now_s)
                    reasons[rec["reason"]] += 1
                    frames_fh.write(json.dumps(rec) + "\n")
                    records += 1
                if camera.finished():
                    tail += 1
                clock.advance(period_s)
    finally:
        if app is not None:
            app.close()
        sink.close()
    health = Counter()
    with sink.positions_path.open() as fh:
        for line in fh:
            rec = json.loads(line)
            if rec["msg"] == "GPS_INPUT":
                health[{3: "3d_fix", 2: "2d_fix"}.get(rec["fix_type"], "no_fix")] += 1
    summary = {
        "frames_dir": str(cfg.camera.frames_dir), "photos": len(camera.photos), "times": camera.time_source,
        "frames_processed": app.counts["frames"], "unreadable": len(camera.skipped), "records": records,
        "scene_fixes": sum(n for r, n in reasons.items() if r.startswith("fix")),
        "reasons": dict(sorted(reasons.items())), "fused_scene_fixes": app.estimator.counts["scene_accepted"],
        "estimator_started": app.estimator.initialised,
        "position_messages": {k: v for k, v in sink.sent.items() if k in POSITION_MESSAGES},
        "gps_input_by_fix_type": dict(sorted(health.items())),
        "last_sent": sink.last_gps_input and {k: sink.last_gps_input[k] for k in ("t_s", "lat_deg", "lon_deg",
                                                                                  "fix_type", "horiz_accuracy")},
        "out": {"frames": str(out / "frames.jsonl"), "positions": str(sink.positions_path),
                "tlog": str(sink.tlog_path)},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def summary_lines(s: dict) -> list[str]:
    """The summary as printed at the end of a ``--frames`` run."""
    reasons = ", ".join(f"{r} {n}" for r, n in s["reasons"].items()) or "-"
    sent = ", ".join(f"{k} {v}" for k, v in s["position_messages"].items()) or "nothing"
    by_fix = ", ".join(f"{k} {v}" for k, v in s["gps_input_by_fix_type"].items())
    lines = [f"photos: {s['photos']} in {s['frames_dir']} (times: {s['times']}); processed {s['frames_processed']}, "
             f"unreadable {s['unreadable']}",
             f"scene fixes: {s['scene_fixes']} ({s['fused_scene_fixes']} fused by the running estimator); "
             f"per photo: {reasons}",
             f"would have sent the autopilot: {sent}" + (f" (GPS_INPUT: {by_fix})" if by_fix else ""),
             ]
    last = s["last_sent"]
    if last:
        lines.append(f"last GPS_INPUT: {last['lat_deg']:.7f}, {last['lon_deg']:.7f}, fix_type {last['fix_type']}, "
                     f"horiz_accuracy {last['horiz_accuracy']:.1f} m")
    elif not s["estimator_started"]:
        lines.append("no position sent: the estimator never started (it needs two agreeing scene fixes)")
    lines.append(f"records: {s['out']['frames']}, {s['out']['positions']}, {s['out']['tlog']}")
    return lines
