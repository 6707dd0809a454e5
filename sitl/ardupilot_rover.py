"""The real ArduRover 4.7 firmware driving itself on scenefix-ground's position (``scenefix-sitl
ardupilot --firmware-flown``, :func:`run_rover_flown`).

*Firmware-flown*: SITL's own rover physics (``--model rover``) and the firmware's own controllers
drive; the harness is the ground station (serial 0). The rover has no GPS receiver at all: GPS1 is
scenefix (``params/rover.parm`` + ``gps-input.parm``, GPS1_TYPE 14, EK3_SRC1 = GPS), as on a ground
robot that must work where GPS never was. The run:

1. **boot**: the firmware runs ``min_boot_s`` standing at the route's first stop (EKF3 learns its
   gyro biases: it uses a GPS only then), fast (``boot_speedup``), nothing rendered;
2. **stand**: the real :class:`ground.app.GroundApp` starts (its own threads, as
   ``scenefix-ground`` runs: :meth:`~ground.app.GroundApp.run`), wired to serial 1 over TCP as to the
   rover's telemetry port; the camera head sweeps left and right as at every stop of the
   scenario's route (:func:`sitl.trajectory.pan_sweep`) until EKF3 accepts our position (flags bit
   16 set, bit 128 clear);
3. **drive**: the route as an AUTO mission (:class:`MissionUpload`, during the boot): a NAV_WAYPOINT
   every ``point_spacing_m`` along the scenario's lane (2 m right of the centreline, corners on 6 m
   arcs: :class:`sitl.trajectory.RoutePath`) to the next stop, which holds ``dwell_s`` while the head
   sweeps; ``legs`` stops in all. AUTO, armed; the run ends when the rover comes to rest at the last.

The ground unit's D435i is :class:`FirmwareGroundCamera`: frames rendered (colour and the D435 depth
model, :mod:`sitl.render`) at the pose the firmware's physics reports (SIM_STATE: position, attitude;
the head ``CAMERA_HEIGHT_M`` up and yawed by its pan) on the firmware's clock, with the IMU samples
since the previous frame (200 Hz): SIM_STATE's specific force and body rates (50 Hz, held) turned
into the head's axes with the head's own pan rate, plus the scenario's IMU model
(:class:`sitl.imu.ImuNoise`: constant biases, white noise). So what the ground unit sees and feels
follows where the firmware drove. The UAV's cross fixes (``uav_fixes``) are
:class:`sitl.ground_loop.UavEmulator` on the partner link, on SIM_STATE's truth.

The clock is the copter's (:mod:`sitl.ardupilot_copter`): SITL runs on its own, at most
``vision_speedup`` times real time once the camera runs, lowered by
:class:`~sitl.ardupilot_copter.Pacer` while the harness lags or the ground process leaves a frame
unread (``camera.missed``); the ground process is on a
:class:`~shared.mavlink.link.SimClock` set to the firmware's boot time (ATTITUDE at 50 Hz), and SITL's
RTC starts at the run's epoch (``--start-time``), so ``evaluate`` compares on one timeline. What the
machine's load changes is the wall time; how many frames the ground unit gets per simulated second
(``summary.frames_per_s``) only as far as the Pacer's floor (0.1) allows.

The run folder is a ``scenefix-sitl evaluate`` folder: ``scenario/`` (``world.json``, the survey, the
scene database, and a ``truth.csv`` whose ground vehicle is SIM_STATE; no UAV flies: its columns
repeat the ground vehicle 40 m up), ``ground_autopilot.tlog`` (what the ground process sent the
firmware), ``ground_ardupilot.tlog`` (what the firmware reported), ``ground_sitl.log``, ``run.json``
with an ``ardupilot.ground`` section (the drive's events and :func:`drive_metrics`); the evaluation
window starts when the ground process starts.
"""

from __future__ import annotations

import logging
import math
import os
import re
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from shared.geometry.validation import require_finite, require_positive  # noqa: E402
from sitl.ardupilot import (  # noqa: E402
    DEFAULT_BIN,
    ENV_BIN,
    FEED_PARAMS,
    MONITOR_SYSID,
    ROVER_SYSID,
    ArduPilotSitl,
    RecordingMavLink,
    TlogWriter,
    close_run,
    connect_tcp,
    ekf_accepts,
    find_ardupilot_bin,
    finish_run,
    rover_defaults,
)
from sitl.ardupilot_copter import MONITOR_TYPES, CopterMonitor, Pacer, missed_slots  # noqa: E402

log = logging.getLogger(__name__)
M = mavutil.mavlink

ROVER_MODE_AUTO = 10
IMU_RATE_HZ = 200.0
"""The ground unit's IMU samples per second (the scenario's D435i: 200 Hz), from SIM_STATE's 50 Hz."""
ROVER_FLOWN_PARAMS = {
    **FEED_PARAMS,
    "SYSID_THISMAV": ROVER_SYSID,  # the ground config's autopilot.target_system
    "SIM_RATE_HZ": 200,  # physics steps/s (default 1200; the rover loop runs at 50 Hz)
    "WP_SPEED": 4.0,  # the scenario's cruise speed (sitl.trajectory.CRUISE_MPS), m/s
    # the harness's truth: SIM_STATE and ATTITUDE at 50 Hz ("Requested rate ... too fast. Increase
    # SCHED_LOOP_RATE" at Rover's default 50 Hz loop, measured); the rover's controllers are rate-independent
    "SCHED_LOOP_RATE": 100,
}
MONITOR_STREAMS_HZ = {30: 50.0, 108: 50.0, 33: 10.0, 193: 10.0, 24: 5.0}
"""The monitor's streams (message id: Hz): ATTITUDE (the clock), SIM_STATE (the truth and the IMU),
GLOBAL_POSITION_INT, EKF_STATUS_REPORT, GPS_RAW_INT (GPS1 = our echo)."""
MISSION_TYPES = ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK", "MISSION_ITEM_REACHED", "MISSION_CURRENT")


MISSION_RETRIES = 3
"""Mission uploads :class:`MissionUpload` starts again after the firmware ended one out of sequence."""


class MissionUpload:
    """The route as an AUTO mission, uploaded the way a ground station does (MISSION_COUNT, then each
    MISSION_ITEM_INT the firmware asks for with MISSION_REQUEST_INT, until its MISSION_ACK): item 0 is
    home (ArduPilot keeps its own), then NAV_WAYPOINTs (``items``: (lat_deg, lon_deg, hold_s); Rover
    waits ``hold_s`` at one, passes the others at speed). Fed every monitor message (:meth:`take`);
    :meth:`tick` sends the count again while the firmware has asked for nothing. An upload the
    firmware ends as out of sequence or cancelled is started again, as a ground station does, up to
    :data:`MISSION_RETRIES` times (a pair run's, 2026-12-21, the machine busy and the firmware at
    SIM_SPEEDUP 10: MISSION_ACK 13, MAV_MISSION_INVALID_SEQUENCE, and the run ended)."""

    def __init__(self, monitor: CopterMonitor, items: list) -> None:
        self.monitor, self.items = monitor, list(items)
        self.accepted: bool | None = None  # None: under way; then the MISSION_ACK's verdict
        self.result: int | None = None
        self.retries = 0
        self.reached: list[tuple[float, int]] = []  # (t_s, seq) per MISSION_ITEM_REACHED
        self._asked_wall = -math.inf
        self._requested = False

    def tick(self, wall_s: float) -> None:
        if self.accepted is None and not self._requested and wall_s - self._asked_wall > 2.0:
            self._asked_wall = wall_s
            self.monitor.conn.mav.mission_count_send(self.monitor.sysid, 1, len(self.items) + 1, 0)

    def take(self, m, t_s: float) -> None:
        kind = m.get_type()
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and self.accepted is None:
            self._requested = True
            seq = int(m.seq)
            if seq == 0:
                s = self.monitor.state.sim or {"lat_deg": 0.0, "lon_deg": 0.0}
                lat, lon, hold = s["lat_deg"], s["lon_deg"], 0.0
            elif seq <= len(self.items):
                lat, lon, hold = self.items[seq - 1]
            else:
                return
            self.monitor.conn.mav.mission_item_int_send(
                self.monitor.sysid, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 0, 1,
                float(hold), 0.0, 0.0, 0.0, int(round(lat * 1e7)), int(round(lon * 1e7)), 0.0, 0)
        elif kind == "MISSION_ACK" and self.accepted is None and self._requested:
            self.result = int(m.type)
            if self.result in (M.MAV_MISSION_INVALID_SEQUENCE, M.MAV_MISSION_OPERATION_CANCELLED) \
                    and self.retries < MISSION_RETRIES:
                self.retries += 1
                self._requested = False  # tick() sends the count again
                self._asked_wall = -math.inf
                log.warning("the firmware ended the mission upload (MISSION_ACK %d): uploading it again (%d of %d)",
                            self.result, self.retries, MISSION_RETRIES)
                return
            self.accepted = self.result == M.MAV_MISSION_ACCEPTED
        elif kind == "MISSION_ITEM_REACHED":
            self.reached.append((t_s, int(m.seq)))


@dataclass
class RoverDrive:
    """What the ground station asks of the rover (SI units)."""

    legs: int = 2
    """Stops driven to after the acceptance (the route's next ones)."""
    dwell_s: float = 7.0
    """At each stop (and while standing for the acceptance): the head's sweep, as the scenario's."""
    point_spacing_m: float = 5.0
    """The mission's waypoints along the lane, at most this far apart (the corners' arcs)."""
    min_boot_s: float = 30.0
    boot_speedup: float = 10.0
    vision_speedup: float = 1.0
    """SIM_SPEEDUP once the camera runs, at most (:class:`~sitl.ardupilot_copter.Pacer` lowers it)."""
    max_step_s: float = 0.25
    """The Pacer's limit: firmware time one harness loop may let pass (the ground process sends
    GPS_INPUT at 10 Hz; AP_GPS calls a MAVLink GPS unhealthy when its updates average over 245 ms)."""
    accept_timeout_s: float = 90.0
    """Standing: give up when EKF3 has not accepted our position after this long (firmware s)."""
    min_stand_s: float = 0.0
    """Standing: arm no sooner than this after the ground process's start (firmware s), however soon EKF3
    accepts: a rover that stands long in front of its start's scene (a slow start, an operator's wait)."""
    leg_timeout_s: float = 90.0
    wall_timeout_s: float = 900.0
    """The whole run, in wall-clock seconds (a harness that stalls ends instead of hanging)."""
    stop_after: str = "route"
    """``route`` (the whole drive) or ``accepted`` (end once EKF3 accepts our position, standing)."""

    def __post_init__(self) -> None:
        if not (isinstance(self.legs, int) and self.legs >= 1):
            raise ValueError(f"legs must be an integer >= 1, got {self.legs!r}")
        if not (self.dwell_s > 0 and float(self.dwell_s).is_integer()):
            raise ValueError(f"dwell_s must be a whole number of seconds > 0 (Rover's hold time), got {self.dwell_s!r}")
        require_positive(point_spacing_m=self.point_spacing_m, vision_speedup=self.vision_speedup,
                         boot_speedup=self.boot_speedup, max_step_s=self.max_step_s,
                         accept_timeout_s=self.accept_timeout_s, leg_timeout_s=self.leg_timeout_s,
                         wall_timeout_s=self.wall_timeout_s)
        require_finite(min_boot_s=self.min_boot_s, min_stand_s=self.min_stand_s)
        if self.min_boot_s < 0:
            raise ValueError(f"min_boot_s must be >= 0, got {self.min_boot_s!r}")
        if self.min_stand_s < 0:
            raise ValueError(f"min_stand_s must be >= 0, got {self.min_stand_s!r}")
        if self.stop_after not in ("route", "accepted"):
            raise ValueError(f"stop_after must be 'route' or 'accepted', got {self.stop_after!r}")


class CameraHead:
    """The ground unit's pan head: a sweep (:func:`sitl.trajectory.pan_sweep`) over ``dwell_s`` from
    each :meth:`sweep` start, straight ahead otherwise."""

    def __init__(self, dwell_s: float) -> None:
        self.dwell_s = float(dwell_s)
        self.starts_s: list[float] = []

    def sweep(self, t0_s: float) -> None:
        self.starts_s.append(float(t0_s))

    def busy(self, t_s: float) -> bool:
        return bool(self.starts_s) and t_s < self.starts_s[-1] + self.dwell_s

    def pan(self, t_s: float) -> tuple[float, float]:
        """(pan rad, pan rate rad/s) at ``t_s``; positive = clockwise seen from above (right)."""
        from sitl.trajectory import pan_sweep

        for t0 in reversed(self.starts_s):
            if t0 <= t_s < t0 + self.dwell_s:
                p, dpdu = pan_sweep((t_s - t0) / self.dwell_s)
                return float(p), float(dpdu) / self.dwell_s
            if t0 <= t_s:
                break
        return 0.0, 0.0


def head_imu(f_body_mps2, omega_body_rad_s, pan_rad: float, pan_rate_rad_s: float) -> tuple:
    """The vehicle's specific force and rates (FRD body) in the head's FRD axes: the head is the body
    turned by ``pan_rad`` about its z axis (down), turning at ``pan_rate_rad_s`` relative to it."""
    c, s = math.cos(pan_rad), math.sin(pan_rad)
    fx, fy, fz = (float(v) for v in f_body_mps2)
    wx, wy, wz = (float(v) for v in omega_body_rad_s)
    return ((c * fx + s * fy, -s * fx + c * fy, fz), (c * wx + s * wy, -s * wx + c * wy, wz + pan_rate_rad_s))


class FirmwareGroundCamera:
    """The ground unit's D435i port (see the module notes): :meth:`push_imu` takes every SIM_STATE
    (the monitor's callback), :meth:`read` blocks (as a camera) until a frame is due on the firmware's
    clock, renders it and hands over the IMU samples up to it. ``enabled`` False: no frames."""

    connected = True

    def __init__(self, monitor: CopterMonitor, assets, origin, head: CameraHead, fps: float = 5.0, seed: int = 0,
                 lighting: str = "light") -> None:
        from sitl.imu import ImuNoise

        self.monitor, self.assets, self.origin, self.head = monitor, assets, origin, head
        self.period_s = 1.0 / fps
        self.seed, self.lighting = int(seed), lighting
        self.noise = ImuNoise()
        self.rng = np.random.default_rng([self.seed, 21])
        self.accel_bias = self.rng.normal(0.0, self.noise.accel_bias_sigma_mps2, 3)
        self.gyro_bias = self.rng.normal(0.0, self.noise.gyro_bias_sigma_rad_s, 3)
        self.samples: deque = deque()
        self._last_imu_t = -math.inf
        self._last_sim: dict | None = None
        self._lock = threading.Lock()  # push_imu: the harness's thread; read: the ground's vision thread
        self.next_s = 0.0
        self.enabled = False
        self.rendered = 0
        self.missed = 0
        """Frame slots let pass unread (:func:`~sitl.ardupilot_copter.missed_slots`): the process lagged."""
        self.imu_samples = 0
        self.closed = False

    def push_imu(self, t_s: float, sim: dict) -> None:
        """SIM_STATE at ``t_s``: the IMU's samples up to it (a repeated time, a second SIM_STATE before
        the next ATTITUDE, adds none: the IMU's clock never stands still)."""
        with self._lock:
            self._emit_until(t_s, sim)

    def _emit_until(self, t_s: float, sim: dict | None) -> None:
        """Samples at :data:`IMU_RATE_HZ` from the last one to ``t_s``: the vehicle's specific force and
        rates of ``sim`` (held since the previous SIM_STATE), the head's pan and pan rate at each
        sample's own time. The head turns up to ~1 rad/s: a depth odometer that integrates the gyro
        between two frames misses the rotation after the last sample before a frame (1 deg in 20 ms
        at SIM_STATE's 50 Hz: false motion of 0.2-1.4 m/s read while the head swept, measured), so
        the samples are dense and :meth:`read` closes each frame with one at its own time."""
        if sim is None or t_s <= self._last_imu_t:
            return
        t0 = self._last_imu_t if math.isfinite(self._last_imu_t) else t_s - 1.0 / IMU_RATE_HZ
        n = max(1, int(math.ceil((t_s - t0) * IMU_RATE_HZ - 1e-6)))
        noise = self.noise
        for k in range(1, n + 1):
            t = t_s if k == n else t0 + (t_s - t0) * k / n
            pan, rate = self.head.pan(t)
            f, w = head_imu(sim["f_body_mps2"], sim["omega_body_rad_s"], pan, rate)
            acc = np.asarray(f) + self.accel_bias + self.rng.normal(0.0, noise.accel_sigma_mps2, 3)
            gyr = np.asarray(w) + self.gyro_bias + self.rng.normal(0.0, noise.gyro_sigma_rad_s, 3)
            self.samples.append((t, tuple(float(v) for v in acc), tuple(float(v) for v in gyr)))
            self.imu_samples += 1
        self._last_imu_t = t_s
        self._last_sim = sim

    def pose(self, t_s: float | None = None):
        """The camera's CameraPose at firmware time ``t_s`` (default: the monitor's now): the latest
        SIM_STATE with the head's pan at ``t_s``; None before SIM_STATE. The frame's time and its pan
        must be the same instant: the IMU's pan rate is the head's at each sample's time."""
        from shared.geometry.geodesy import enu_from_geodetic
        from shared.geometry.rotations import R_ned_from_body_euler, euler_from_R, rot_z
        from sitl.render import CameraPose
        from sitl.trajectory import CAMERA_HEIGHT_M

        state = self.monitor.state
        sim = state.sim  # one SIM_STATE: the harness's thread replaces it meanwhile
        if sim is None:
            return None
        pan, _ = self.head.pan(state.t_s if t_s is None else t_s)
        R = R_ned_from_body_euler(sim["roll_rad"], sim["pitch_rad"], sim["yaw_rad"]) @ rot_z(pan)
        roll, pitch, yaw = euler_from_R(R)
        pos = np.asarray(enu_from_geodetic(sim["lat_deg"], sim["lon_deg"], sim["alt_m"], self.origin), float)
        pos[2] += CAMERA_HEIGHT_M
        return CameraPose(pos, float(yaw) % (2 * math.pi), float(pitch), float(roll))

    def read(self, timeout_s: float):
        from ground.camera import Frame, ImuSample
        from ground.sources import DEPTH_SCALE_M
        from sitl.render import GROUND_INTRINSICS, apply_lighting, depth_to_z16
        from sitl.survey import frame_rng

        t_wall_end = time.monotonic() + timeout_s
        while True:
            if self.closed:
                from ground.camera import CameraUnavailable

                raise CameraUnavailable("camera closed")
            now = self.monitor.state.t_s
            pose = self.pose(now) if self.enabled and now + 1e-9 >= self.next_s else None
            if pose is not None:
                break
            if time.monotonic() >= t_wall_end:
                return None
            time.sleep(0.001)
        self.missed += missed_slots(now, self.next_s, self.period_s, self.rendered)
        self.next_s = max(self.next_s + self.period_s, now)  # a slow harness drops frames, never bunches them
        imu = []
        with self._lock:  # up to the frame's own time (a SIM_STATE stamped with it later adds nothing)
            self._emit_until(now, self._last_sim)
            while self.samples and self.samples[0][0] <= now + 1e-9:
                t, acc, gyr = self.samples.popleft()
                imu += [ImuSample(t, "accel", acc), ImuSample(t, "gyro", gyr)]
        res = self.assets.ground_renderer.render(pose, GROUND_INTRINSICS)
        rng = frame_rng(self.seed, 1, self.rendered)
        colour = apply_lighting(res.colour_bgr, self.lighting, rng)
        depth = depth_to_z16(res.depth_m, rng)
        self.rendered += 1
        return Frame(now, colour, depth.astype(np.uint16), DEPTH_SCALE_M, GROUND_INTRINSICS, tuple(imu))

    def close(self) -> None:
        self.closed = True


class SimStateTruth:
    """The ground vehicle's truth as :class:`sitl.ground_loop.UavEmulator` reads one (``index``,
    ``pos_en``, ``vel_en``): the latest SIM_STATE."""

    def __init__(self, origin) -> None:
        self.origin = origin
        self.pos_en = np.zeros((1, 2))
        self.vel_en = np.zeros((1, 2))

    def update(self, sim: dict) -> None:
        from shared.geometry.geodesy import enu_from_geodetic

        e, n, _ = enu_from_geodetic(sim["lat_deg"], sim["lon_deg"], sim["alt_m"], self.origin)
        self.pos_en[0] = (float(e), float(n))
        vn, ve, _ = sim["vel_ned_mps"]
        self.vel_en[0] = (float(ve), float(vn))

    def index(self, t_s: float) -> int:
        return 0


def route_targets(path, s_from_m: float, s_to_m: float, spacing_m: float) -> np.ndarray:
    """Waypoints (N, 2) EN m along ``path`` (a :class:`sitl.trajectory.RoutePath`) from arc length
    ``s_from_m`` (excluded) to ``s_to_m`` (included, the stop): every ``spacing_m`` on the corners' arcs,
    only where each straight ends on the lines. Rover's AUTO slows down so that it could stop at the
    waypoint after next: waypoints 5 m apart on a straight held it to 1.75 m/s for a WP_SPEED of 4
    (measured on ArduRover 4.7 SITL), so the straights are one leg each."""
    length = (s_to_m - s_from_m) % path.length_m
    s_end = s_from_m + length
    marks = []
    for p in path.prims:
        if p.kind != "arc":
            continue
        for base in (p.s0 - path.length_m, p.s0, p.s0 + path.length_m):  # the loop, unwrapped
            a, b = max(base, s_from_m), min(base + p.length, s_end)
            if b > a:
                n = max(1, int(math.ceil((b - a) / spacing_m)))
                marks += list(a + (b - a) * np.arange(n + 1) / n)  # the arc's start and end included
    s = np.array(sorted({round(x, 9) for x in marks if s_from_m < x < s_end - 1e-6} | {s_end}))
    pos, _, _ = path.eval(s)
    return pos


def write_truth_csv(path: Path, rows: list, origin) -> None:
    """``truth.csv`` for :mod:`sitl.evaluate`: the ground vehicle = SIM_STATE (``rows``: (t_s, sim)),
    no UAV (its columns repeat the ground vehicle 40 m up)."""
    from shared.geometry.geodesy import enu_from_geodetic

    lines = ["t_s,ground_e_m,ground_n_m,ground_vn_mps,ground_ve_mps,ground_yaw_rad,ground_stopped,"
             "uav_e_m,uav_n_m,uav_u_m"]
    last_t = -1.0
    for t, sim in rows:
        if t <= last_t:
            continue
        last_t = t
        e, n, _ = enu_from_geodetic(sim["lat_deg"], sim["lon_deg"], sim["alt_m"], origin)
        vn, ve, _ = sim["vel_ned_mps"]
        stopped = int(math.hypot(vn, ve) < 0.05)
        lines.append(f"{t:.3f},{float(e):.3f},{float(n):.3f},{vn:.3f},{ve:.3f},{sim['yaw_rad'] % (2 * math.pi):.4f},"
                     f"{stopped},{float(e):.3f},{float(n):.3f},40.000")
    path.write_text("\n".join(lines) + "\n")


def drive_metrics(state, t_ground_s: float, origin, stops_en_m, events: dict) -> dict:
    """The drive's verdict from what the firmware reported: when EKF3 first accepted our position
    (from the ground process's start), the share of its reports that kept it from then on, how far
    the rover drove on it (SIM_STATE's truth), the stops it reached (Rover's "Reached waypoint #N":
    within WP_RADIUS of its own position) and how far from each it came to rest (``stop_miss_m``:
    truth against the stop; ``rest_timeouts``: stops where it did not stand still within 10 s)."""
    from shared.geometry.geodesy import enu_from_geodetic

    ekf = [(t, f) for t, f in state.ekf if t >= t_ground_s]
    first = next((t for t, f in ekf if ekf_accepts(f)), None)
    after = [ekf_accepts(f) for t, f in ekf if first is not None and t >= first]
    loss = next((t for t, f in ekf if first is not None and t >= first and not ekf_accepts(f)), None)
    truth = [(t, *enu_from_geodetic(lat, lon, alt, origin)[:2]) for t, lat, lon, alt in state.truth
             if first is not None and t >= first]
    dist = float(sum(math.hypot(b[1] - a[1], b[2] - a[2]) for a, b in zip(truth, truth[1:], strict=False)))

    def at(t_s):
        k = min(range(len(truth)), key=lambda i: abs(truth[i][0] - t_s)) if truth else None
        return None if k is None else np.array(truth[k][1:])

    misses = []
    for k, t in enumerate(events.get("stops_stood_s", [])):
        p = at(t)
        if p is not None and k < len(stops_en_m):
            misses.append(round(float(np.hypot(*(p - stops_en_m[k]))), 2))
    return {"ekf_first_accept_s": None if first is None else round(first - t_ground_s, 2),
            "ekf_kept_share": round(float(np.mean(after)), 4) if after else 0.0,
            "ekf_first_loss_s": None if loss is None else round(loss - t_ground_s, 2),
            "driven_on_ours_m": round(dist, 1), "stops_asked": len(stops_en_m),
            "stops_reached": len(events.get("stops_reached_s", [])), "stop_miss_m": misses,
            "armed": "armed_s" in events, "rest_timeouts": events.get("rest_timeouts", 0),
            "failsafe_texts": [x for _, x in state.texts if "ailsafe" in x]}


def rover_ok(m: dict) -> bool:
    """The drive's verdict: accepted, kept in every EKF report after, every stop reached, no failsafe."""
    return m.get("ekf_first_accept_s") is not None and m.get("ekf_kept_share") == 1.0 \
        and m.get("stops_reached") == m.get("stops_asked") and not m.get("failsafe_texts")


def rover_lines(m: dict) -> list[str]:
    def f(key, fmt="{:.1f}"):
        v = m.get(key)
        return "-" if v is None else fmt.format(v)

    return [f"rover: EKF3 took our position {f('ekf_first_accept_s')} s after the ground process started; "
            f"kept in {f('ekf_kept_share', '{:.0%}')} of its reports from then (first loss {f('ekf_first_loss_s')} s); "
            f"failsafe: {m.get('failsafe_texts') or 'none'}",
            f"rover: drove {f('driven_on_ours_m')} m in AUTO on our position, {m.get('stops_reached', 0)} of "
            f"{m.get('stops_asked', 0)} stops reached, at rest {m.get('stop_miss_m') or '-'} m from them (truth)"]


def run_rover_flown(out: str | os.PathLike, bin_dir: str | os.PathLike | None = None, seed: int = 0,
                    drive: RoverDrive | None = None, overrides=(), ground_fps: float = 5.0, uav_fixes: bool = True,
                    progress: bool = False, params: dict | None = None) -> dict:
    """The firmware-flown ArduRover run into folder ``out`` (see the module notes); returns the
    evaluate record (:func:`sitl.evaluate.evaluate_run`, ``ground`` with the ``autopilot_*`` keys) with
    ``ardupilot`` = the drive's metrics. ``overrides``: ground config ``section.key=value``; ``seed``:
    the world (street preset) and the route's first stop, as ``scenefix-sitl scenario --seed``;
    ``params``: firmware parameters over :data:`ROVER_FLOWN_PARAMS`."""
    from ground.app import GroundApp
    from ground.config import load_ground_config
    from shared.geometry.geodesy import geodetic_from_enu
    from shared.mavlink.link import SimClock
    from sitl.assets import WorldAssets
    from sitl.closed_loop import free_udp_port
    from sitl.evaluate import RUN_VERSION
    from sitl.ground_loop import UavEmulator, ensure_database
    from sitl.survey import write_survey
    from sitl.telemetry import EPOCH_UNIX_US
    from sitl.trajectory import RoutePath
    from sitl.world import generate_world

    drive = drive or RoverDrive()
    fw_params = {**ROVER_FLOWN_PARAMS, **(params or {})}
    out = Path(out)
    scenario_dir = out / "scenario"
    scenario_dir.mkdir(parents=True, exist_ok=True)
    bins = find_ardupilot_bin(bin_dir)
    if bins is None:
        where = bin_dir or os.environ.get(ENV_BIN) or DEFAULT_BIN
        raise FileNotFoundError(f"no ArduPilot SITL binaries (ardurover) in {where}")
    world = generate_world(seed, "street")
    origin = world.origin
    path = RoutePath(world.route_nodes_en_m)
    start = int(np.random.default_rng([int(seed), 11]).integers(0, len(path.stop_s)))  # as simulate_truth
    stop_idx = [(start + k) % len(path.stop_s) for k in range(drive.legs + 1)]
    stops_s = [float(path.stop_s[k]) for k in stop_idx]
    p0, h0, _ = path.eval(stops_s[0])
    home_lat, home_lon, _ = geodetic_from_enu([float(p0[0, 0]), float(p0[0, 1]), 0.0], origin)
    legs = [route_targets(path, a, b, drive.point_spacing_m) for a, b in zip(stops_s, stops_s[1:], strict=False)]
    stops_en = [leg[-1] for leg in legs]
    assets = WorldAssets(world)
    if not (scenario_dir / "survey" / "manifest.csv").is_file():
        (scenario_dir / "survey" / "photos").mkdir(parents=True, exist_ok=True)
        write_survey(scenario_dir / "survey", world, assets, progress=progress)
    (scenario_dir / "world.json").write_text(world.dumps({"scenario": {
        "seed": seed, "preset": "street", "epoch_unix_us": EPOCH_UNIX_US,
        "mode": "ardupilot rover, firmware-flown", "start_stop": start,
        "stops_en_m": [[round(float(v), 3) for v in p] for p in stops_en]}}))
    db = ensure_database(scenario_dir, progress=progress)
    sitl = ArduPilotSitl(bins / "ardurover", (float(home_lat), float(home_lon), float(origin.alt_m),
                                              math.degrees(float(h0[0])) % 360), rover_defaults(bins),
                         fw_params, model="rover", speedup=drive.boot_speedup,
                         keep_log=out / "ground_sitl.log", start_time_unix_s=EPOCH_UNIX_US * 1e-6)
    tlog_sent = TlogWriter(out / "ground_autopilot.tlog", EPOCH_UNIX_US)
    tlog_fw = TlogWriter(out / "ground_ardupilot.tlog", EPOCH_UNIX_US)
    clock = SimClock(t0_unix_s=EPOCH_UNIX_US * 1e-6, t0_monotonic_s=0.0)
    monitor = app = uav = camera = pacer = ground_thread = None
    ground_error: list[BaseException] = []
    events: dict = {"stops_reached_s": []}
    truth_rows: list = []
    live_truth = SimStateTruth(origin)
    head = CameraHead(drive.dwell_s)
    wall0 = time.monotonic()
    switch_interval = sys.getswitchinterval()
    try:
        sitl.start()
        monitor = CopterMonitor(connect_tcp(sitl.port(0), MONITOR_SYSID, proc_alive=sitl.alive), tlog_fw,
                                sysid=ROVER_SYSID, streams_hz=MONITOR_STREAMS_HZ,
                                types=MONITOR_TYPES + MISSION_TYPES)
        s = monitor.state
        camera = FirmwareGroundCamera(monitor, assets, origin, head, ground_fps, seed)

        def on_sim(t_s, sim):
            truth_rows.append((t_s, sim))
            live_truth.update(sim)
            if camera.enabled:
                camera.push_imu(t_s, sim)

        monitor.on_sim_state = on_sim
        items = []
        for leg_pts in legs:
            for k, (e, n) in enumerate(leg_pts):
                lat, lon, _ = geodetic_from_enu([float(e), float(n), 0.0], origin)
                items.append((float(lat), float(lon), drive.dwell_s if k == len(leg_pts) - 1 and leg_pts is not
                              legs[-1] else 0.0))
        stop_seqs = list(np.cumsum([len(p) for p in legs]))  # the mission's item numbers of the stops
        mission = MissionUpload(monitor, items)
        monitor.on_message = mission.take
        base = ['camera.source="external"', f"vehicle.ground_alt_amsl_m={float(origin.alt_m)!r}",
                f'scene.database="{db.as_posix()}"', f"autopilot.target_system={ROVER_SYSID}",
                'autopilot.mode="gps_input"', f'autopilot.connection="tcp:127.0.0.1:{sitl.port(1)}"',
                f'scene.reference_poses="{(scenario_dir / "survey" / "manifest.csv").as_posix()}"']
        if uav_fixes:
            partner_port = free_udp_port()
            base.append(f'partner.connection="udpin:127.0.0.1:{partner_port}"')
        else:
            base.append('partner.connection=""')
        cfg = load_ground_config(None, base + list(overrides))
        pacer = Pacer(lambda v: monitor.set_param("SIM_SPEEDUP", v), drive.vision_speedup, floor=0.1,
                      max_step_s=drive.max_step_s, calm_s=2.0, missed_fn=lambda: camera.missed)

        def run_ground() -> None:
            try:
                app.run()
            except BaseException as exc:  # noqa: BLE001 - handed to the harness's thread
                ground_error.append(exc)

        phase, t_phase, wall_phase, next_report, rest_since = "boot", 0.0, 0.0, 0.0, None
        leg = 0
        while True:
            wall = time.monotonic() - wall0
            if wall > drive.wall_timeout_s:
                raise TimeoutError(f"rover run: {wall:.0f} s of wall time in phase {phase!r} "
                                   f"(firmware at {s.t_s:.1f} s)")
            if not sitl.alive():
                raise RuntimeError(f"SITL exited: {sitl.console()[-2000:]}")
            if ground_error:
                raise RuntimeError(f"the ground process failed: {ground_error[0]!r}") from ground_error[0]
            if ground_thread is not None and not ground_thread.is_alive():
                raise RuntimeError(f"the ground process stopped by itself in phase {phase!r}")
            got = monitor.poll()
            monitor.tick(wall)
            if s.sim is not None:
                mission.tick(wall)
            if mission.accepted is False:
                raise RuntimeError(f"rover run: the firmware refused the mission (MISSION_ACK type {mission.result})")
            t = s.t_s
            clock.set(t)
            if uav is not None:
                uav.step(t)
            if phase == "boot":
                if t > drive.min_boot_s + 60.0 and s.sim is None:
                    raise RuntimeError(f"rover run: no SIM_STATE from the firmware after {t:.0f} s "
                                       f"(statustext: {s.texts[-5:]})")
                if app is None and f"SERIAL1 on TCP port {sitl.port(1)}" in sitl.console():
                    # the ground process powers up with the rover (its database, detector), its threads
                    # start at the end of the boot: the seconds it takes are the fast boot's
                    ap = cfg.autopilot
                    link = RecordingMavLink(ap.connection, ap.source_system, ap.source_component, clock,
                                            heartbeat_timeout_s=ap.heartbeat_timeout_s, tlog=tlog_sent,
                                            time_fn=clock.monotonic_s)
                    try:
                        app = GroundApp(cfg, clock, camera, autopilot_link=link)
                    except BaseException:
                        link.close()
                        raise
                elif app is not None and t >= drive.min_boot_s and s.sim is not None:
                    pacer.start(wall)  # slow down first: a frame at the boot's speedup is seconds of firmware time
                    phase, t_phase, wall_phase = "slowing", t, wall
            elif phase == "slowing":
                if wall - wall_phase >= 0.5:
                    if uav_fixes:
                        uav = UavEmulator(live_truth, origin, partner_port, seed=seed)
                        uav.next_s = uav.t_bias_s = t  # its first fix now, not a burst from 0
                    camera.next_s = t
                    camera.enabled = True
                    head.sweep(t)
                    sys.setswitchinterval(min(switch_interval, 0.001))  # as GroundApp.run
                    ground_thread = threading.Thread(target=run_ground, name="ground-app", daemon=True)
                    ground_thread.start()
                    events["ground_start_s"] = t
                    phase, t_phase = "stand", t
            elif phase == "stand":
                accepted = s.ekf_flags is not None and ekf_accepts(s.ekf_flags)
                if accepted and "accepted_s" not in events:
                    events["accepted_s"] = t
                if accepted and drive.stop_after == "accepted":
                    break
                if not head.busy(t):
                    if "accepted_s" in events and mission.accepted \
                            and t - events["ground_start_s"] < drive.min_stand_s:
                        head.sweep(t)  # accepted; standing on as asked
                    elif "accepted_s" in events and mission.accepted:
                        monitor.set_mode(ROVER_MODE_AUTO)
                        monitor.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                        phase, t_phase = "arming", t
                    elif t - events["ground_start_s"] > drive.accept_timeout_s:
                        if "accepted_s" in events:  # accepted, but the mission is not on board
                            raise RuntimeError("rover run: the firmware never acknowledged the mission upload "
                                               f"(MISSION_ACK {mission.result})")
                        break
                    else:
                        head.sweep(t)
            elif phase == "arming":
                if s.armed and s.mode == ROVER_MODE_AUTO:
                    events["armed_s"] = t
                    events.setdefault("leg_start_s", []).append(t)
                    leg = 0
                    phase, t_phase = "drive", t
                elif t - t_phase > 5.0:
                    events["arm_retries"] = events.get("arm_retries", 0) + 1
                    if t - events["accepted_s"] > 60.0:
                        break
                    monitor.set_mode(ROVER_MODE_AUTO)
                    monitor.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                    t_phase = t
            elif phase == "drive":
                # Rover says "Reached waypoint #N" on arriving (within WP_RADIUS of its own position);
                # MISSION_ITEM_REACHED comes when the item completes, i.e. after a stop's hold time
                seq = stop_seqs[leg]
                arrived = any(ts >= t_phase and re.match(rf"Reached waypoint #{seq}\b", x) for ts, x in s.texts)
                if arrived or any(q == seq for _, q in mission.reached):
                    events["stops_reached_s"].append(t)
                    if leg + 1 < len(legs):
                        head.sweep(t)  # Rover holds there dwell_s (the waypoint's hold time) while the head sweeps
                    phase, t_phase, rest_since = "arrive", t, None
                elif t - t_phase > drive.leg_timeout_s:
                    break
            elif phase == "arrive":  # where does it come to rest (1 s under 0.1 m/s: it may overshoot, reverse)?
                slow = s.sim is not None and math.hypot(*s.sim["vel_ned_mps"][:2]) < 0.1
                rest_since = (t if rest_since is None else rest_since) if slow else None
                if (rest_since is not None and t - rest_since >= 1.0) or t - t_phase > 10.0:
                    if rest_since is None:
                        events["rest_timeouts"] = events.get("rest_timeouts", 0) + 1
                    events.setdefault("stops_stood_s", []).append(t if rest_since is None else rest_since)
                    if leg + 1 >= len(legs):
                        break  # the last stop: the drive is done
                    phase = "dwell"
            elif phase == "dwell" and not head.busy(t) and any(q == stop_seqs[leg] for _, q in mission.reached):
                leg += 1  # the hold is over (its MISSION_ITEM_REACHED) and the head has swept
                events["leg_start_s"].append(t)
                phase, t_phase = "drive", t
            if progress and t >= next_report:
                next_report = t + 10.0
                print(f"  firmware {t:6.1f} s  wall {wall:6.1f} s  {phase:6s}  EKF {s.ekf_flags}  "
                      f"GPS1 fix {s.gps1_fix}  frames {camera.rendered}", flush=True)
            pacer.step(s.t_s, time.monotonic() - wall0)
            if not got:
                time.sleep(0.0005)
        wall_s = time.monotonic() - wall0
    finally:
        if camera is not None:
            camera.enabled = False
        if app is not None:
            app.stop()
        if ground_thread is not None:
            ground_thread.join(timeout=15.0)  # its own vision and scene joins take up to 5 s each
            if ground_thread.is_alive():
                log.warning("the ground process's threads did not end within 15 s: closing its links anyway")
            for exc in ground_error:
                log.error("the ground process failed: %r", exc)
        sys.setswitchinterval(switch_interval)
        close_run(sitl, app, uav, monitor and monitor.conn, tlog_sent, tlog_fw)
    t_end = s.t_s
    t0 = events.get("ground_start_s", 0.0)
    write_truth_csv(scenario_dir / "truth.csv", truth_rows, origin)
    metrics = drive_metrics(s, t0, origin, stops_en, events)
    stand_s = t_end - t0
    summary = {"wall_s": round(wall_s, 1), "firmware_s": round(t_end, 2),
               "events_s": {k: (round(v, 2) if isinstance(v, float) else [round(x, 2) for x in v])
                            for k, v in events.items() if k not in ("arm_retries", "rest_timeouts")},
               "arm_retries": events.get("arm_retries", 0),
               "frames": camera.rendered, "imu_samples": camera.imu_samples,
               "frames_per_s": round(camera.rendered / stand_s, 2) if stand_s > 0 else None,
               **pacer.summary(),
               "scene_outcomes": dict(app.fixer.counts) if app is not None and app.fixer else {},
               "estimator": {k: int(v) for k, v in app.estimator.counts.items()} if app is not None else {},
               "ground_sent": dict(app.autopilot_link.sent) if app is not None else {},
               "statustext": [[t, x] for t, x in s.texts]}
    run = {"version": RUN_VERSION, "scenario_dir": "scenario", "t_start_s": t0, "t_end_s": t_end,
           "vehicles": {"ground": {"autopilot_tlog": "ground_autopilot.tlog"}},
           "ardupilot": {"ground": {"tlog": "ground_ardupilot.tlog", "binary": str(bins / "ardurover"),
                                    "mode": "firmware-flown (SITL rover physics)", "drive": asdict(drive),
                                    "params": [str(p) for p in rover_defaults(bins)],
                                    "extra_params": fw_params, **metrics}},
           "uav_fixes": uav_fixes, "thresholds": {}, "summary": summary}
    return finish_run(out, run, "ground")
