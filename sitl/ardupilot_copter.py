"""The real ArduCopter 4.7 firmware flying on the companion's position (``scenefix-sitl ardupilot
--vehicle copter``, :func:`run_copter`).

*Firmware-flown*: SITL's own quad physics (``--model +``) and the firmware's own controllers fly; the
harness is the ground station (serial 0) that arms, takes off, cuts the UAV's own GPS, sends a GUIDED
waypoint and RTL. The real :class:`companion.app.CompanionApp` is wired to serial 1 over TCP as to a
flight controller's telemetry port; its camera renders the world (:class:`sitl.assets.WorldAssets`) at
the pose the firmware's physics reports (SIM_STATE: position, attitude) with the real servo mount's
joint angles (SERVO_OUTPUT_RAW 9/10/11 = pan, tilt, roll, from the PWM the way ``SRV_Channels::move_servo``
maps ``MNT1_*_MIN/MAX`` onto ``SERVOn_MIN/MAX``), so what it sees follows where the firmware flew and
where the companion's commands turned the gimbal. The ground vehicle stands parked at the scenario's
start; its ground unit is :class:`sitl.closed_loop.GroundUnit` (FOLLOW_TARGET, truth + 0.5 m noise, on
the partner link).

Wiring as the README tells a user (``params/copter.parm`` + ``copter-servo-gimbal.parm`` +
``gps-input.parm``): GPS1 = scenefix (GPS1_TYPE 14), the UAV's own receiver = GPS2 (``GPS2_TYPE 1``:
SITL's simulated u-blox 1, on the first serial GPS port, which AP_GPS hands to GPS2 since GPS1 needs
none; ``SIM_GPS1_ENABLE 0`` is the jamming), EK3_SRC1 = GPS. Plus ``ARMING_CHECK`` without its GPS-lock bit:
ArduCopter refuses to arm while any configured GPS lacks a 3-D fix ("Arm: GPS 1: Bad fix", measured),
and GPS1 has none until the companion positions the UAV; arming still needs the EKF's position (GPS2).

The clock: SITL runs on its own (``SIM_SPEEDUP``: fast while nothing needs the camera, at most
``vision_speedup`` from the take-off, lowered by :class:`Pacer` while the harness lags), the companion
and the ground unit on a :class:`~shared.mavlink.link.SimClock` set to the firmware's boot time as the monitor
reads it (ATTITUDE at 50 Hz), so the companion's ages and rates are on the firmware's clock whatever
the machine's load; what load can still change is how many frames and control ticks the companion
gets per simulated second (``summary.frames_per_s``, ``worst_loop_step_s``). The companion's vision
runs in its own thread, as in the real process (:meth:`companion.app.CompanionApp.run`). SITL starts
with ``--start-time`` at the run's epoch, so its RTC (SYSTEM_TIME, its simulated GPS time) is the
companion's clock too: the companion keeps its own time (:mod:`shared.process.utc_clock`) and the GPS_INPUT
``time_usec`` it sends is on the run's timeline, where ``evaluate`` takes the truth for the
error / claimed accuracy. Without it SITL's RTC was the host's wall clock, 23 months after the epoch;
the companion rightly took the autopilot's time over its own, and ``evaluate`` compared every fix with
the truth at the end of the flight (the "error / horiz_accuracy median 1.2-3.2" measured so was that).

The run folder is a ``scenefix-sitl evaluate`` folder: ``scenario/`` (``world.json``, and a
``truth.csv`` whose UAV is SIM_STATE and whose ground vehicle is the parked one), ``uav_autopilot.tlog``
(everything the companion sent the firmware), ``uav_ardupilot.tlog`` (what the firmware reported on
serial 0), ``uav_sitl.log``, ``uav_looks.csv`` (every Eq. 16 look, :func:`look_errors` compares them
with the truth), ``run.json`` with an ``ardupilot.uav`` section (the flight's events and
:func:`flight_metrics`); the evaluation window starts when the UAV's own GPS is cut.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from sitl.ardupilot import (  # noqa: E402
    COPTER_SYSID,
    DEFAULT_BIN,
    ENV_BIN,
    FEED_PARAMS,
    MONITOR_SYSID,
    ArduPilotSitl,
    RecordingMavLink,
    TlogWriter,
    close_run,
    connect_tcp,
    ekf_accepts,
    find_ardupilot_bin,
    finish_run,
)

log = logging.getLogger(__name__)
M = mavutil.mavlink

ARMING_CHECK_NO_GPS_LOCK = (1 << 20) - 1 - 1 - 8
"""Every ARMING_CHECK bit but 1 (all) and 8 (GPS lock): the other checks (EKF position, compass, INS,
RC, GPS configuration, ...) stay on."""
COPTER_PARAMS = {
    **FEED_PARAMS,
    "SYSID_THISMAV": COPTER_SYSID,
    "GPS2_TYPE": 1,  # the UAV's own receiver is GPS2: SITL's simulated receiver 1 feeds it (see run_copter)
    "ARMING_CHECK": ARMING_CHECK_NO_GPS_LOCK,
}
MONITOR_STREAMS_HZ = {30: 50.0, 108: 50.0, 36: 50.0, 33: 10.0, 193: 10.0, 24: 5.0, 124: 5.0}
"""The monitor's streams (message id: Hz): ATTITUDE (the clock), SIM_STATE (the truth), SERVO_OUTPUT_RAW
(the mount's joints), GLOBAL_POSITION_INT, EKF_STATUS_REPORT, GPS_RAW_INT (GPS1 = our echo), GPS2_RAW."""
MONITOR_TYPES = ("ATTITUDE", "SIM_STATE", "SERVO_OUTPUT_RAW", "GLOBAL_POSITION_INT", "EKF_STATUS_REPORT",
                 "GPS_RAW_INT", "GPS2_RAW", "STATUSTEXT", "HEARTBEAT", "COMMAND_ACK")
MODE_GUIDED, MODE_RTL, MODE_LAND = 4, 6, 9
MOUNT_SERVOS = {"yaw": (9, "MNT1_YAW"), "pitch": (10, "MNT1_PITCH"), "roll": (11, "MNT1_ROLL")}
"""params/copter-servo-gimbal.parm: SERVO9/10/11_FUNCTION 6/7/8 (mount yaw, pitch, roll)."""


def servo_angle_deg(pwm_us: int, angle_min_deg: float, angle_max_deg: float, pwm_min_us: int = 1100,
                    pwm_max_us: int = 1900) -> float:
    """A mount joint's angle from its servo PWM, the inverse of ``SRV_Channels::move_servo`` (linear
    from ``angle_min`` at SERVOn_MIN to ``angle_max`` at SERVOn_MAX; SITL's defaults 1100 / 1900 µs)."""
    v = (float(pwm_us) - pwm_min_us) / (pwm_max_us - pwm_min_us)
    return angle_min_deg + min(max(v, 0.0), 1.0) * (angle_max_deg - angle_min_deg)


def read_parm(path: Path) -> dict[str, float]:
    out = {}
    for line in Path(path).read_text().splitlines():
        parts = line.split("#", 1)[0].split()
        if len(parts) >= 2:
            try:
                out[parts[0]] = float(parts[1])
            except ValueError:
                continue
    return out


@dataclass
class CopterFlight:
    """The flight the ground station asks for (metres relative to home, SI units)."""

    altitude_m: float = 40.0
    home_from_ground_ne_m: tuple = (-8.0, 0.0)
    """Home (the take-off point) relative to the parked ground vehicle."""
    waypoint_ne_m: tuple = (0.0, 20.0)
    """The GUIDED target relative to home, flown at ``altitude_m`` after the cut."""
    track_s: float = 15.0
    """Hover at altitude with the own GPS, the companion tracking the ground vehicle, before the cut."""
    settle_s: float = 12.0
    """After the cut, hover on our position before the waypoint (the EKF switches GPS meanwhile)."""
    hold_s: float = 8.0
    """At the waypoint (reached: the firmware's own position within 2 m of it) before RTL."""
    boot_speedup: float = 10.0
    vision_speedup: float = 1.0
    """SIM_SPEEDUP from the take-off on, at most: :class:`Pacer` lowers it while the harness lags."""
    min_boot_s: float = 45.0
    """Arm no earlier (the gyro biases: EKF3 uses a GPS only once they are learned, ~43 s)."""
    stop_after: str = "landed"
    """``landed`` (the whole flight), ``accepted`` (end once the EKF has kept our position for
    ``settle_s`` after the cut: the short run of the test suite)."""
    wall_timeout_s: float = 900.0


@dataclass
class FirmwareState:
    """What the copter's firmware reported on the monitor link, latest values, on its boot clock."""

    t_s: float = 0.0
    sim: dict | None = None  # SIM_STATE: lat_deg, lon_deg, alt_m, roll/pitch/yaw rad, vn/ve/vd
    pwm: dict = field(default_factory=dict)  # servo number -> µs
    gp: dict | None = None  # GLOBAL_POSITION_INT: lat_deg, lon_deg, alt_m, relative_alt_m
    ekf_flags: int | None = None
    gps1_fix: int | None = None
    gps2_fix: int | None = None
    armed: bool = False
    mode: int | None = None
    texts: list = field(default_factory=list)
    truth: list = field(default_factory=list)  # (t_s, lat_deg, lon_deg, alt_m) per SIM_STATE
    ekf: list = field(default_factory=list)  # (t_s, flags) per report
    gps1: list = field(default_factory=list)  # (t_s, fix_type) per GPS_RAW_INT
    gps1_latlon: list = field(default_factory=list)  # (t_s, lat degE7, lon degE7) per GPS_RAW_INT with a 3-D fix
    gps2: list = field(default_factory=list)  # (t_s, fix_type) per GPS2_RAW
    positions: list = field(default_factory=list)  # (t_s, lat_deg, lon_deg) per GLOBAL_POSITION_INT with one


def missed_slots(now_s: float, due_s: float, period_s: float, rendered: int) -> int:
    """Frame slots a camera read at firmware time ``now_s`` let pass unread: whole periods since the
    frame due at ``due_s`` (none before the first frame: the camera starts when the process reads)."""
    if rendered <= 0 or now_s < due_s + period_s:
        return 0
    return int((now_s - due_s) / period_s + 1e-9)


class Pacer:
    """Keeps the free-running firmware at a speed the harness keeps up with: SITL does not wait for
    us, so a stalled harness loop (a slow frame, a busy machine) is firmware time in which the
    companion ticks not at all (a GPS_INPUT gap of stall x SIM_SPEEDUP). A loop iteration that let
    the firmware run more than ``max_step_s`` lowers SIM_SPEEDUP by 0.7 (down to ``floor``); ``calm_s``
    of wall time without one raises it by 1.25 (up to ``target``). ``missed_fn``: how many frame slots
    the cameras have let pass unread so far (their ``missed``): a vehicle process that cannot keep up
    with its camera on the firmware's clock (a slow or busy machine) lags too, and is paced the same way,
    so what a run measures does not depend on the machine's speed (the throughput is the benchmarks')."""

    def __init__(self, set_speedup, target: float, floor: float = 0.5, max_step_s: float = 0.08,
                 calm_s: float = 5.0, missed_fn=None) -> None:
        self.set_speedup, self.target, self.floor, self.max_step_s = set_speedup, target, min(floor, target), max_step_s
        self.calm_s = calm_s
        self.missed_fn = missed_fn
        self._missed = 0
        self.speedup: float | None = None
        self.lowest = math.inf
        self.changes = 0
        self.worst_step_s = 0.0
        self._t_fw: float | None = None
        self._calm_since = 0.0

    def start(self, wall_s: float) -> None:
        self._apply(self.target, wall_s)

    def summary(self) -> dict:
        """The run summary's pacing keys: the target, the lowest SIM_SPEEDUP set (None if never set),
        how many changes, the worst firmware time one harness loop let pass."""
        return {"speedup_target": self.target, "speedup_lowest": self.lowest if self.changes else None,
                "speedup_changes": self.changes, "worst_loop_step_s": round(self.worst_step_s, 3),
                "frames_missed": self._missed}

    def _apply(self, speedup: float, wall_s: float) -> None:
        self.speedup = speedup
        self.lowest = min(self.lowest, speedup)
        self.changes += 1
        self._calm_since = wall_s
        self.set_speedup(speedup)

    def step(self, t_fw_s: float, wall_s: float) -> None:
        """After each harness loop iteration: ``t_fw_s`` the firmware's time now."""
        if self.speedup is None:
            return
        missed = self._missed if self.missed_fn is None else int(self.missed_fn())
        camera_lag, self._missed = missed > self._missed, max(missed, self._missed)
        if self._t_fw is not None:
            dt = t_fw_s - self._t_fw
            self.worst_step_s = max(self.worst_step_s, dt)
            lag = dt > self.max_step_s or camera_lag
            if lag and self.speedup > self.floor and wall_s - self._calm_since > 0.5:
                self._apply(max(self.floor, self.speedup * 0.7), wall_s)
            elif not lag and wall_s - self._calm_since > self.calm_s and self.speedup < self.target:
                self._apply(min(self.target, self.speedup * 1.25), wall_s)
            elif lag:
                self._calm_since = wall_s
        self._t_fw = t_fw_s


class CopterMonitor:
    """The ground station on serial 0: asks for :data:`MONITOR_STREAMS_HZ`, records every
    :data:`MONITOR_TYPES` message into ``tlog`` (on the firmware's clock) and keeps
    :class:`FirmwareState`; ``sysid``: the vehicle's (the firmware-flown rover's monitor too),
    ``streams_hz``: what it asks for (default :data:`MONITOR_STREAMS_HZ`), ``types``: what it records."""

    def __init__(self, conn, tlog: TlogWriter, sysid: int = COPTER_SYSID, streams_hz: dict | None = None,
                 types: tuple = MONITOR_TYPES) -> None:
        self.conn, self.tlog, self.sysid = conn, tlog, sysid
        self.streams_hz = MONITOR_STREAMS_HZ if streams_hz is None else streams_hz
        self.types = types
        self.on_message = None
        """Called with (message, t_s) for every message taken (the rover's mission upload)."""
        self.state = FirmwareState()
        self._asked_at = -math.inf
        self._times = {"SIM_STATE": deque(maxlen=200), "ATTITUDE": deque(maxlen=200)}
        self.on_sim_state = None
        """Called with (t_s, sim) for every SIM_STATE as it is taken (the rover's IMU samples)."""

    def poll(self) -> int:
        n = 0
        while (m := self.conn.recv_match(blocking=False)) is not None:
            if self.take(m):
                self.tlog.write(self.state.t_s, m)
                n += 1
        return n

    def take(self, m, t_s: float | None = None) -> bool:
        """One message into :attr:`state` (``t_s``: its time when replayed from a tlog; else the
        latest ATTITUDE's); False when it is not one of ours."""
        s = self.state
        if m.get_srcSystem() != self.sysid:
            return False
        kind = m.get_type()
        if kind not in self.types:
            return False
        if t_s is not None:
            s.t_s = t_s
        elif kind == "ATTITUDE":
            s.t_s = max(s.t_s, m.time_boot_ms * 1e-3)
            self._times["ATTITUDE"].append(s.t_s)
        if kind == "SIM_STATE":
            lat = m.lat_int * 1e-7 if m.lat_int else float(m.lat)
            lon = m.lon_int * 1e-7 if m.lon_int else float(m.lon)
            s.sim = {"lat_deg": lat, "lon_deg": lon, "alt_m": float(m.alt), "roll_rad": float(m.roll),
                     "pitch_rad": float(m.pitch), "yaw_rad": float(m.yaw), "vel_ned_mps": (m.vn, m.ve, m.vd),
                     "f_body_mps2": (m.xacc, m.yacc, m.zacc), "omega_body_rad_s": (m.xgyro, m.ygyro, m.zgyro)}
            s.truth.append((s.t_s, lat, lon, float(m.alt)))
            self._times["SIM_STATE"].append(s.t_s)
            if self.on_sim_state is not None:
                self.on_sim_state(s.t_s, s.sim)
        elif kind == "SERVO_OUTPUT_RAW" and m.port == 0:
            s.pwm = {k: getattr(m, f"servo{k}_raw") for k in range(1, 17)}
        elif kind == "GLOBAL_POSITION_INT":
            s.gp = {"lat_deg": m.lat * 1e-7, "lon_deg": m.lon * 1e-7, "alt_m": m.alt * 1e-3,
                    "relative_alt_m": m.relative_alt * 1e-3}
            if m.lat or m.lon:
                s.positions.append((s.t_s, m.lat * 1e-7, m.lon * 1e-7))
        elif kind == "EKF_STATUS_REPORT":
            s.ekf_flags = int(m.flags)
            s.ekf.append((s.t_s, s.ekf_flags))
        elif kind == "GPS_RAW_INT":
            s.gps1_fix = int(m.fix_type)
            s.gps1.append((s.t_s, s.gps1_fix))
            if s.gps1_fix >= 3:
                s.gps1_latlon.append((s.t_s, int(m.lat), int(m.lon)))
        elif kind == "GPS2_RAW":
            s.gps2_fix = int(m.fix_type)
            s.gps2.append((s.t_s, s.gps2_fix))
        elif kind == "HEARTBEAT" and m.get_srcComponent() == 1:
            s.armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            s.mode = int(m.custom_mode)
        elif kind == "STATUSTEXT":
            s.texts.append((round(s.t_s, 2), m.text))
            if t_s is None:
                log.info("%s @%.1f s: %s", "ArduCopter" if self.sysid == COPTER_SYSID else "ArduRover", s.t_s, m.text)
        if self.on_message is not None:
            self.on_message(m, s.t_s)
        return True

    def tick(self, wall_s: float) -> None:
        """HEARTBEAT at 1 Hz of wall time; the streams asked for again until SIM_STATE and ATTITUDE
        (the clock) flow at half the rate asked at least (a request can come before the firmware takes
        it, while its default stream rates already send one a second: measured, ATTITUDE at 1 Hz for
        the first 40 s of an ArduRover run while SIM_STATE came at 50)."""
        if wall_s - self._asked_at < 1.0:
            return
        self._asked_at = wall_s
        self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        slow = any(msg_id in self.streams_hz and self.rate_hz(kind) < 0.5 * self.streams_hz[msg_id]
                   for kind, msg_id in (("SIM_STATE", 108), ("ATTITUDE", 30)))
        if self.state.sim is None or self.state.ekf_flags is None or slow:
            for msg_id, hz in self.streams_hz.items():
                self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    def rate_hz(self, kind: str) -> float:
        """``kind`` (SIM_STATE or ATTITUDE) per second of firmware time over the last 2 s (0 before two)."""
        t = self._times[kind]
        if len(t) < 2:
            return 0.0
        now = max(self.state.t_s, t[-1])
        recent = [x for x in t if x >= now - 2.0]
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-3) if len(recent) > 1 else 0.0

    def command(self, cmd: int, *p: float) -> None:
        p = [*p, *([0.0] * (7 - len(p)))]
        self.conn.mav.command_long_send(self.sysid, 1, cmd, 0, *p)

    def set_mode(self, mode: int) -> None:
        self.conn.mav.set_mode_send(self.sysid, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def set_param(self, name: str, value: float) -> None:
        self.conn.mav.param_set_send(self.sysid, 1, name.encode(), float(value), M.MAV_PARAM_TYPE_REAL32)

    def goto(self, lat_deg: float, lon_deg: float, rel_alt_m: float) -> None:
        self.conn.mav.set_position_target_global_int_send(
            0, self.sysid, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000,
            int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)), rel_alt_m, 0, 0, 0, 0, 0, 0, 0, 0)


def mount_joints_rad(pwm: dict, mount: dict) -> tuple[float, float, float] | None:
    """The servo mount's joint angles (pan, tilt, roll; rad) from the servo outputs ``pwm`` (servo
    number -> µs: SERVO_OUTPUT_RAW's, or the JSON backend's servo packet), ``mount``: MNT1_* limits;
    None before any output."""
    if not pwm:
        return None
    out = []
    for name in ("yaw", "pitch", "roll"):
        servo, prefix = MOUNT_SERVOS[name]
        lo, hi = mount[f"{prefix}_MIN"], mount[f"{prefix}_MAX"]
        out.append(math.radians(servo_angle_deg(pwm[servo], lo, hi)))
    return out[0], out[1], out[2]


def mount_camera_pose(pos_enu_m, roll_rad: float, pitch_rad: float, yaw_rad: float, joints_rad):
    """The CameraPose of the servo mount's camera on a vehicle at ``pos_enu_m`` with attitude
    (``roll_rad``, ``pitch_rad``, ``yaw_rad``): the body turned by the pan joint about its z, then
    roll about x, then tilt about y (:func:`mount_joints_rad`'s order)."""
    from shared.geometry.rotations import R_ned_from_body_euler, euler_from_R, rot_x, rot_y, rot_z
    from sitl.render import CameraPose

    yaw_j, pitch_j, roll_j = joints_rad
    R = R_ned_from_body_euler(roll_rad, pitch_rad, yaw_rad) @ rot_z(yaw_j) @ rot_x(roll_j) @ rot_y(pitch_j)
    roll, pitch, yaw = euler_from_R(R)
    return CameraPose(np.asarray(pos_enu_m, float), yaw, pitch, roll)


class FirmwareCamera:
    """The companion's camera port: a frame every 1/``fps`` s of firmware time, rendered at the
    SIM_STATE pose with the mount's joint angles from the servo outputs (``mount``: MNT1_* limits),
    the ground vehicle at ``vehicle_enu_m`` / ``vehicle_heading_rad``. ``enabled`` False: no frames
    (the boot and the take-off, where nothing needs them). ``captured``: (t_s, true pixel of the roof
    marker or NaN) per frame."""

    def __init__(self, monitor: CopterMonitor, assets, intrinsics, origin, vehicle_enu_m, vehicle_heading_rad: float,
                 mount: dict, fps: float = 5.0) -> None:
        self.monitor, self.assets, self.intr, self.origin = monitor, assets, intrinsics, origin
        self.vehicle_enu_m = np.asarray(vehicle_enu_m, float)
        self.vehicle_heading_rad = float(vehicle_heading_rad)
        self.planes = assets.vehicle_planes(self.vehicle_enu_m, self.vehicle_heading_rad)
        self.mount = mount
        self.period_s = 1.0 / fps
        self.next_s = 0.0
        self.enabled = False
        self.captured: list[tuple[float, np.ndarray]] = []
        self.rendered = 0
        self.missed = 0
        """Frame slots let pass unread (:func:`~sitl.ardupilot_copter.missed_slots`): the process lagged."""
        self.vehicle_fn = None
        """None: the vehicle stays parked; else called per frame for its (ENU position, heading rad), or
        None to keep the last (the pair's rover, :mod:`sitl.ardupilot_pair`)."""

    def joints_rad(self) -> tuple[float, float, float] | None:
        return mount_joints_rad(self.monitor.state.pwm, self.mount)

    def pose(self):
        """The camera's CameraPose now, or None before SIM_STATE and the servo outputs arrive."""
        from shared.geometry.geodesy import enu_from_geodetic

        s = self.monitor.state
        joints = self.joints_rad()
        if s.sim is None or joints is None:
            return None
        pos = np.asarray(enu_from_geodetic(s.sim["lat_deg"], s.sim["lon_deg"], s.sim["alt_m"], self.origin), float)
        return mount_camera_pose(pos, s.sim["roll_rad"], s.sim["pitch_rad"], s.sim["yaw_rad"], joints)

    def read(self, timeout_s: float):
        """The next frame, blocking up to ``timeout_s`` of wall time until it is due on the
        firmware's clock (the companion's vision thread calls it, as it would a real camera)."""
        from companion.ports import Frame
        from shared.geometry.camera import pixel_from_ned_point
        from shared.geometry.geodesy import ned_from_enu
        from sitl.assets import VEHICLE_HEIGHT_M

        t_wall_end = time.monotonic() + timeout_s
        while True:
            now = self.monitor.state.t_s
            pose = self.pose() if self.enabled and now + 1e-9 >= self.next_s else None
            if pose is not None:
                break
            if time.monotonic() >= t_wall_end:
                return None
            time.sleep(0.001)
        self.missed += missed_slots(now, self.next_s, self.period_s, self.rendered)
        self.next_s = max(self.next_s + self.period_s, now)  # a slow harness drops frames, never bunches them
        vehicle = self.vehicle_fn() if self.vehicle_fn is not None else None
        if vehicle is not None:
            self.vehicle_enu_m, self.vehicle_heading_rad = np.asarray(vehicle[0], float), float(vehicle[1])
            self.planes = self.assets.vehicle_planes(self.vehicle_enu_m, self.vehicle_heading_rad)
        res = self.assets.uav_renderer.render(pose, self.intr, self.planes)
        self.rendered += 1
        tgt = self.vehicle_enu_m.copy()
        tgt[2] = VEHICLE_HEIGHT_M
        uv, ok = pixel_from_ned_point(ned_from_enu(tgt), ned_from_enu(pose.position_enu_m), self.intr, pose.yaw_rad,
                                      pose.pitch_rad, pose.roll_rad)
        self.captured.append((now, np.asarray(uv, float) if bool(np.all(ok)) else np.array([np.nan, np.nan])))
        return Frame(now, res.colour_bgr)

    def close(self) -> None:
        pass


class ParkedVehicle:
    """The ground vehicle standing where the scenario starts, in the shape
    :class:`sitl.closed_loop.GroundUnit` reads a truth (``index``, ``ground_*_enu``)."""

    def __init__(self, pos_enu_m) -> None:
        self.ground_pos_enu = np.asarray(pos_enu_m, float).reshape(1, 3)
        self.ground_vel_enu = np.zeros((1, 3))
        self.ground_acc_enu = np.zeros((1, 3))

    def index(self, t_s: float) -> int:
        return 0


GPS_LOST_S = 7.1
"""EKF3 ends the use of a GPS this long after its last 3-D fix (measured, ArduRover and ArduCopter
4.7 SITL, :mod:`sitl.firmware_rules`): from the cut + this, the copter's EKF position is ours or none."""


TOUCHDOWN_M = 2.0
"""Below this height the autopilot's error is reported apart (``autopilot_touchdown_*``): the ground
vehicle's roof marker, 8 m away, is seen at under 3 deg below the horizon, the companion's looks end
and it coasts the last seconds; above it, ``autopilot_*`` (the whole flight on our feed)."""


def flight_metrics(state: FirmwareState, t_cut_s: float | None, t_end_s: float, origin, home_enu_m,
                   waypoint_enu_m=None, t_goto_s: float | None = None, t_rtl_s: float | None = None) -> dict:
    """What the firmware did after the UAV's own GPS was cut at ``t_cut_s``: when its own receiver
    lost its fix (``gps2_lost_s``) and our feed first showed a 3-D fix in GPS_RAW_INT
    (``gps1_first_3d_fix_s``, both from the cut); the EKF's flags from the cut + :data:`GPS_LOST_S`
    on, when only our feed can give it a position, until the final descent is below :data:`TOUCHDOWN_M`
    (``ekf_kept_share``: share of those reports that accept a horizontal position; ``ekf_first_loss_s``:
    the first that does not; ``ekf_touchdown_s``: where the window ends, from the cut;
    ``ekf_touchdown_kept_share``: the same share for the reports below it, to the end); the error of the
    autopilot's own GLOBAL_POSITION_INT against SIM_STATE over the same span above :data:`TOUCHDOWN_M`
    (``autopilot_*_error_m``, and per leg: ``hover``, ``guided``, ``rtl``; below it ``touchdown``);
    failsafe texts and LAND until then (``failsafe_texts``, ``land_mode``; below :data:`TOUCHDOWN_M`
    apart: ``failsafe_texts_touchdown``, ``land_mode_touchdown``); ``disarmed`` at the end (and
    ``disarmed_in_rtl``: still in RTL then); where SIM_STATE was at the
    end of the GUIDED leg (``waypoint_miss_m``) and where it came down (``landing_miss_m`` from home)."""
    out: dict = {"gps2_cut_s": t_cut_s}
    if t_cut_s is None:
        return out
    from shared.geometry.geodesy import enu_from_geodetic

    t_ours = t_cut_s + GPS_LOST_S
    truth = np.array([r[0] for r in state.truth])
    truth_enu = np.array([enu_from_geodetic(lat, lon, alt, origin) for _, lat, lon, alt in state.truth]).reshape(-1, 3)
    # the final descent's last TOUCHDOWN_M: the companion's fix turns 2-D, then coasting, and once the copter
    # has disarmed the EKF rightly loses the position we no longer give it (measured: fix_type 2 at 1.9 m,
    # 1 below 1 m, EKF flags 831 -> 37 0.9 s after "Disarming motors"); those reports are counted apart
    t_from = t_rtl_s if t_rtl_s is not None else t_ours
    low = np.flatnonzero((truth >= t_from) & (truth_enu[:, 2] < TOUCHDOWN_M)) if len(truth) else []
    t_flown_s = min(t_end_s, float(truth[low[0]])) if len(low) else t_end_s
    gps2_after = [(t, f) for t, f in state.gps2 if t >= t_cut_s]
    gps2_lost = next((t for t, f in gps2_after if f < 3), None)
    ours = next((t for t, f in state.gps1 if t >= t_cut_s and f >= 3), None)
    after = [(t, f) for t, f in state.ekf if t_ours <= t <= t_flown_s]
    landing = [f for t, f in state.ekf if t_flown_s < t <= t_end_s]
    loss = next((t for t, f in after if not ekf_accepts(f)), None)
    out.update({
        "gps2_lost_s": None if gps2_lost is None else round(gps2_lost - t_cut_s, 2),
        "gps1_first_3d_fix_s": None if ours is None else round(ours - t_cut_s, 2),
        "ekf_reports_on_ours": len(after),
        "ekf_kept_share": round(float(np.mean([ekf_accepts(f) for _, f in after])), 4) if after else 0.0,
        "ekf_first_loss_s": None if loss is None else round(loss - t_cut_s, 2),
        "ekf_touchdown_s": round(t_flown_s - t_cut_s, 2),
        "ekf_touchdown_kept_share": round(float(np.mean([ekf_accepts(f) for f in landing])), 4) if landing else None,
        "ekf_flags_after_cut": sorted({f for t, f in state.ekf if t >= t_cut_s}),
        "gps2_3d_after_cut": any(f >= 3 for t, f in gps2_after if t > t_cut_s + 1.0),
        # failsafes in the window our feed must hold, and below TOUCHDOWN_M apart (where it ends by design)
        "failsafe_texts": [[t, s] for t, s in state.texts if t_cut_s <= t <= t_flown_s and _failsafe(s)],
        "failsafe_texts_touchdown": [[t, s] for t, s in state.texts if t > t_flown_s and _failsafe(s)],
    })

    def enu_at(t_s: float):
        if not len(truth):
            return None
        return np.array([np.interp(t_s, truth, truth_enu[:, i]) for i in range(3)])

    legs = {"hover": (t_ours, t_goto_s if t_goto_s is not None else t_end_s),
            "guided": (t_goto_s, t_rtl_s), "rtl": (t_rtl_s, t_end_s), "all": (t_ours, t_end_s)}
    errs: dict[str, list[float]] = {leg: [] for leg in (*legs, "touchdown")}
    for t, lat, lon in state.positions:
        p = enu_at(t)
        if p is None or not t_ours <= t <= t_end_s or (loss is not None and t >= loss):
            continue
        q = np.asarray(enu_from_geodetic(lat, lon, origin.alt_m, origin), float)
        e = float(np.hypot(*(q[:2] - p[:2])))
        if p[2] < TOUCHDOWN_M:  # the last metres: the roof marker at a grazing angle, then the companion coasts
            errs["touchdown"].append(e)
            continue
        for leg, (a, b) in legs.items():
            if a is not None and b is not None and a <= t <= b:
                errs[leg].append(e)
    for leg, v in errs.items():
        if v:
            key = "autopilot" if leg == "all" else f"autopilot_{leg}"
            out[f"{key}_median_error_m"] = round(float(np.median(v)), 3)
            out[f"{key}_p95_error_m"] = round(float(np.percentile(v, 95)), 3)
            out[f"{key}_max_error_m"] = round(float(np.max(v)), 3)
    if waypoint_enu_m is not None and t_rtl_s is not None:
        p = enu_at(t_rtl_s)
        out["waypoint_miss_m"] = None if p is None else round(float(np.hypot(*(p[:2] - waypoint_enu_m[:2]))), 2)
    if t_goto_s is not None and t_rtl_s is not None:
        out["guided_leg_s"] = round(t_rtl_s - t_goto_s, 2)
    out["disarmed"] = not state.armed
    out["disarmed_in_rtl"] = not state.armed and state.mode == MODE_RTL
    out["land_mode"] = any("LAND" in s for _, s in out["failsafe_texts"])
    out["land_mode_touchdown"] = any("LAND" in s for _, s in out["failsafe_texts_touchdown"])
    end = enu_at(t_end_s)
    if end is not None:
        out["end_enu_m"] = [round(float(v), 2) for v in end]
        out["landing_miss_m"] = round(float(np.hypot(*(end[:2] - np.asarray(home_enu_m)[:2]))), 2)
    return out


ECHO_HOLD_S = 4.0
"""How long ArduPilot's MAVLink GPS holds the last GPS_INPUT it took: GPS_RAW_INT repeats it until a
new one comes, NO_GPS 4 s after the last (measured on ArduPilot 4.7 SITL, sitl/README.md)."""


def echo_share(state: FirmwareState, sent_tlog: Path, t_from_s: float, window_s: float = ECHO_HOLD_S) -> dict:
    """GPS_RAW_INT is our feed: the share of its 3-D reports from ``t_from_s`` on whose lat/lon are
    exactly those of a GPS_INPUT the companion sent in the ``window_s`` before (``sent_tlog``, the
    companion's side of the link). The window is the firmware's hold, not a second: in a test flight
    under load one report of 350 repeated a 3-D GPS_INPUT sent 1.06 s before (the next ones were
    2-D, in the final descent), and the 1 s window then called it not ours. A position from the
    copter's own receiver equals none of ours exactly, whatever the window."""
    from sitl.evaluate import read_tlog
    from sitl.telemetry import EPOCH_UNIX_US

    sent = [(t, int(f["lat"]), int(f["lon"])) for t, _, f in read_tlog(sent_tlog, EPOCH_UNIX_US, ("GPS_INPUT",))]
    reports = [r for r in state.gps1_latlon if r[0] >= t_from_s]
    ours = sum(1 for t, lat, lon in reports if any(t - window_s <= ts <= t + 0.05 and (la, lo) == (lat, lon)
                                                    for ts, la, lo in sent))
    return {"gps1_reports_3d": len(reports), "gps1_echo_share": round(ours / len(reports), 4) if reports else None}


def write_truth_csv(path: Path, state: FirmwareState, origin, ground_enu_m) -> None:
    """``truth.csv`` for :mod:`sitl.evaluate`: the UAV = SIM_STATE (ENU around the world origin), the
    ground vehicle parked."""
    from shared.geometry.geodesy import enu_from_geodetic

    lines = ["t_s,ground_e_m,ground_n_m,ground_vn_mps,ground_ve_mps,ground_yaw_rad,ground_stopped,"
             "uav_e_m,uav_n_m,uav_u_m"]
    last_t = -1.0
    for t, lat, lon, alt in state.truth:
        if t <= last_t:
            continue
        last_t = t
        e, n, u = enu_from_geodetic(lat, lon, alt, origin)
        lines.append(f"{t:.3f},{ground_enu_m[0]:.3f},{ground_enu_m[1]:.3f},0,0,0,1,{float(e):.3f},{float(n):.3f},"
                     f"{float(u):.3f}")
    path.write_text("\n".join(lines) + "\n")


LOOKS_CSV = "uav_looks.csv"
"""Every Eq. 16 look of the companion (:attr:`companion.positions.PositionSolver.fixes`): what it
computed, on the firmware's clock, for :func:`look_errors` against the truth."""


def write_looks_csv(path: Path, solver, origin) -> None:
    """``uav_looks.csv``: per look its time, who it positions (``uav`` / ``ground``), the position
    (ENU around the world origin, the height of a UAV fix included), the NE covariance, the
    horizontal range and the height above the target it used."""
    from shared.geometry.geodesy import enu_from_geodetic, geodetic_from_ned

    def enu(p_ned):
        lat, lon, alt = geodetic_from_ned(np.asarray(p_ned, float), solver.origin)
        return enu_from_geodetic(float(lat), float(lon), float(alt), origin)

    lines = ["t_s,who,e_m,n_m,u_m,cov_nn_m2,cov_ne_m2,cov_ee_m2,range_m,height_m,from_e_m,from_n_m"]
    for f in solver.fixes if solver.origin is not None else ():  # no origin: no look was ever made
        e, n, u = enu(f.pos_ned_m)
        fe, fn, _ = enu(f.from_ned_m) if f.from_ned_m is not None else (math.nan, math.nan, 0.0)
        c = np.asarray(f.cov_ne_m2, float)
        lines.append(f"{f.t_s:.3f},{f.who},{float(e):.3f},{float(n):.3f},{float(u):.3f},{c[0, 0]:.5f},{c[0, 1]:.5f},"
                     f"{c[1, 1]:.5f},{f.range_m:.3f},{f.height_m:.3f},{float(fe):.3f},{float(fn):.3f}")
    path.write_text("\n".join(lines) + "\n")


def averaging_time_s(t_s, err, block_s: float, grid_s: float = 0.2) -> float:
    """The averaging time of a sampled error (s; :class:`shared.estimation.ins_ekf.CorrelatedStream`'s tau):
    the variance of its means over blocks of ``block_s`` times ``block_s`` over its variance (about
    ``grid_s`` for a white error on that grid, 2 T_c for a first-order Gauss-Markov error of 1/e time
    T_c when ``block_s`` >> T_c). The error is put on a ``grid_s`` grid (the newest sample at each
    point; gaps longer than 1 s cut the series into pieces, each block inside one piece) and its mean
    removed (a bias over the whole series is no correlation the stream can spread)."""
    t = np.asarray(t_s, float)
    e = np.asarray(err, float)
    if len(t) < 3:
        return float("nan")
    e = e - e.mean()
    var = float(e.var())
    if not var > 0:
        return float("nan")
    means = []
    n_block = max(int(round(block_s / grid_s)), 1)
    cuts = np.flatnonzero(np.diff(t) > 1.0) + 1
    for piece_t, piece_e in zip(np.split(t, cuts), np.split(e, cuts), strict=True):
        grid = np.arange(piece_t[0], piece_t[-1], grid_s)
        if len(grid) < n_block:
            continue
        g = piece_e[np.clip(np.searchsorted(piece_t, grid, side="right") - 1, 0, None)]
        for k in range(len(grid) // n_block):
            means.append(float(g[k * n_block:(k + 1) * n_block].mean()))
    if len(means) < 2:
        return float("nan")
    return float(np.mean(np.square(means)) * block_s / var)


def look_errors(run_dir: str | os.PathLike, min_height_m: float = 0.0, max_height_m: float = math.inf) -> dict:
    """The companion's Eq. 16 UAV fixes of a copter run (``uav_looks.csv``) against the truth
    (``scenario/truth.csv``) from the cut of the UAV's own GPS to the end, with the truth's height above
    the ground in [``min_height_m``, ``max_height_m``): their horizontal error (median, p95, over the
    claimed DRMS), per axis (N, E) its bias, spread, autocorrelation at 0.5-10 s and averaging time
    (:func:`averaging_time_s`, blocks of 2-20 s); the same for the error of the relative vector alone
    (``relative_*``: the fix minus the partner's reported position it started from, against the truth's,
    i.e. without the ground unit's own error)."""
    import csv

    run_dir = Path(run_dir)
    run = json.loads((run_dir / "run.json").read_text())
    if "pair" in run.get("ardupilot", {}):
        raise ValueError(f"{run_dir}: a pair run (sitl.ardupilot_pair): its truth.csv carries each vehicle on its "
                         "own firmware's clock, so a look cannot be compared with the ground vehicle's truth there")
    t0 = run["summary"]["events_s"].get("gps2_cut_s", 0.0)
    tr = np.genfromtxt(run_dir / "scenario" / "truth.csv", delimiter=",", names=True)
    rows = [r for r in csv.DictReader((run_dir / LOOKS_CSV).open()) if r["who"] == "uav" and float(r["t_s"]) >= t0]
    t = np.array([float(r["t_s"]) for r in rows])
    if not len(t):
        return {"n_looks": 0}
    u = np.interp(t, tr["t_s"], tr["uav_u_m"])
    sel = (u >= min_height_m) & (u <= max_height_m)
    rows, t = [r for r, k in zip(rows, sel, strict=True) if k], t[sel]
    if not len(t):
        return {"n_looks": 0}

    def col(name):
        return np.array([float(r[name]) for r in rows])

    truth_e, truth_n = np.interp(t, tr["t_s"], tr["uav_e_m"]), np.interp(t, tr["t_s"], tr["uav_n_m"])
    ground_e, ground_n = np.interp(t, tr["t_s"], tr["ground_e_m"]), np.interp(t, tr["t_s"], tr["ground_n_m"])
    dn, de = col("n_m") - truth_n, col("e_m") - truth_e
    rel_n = (col("n_m") - col("from_n_m")) - (truth_n - ground_n)
    rel_e = (col("e_m") - col("from_e_m")) - (truth_e - ground_e)
    err = np.hypot(de, dn)
    drms = np.sqrt(col("cov_nn_m2") + col("cov_ee_m2"))

    def acf(e, lag_s):
        e = e - e.mean()
        j = np.searchsorted(t, t + lag_s)
        ok = j < len(t)
        if ok.sum() < 3 or not e.var() > 0:
            return float("nan")
        return round(float(np.mean(e[ok] * e[j[ok]]) / e.var()), 3)

    out = {"n_looks": int(len(t)), "span_s": round(float(t[-1] - t[0]), 1),
           "median_error_m": round(float(np.median(err)), 3), "p95_error_m": round(float(np.percentile(err, 95)), 3),
           "error_over_drms_median": round(float(np.median(err / drms)), 3),
           "relative_median_error_m": round(float(np.median(np.hypot(rel_n, rel_e))), 3)}
    for prefix, en, ee in (("", dn, de), ("relative_", rel_n, rel_e)):
        for axis, e in (("n", en), ("e", ee)):
            out[f"{prefix}bias_{axis}_m"] = round(float(e.mean()), 3)
            out[f"{prefix}sigma_{axis}_m"] = round(float(e.std()), 3)
            out[f"{prefix}acf_{axis}"] = {f"{lag:g}s": acf(e, lag) for lag in (0.5, 1.0, 2.0, 5.0, 10.0)}
            out[f"{prefix}averaging_time_{axis}_s"] = {f"{b:g}s": round(averaging_time_s(t, e, b), 2)
                                                       for b in (2.0, 5.0, 10.0, 20.0)}
    return out


def descent_accuracy(run_dir: str | os.PathLike, max_height_m: float = 6.0) -> dict:
    """The companion's 3-D GPS_INPUT fixes (``uav_autopilot.tlog``) sent while the truth was below
    ``max_height_m`` above the ground, after the cut of the UAV's own GPS (the final descent, where the
    look at the ground vehicle's roof flattens): how many, their error against the truth at their time_usec
    (max), the claimed horiz_accuracy (median, max), the error over the claim (median, max) and
    the lowest height with a 3-D fix."""
    from shared.geometry.geodesy import GeodeticOrigin, enu_from_geodetic
    from sitl.evaluate import read_tlog
    from sitl.telemetry import EPOCH_UNIX_US

    run_dir = Path(run_dir)
    o = json.loads((run_dir / "scenario" / "world.json").read_text())["origin"]
    origin = GeodeticOrigin(float(o["lat_deg"]), float(o["lon_deg"]), float(o["alt_m"]))
    t0 = json.loads((run_dir / "run.json").read_text())["t_start_s"]
    tr = np.genfromtxt(run_dir / "scenario" / "truth.csv", delimiter=",", names=True)
    rows = []
    for t, _, f in read_tlog(run_dir / "uav_autopilot.tlog", EPOCH_UNIX_US, ("GPS_INPUT",)):
        t_valid = f["time_usec"] * 1e-6 - EPOCH_UNIX_US * 1e-6  # as sitl.evaluate: its time of validity
        up = float(np.interp(t_valid, tr["t_s"], tr["uav_u_m"]))
        if t < t0 or f["fix_type"] < 3 or up >= max_height_m or not f["horiz_accuracy"] > 0:
            continue
        e, n, _ = enu_from_geodetic(f["lat"] * 1e-7, f["lon"] * 1e-7, origin.alt_m, origin)
        err = math.hypot(float(e) - np.interp(t_valid, tr["t_s"], tr["uav_e_m"]),
                         float(n) - np.interp(t_valid, tr["t_s"], tr["uav_n_m"]))
        rows.append((err, float(f["horiz_accuracy"]), up))
    if not rows:
        return {"n": 0}
    a = np.array(rows)
    q = a[:, 0] / a[:, 1]
    return {"n": len(a), "max_error_m": round(float(a[:, 0].max()), 3),
            "claim_median_m": round(float(np.median(a[:, 1])), 3), "claim_max_m": round(float(a[:, 1].max()), 3),
            "error_over_claim_median": round(float(np.median(q)), 3), "error_over_claim_max": round(float(q.max()), 3),
            "lowest_3d_m": round(float(a[:, 2].min()), 2)}


def replay_flight_metrics(run_dir: str | os.PathLike) -> dict:
    """:func:`flight_metrics` again from a run folder's ``uav_ardupilot.tlog`` and ``run.json``."""
    from shared.geometry.geodesy import GeodeticOrigin
    from sitl.telemetry import EPOCH_UNIX_US

    run_dir = Path(run_dir)
    run = json.loads((run_dir / "run.json").read_text())
    world = json.loads((run_dir / "scenario" / "world.json").read_text())
    o, sc = world["origin"], world["scenario"]
    origin = GeodeticOrigin(float(o["lat_deg"]), float(o["lon_deg"]), float(o["alt_m"]))
    monitor = CopterMonitor(None, None)
    log_ = mavutil.mavlink_connection(str(run_dir / run["ardupilot"]["uav"]["tlog"]), robust_parsing=True)
    try:
        while (m := log_.recv_msg()) is not None:
            monitor.take(m, float(m._timestamp) - EPOCH_UNIX_US * 1e-6)
    finally:
        log_.close()
    ev = run["summary"]["events_s"]
    flight = run["ardupilot"]["uav"]["flight"]
    home = np.asarray(sc["home_enu_m"], float)
    waypoint = home + np.array([flight["waypoint_ne_m"][1], flight["waypoint_ne_m"][0], flight["altitude_m"]])
    out = flight_metrics(monitor.state, ev.get("gps2_cut_s"), float(run["t_end_s"]), origin, home, waypoint,
                         ev.get("goto_s"), ev.get("rtl_s"))
    if ev.get("gps2_cut_s") is not None:
        out.update(echo_share(monitor.state, run_dir / run["vehicles"]["uav"]["autopilot_tlog"], ev["gps2_cut_s"]))
    return out


def run_copter(out: str | os.PathLike, bin_dir: str | os.PathLike | None = None, seed: int = 0,
               flight: CopterFlight | None = None, overrides=(), uav_fps: float = 5.0, width_px: int = 640,
               height_px: int = 360, progress: bool = False) -> dict:
    """The firmware-flown ArduCopter run into folder ``out`` (see the module notes); returns the
    evaluate record (:func:`sitl.evaluate.evaluate_run`) with ``ardupilot`` = the flight's metrics.
    ``overrides``: companion config ``section.key=value``. ``seed``: the world (street preset)."""
    from companion.app import CompanionApp
    from companion.config import CompanionConfig
    from shared.geometry.geodesy import geodetic_from_enu
    from shared.mavlink.link import SimClock
    from shared.process.config import load_config
    from sitl.assets import WorldAssets
    from sitl.closed_loop import GroundUnit, free_udp_port
    from sitl.evaluate import RUN_VERSION
    from sitl.render import uav_intrinsics
    from sitl.telemetry import EPOCH_UNIX_US
    from sitl.trajectory import simulate_truth
    from sitl.world import generate_world

    flight = flight or CopterFlight()
    out = Path(out)
    (out / "scenario").mkdir(parents=True, exist_ok=True)
    bins = find_ardupilot_bin(bin_dir)
    if bins is None or not (bins / "arducopter").is_file():
        where = bin_dir or os.environ.get(ENV_BIN) or DEFAULT_BIN
        raise FileNotFoundError(f"no ArduPilot SITL binaries (arducopter) in {where}")
    params_dir = bins.parent / "params"
    defaults = [params_dir / "copter.parm", params_dir / "copter-servo-gimbal.parm", params_dir / "gps-input.parm"]
    mount = {k: v for p in defaults for k, v in read_parm(p).items() if k.startswith("MNT1_")}
    world = generate_world(seed, "street")
    origin = world.origin
    truth0 = simulate_truth(world, 1.0, flight.altitude_m, seed)
    ground_enu = np.array([float(truth0.ground_pos_enu[0, 0]), float(truth0.ground_pos_enu[0, 1]), 0.0])
    ground_heading = float(truth0.ground_yaw_rad[0])
    home_enu = ground_enu + np.array([flight.home_from_ground_ne_m[1], flight.home_from_ground_ne_m[0], 0.0])
    home_lat, home_lon, _ = geodetic_from_enu(home_enu, origin)
    waypoint_enu = home_enu + np.array([flight.waypoint_ne_m[1], flight.waypoint_ne_m[0], flight.altitude_m])
    wp_lat, wp_lon, _ = geodetic_from_enu(waypoint_enu, origin)
    (out / "scenario" / "world.json").write_text(world.dumps({"scenario": {
        "seed": seed, "preset": "street", "epoch_unix_us": EPOCH_UNIX_US, "mode": "ardupilot copter, firmware-flown",
        "ground_parked_enu_m": [round(float(v), 3) for v in ground_enu],
        "home_enu_m": [round(float(v), 3) for v in home_enu]}}))
    assets = WorldAssets(world)
    intr = uav_intrinsics(width_px, height_px)
    sitl = ArduPilotSitl(bins / "arducopter", (float(home_lat), float(home_lon), float(origin.alt_m), 0.0), defaults,
                         COPTER_PARAMS, model="+", speedup=flight.boot_speedup, keep_log=out / "uav_sitl.log",
                         start_time_unix_s=EPOCH_UNIX_US * 1e-6)
    tlog_sent = TlogWriter(out / "uav_autopilot.tlog", EPOCH_UNIX_US)
    tlog_fw = TlogWriter(out / "uav_ardupilot.tlog", EPOCH_UNIX_US)
    clock = SimClock(t0_unix_s=EPOCH_UNIX_US * 1e-6, t0_monotonic_s=0.0)
    monitor = app = ground = camera = stop = pacer = None
    events: dict[str, float] = {}
    wall0 = time.monotonic()
    try:
        sitl.start()
        monitor = CopterMonitor(connect_tcp(sitl.port(0), MONITOR_SYSID, proc_alive=sitl.alive), tlog_fw)
        s = monitor.state
        camera = FirmwareCamera(monitor, assets, intr, origin, ground_enu, ground_heading, mount, uav_fps)
        partner_port = free_udp_port()
        cfg = load_config(CompanionConfig, None, [
            f'autopilot.connection="tcp:127.0.0.1:{sitl.port(1)}"', f"autopilot.target_system={COPTER_SYSID}",
            f"autopilot.source_system={COPTER_SYSID}", f'partner.connection="udpin:127.0.0.1:{partner_port}"',
            'camera.source="external"', f"camera.width_px={width_px}", f"camera.height_px={height_px}",
            f"camera.hfov_deg={math.degrees(2 * math.atan(intr.cx_px / intr.fx_px))!r}", *overrides])
        ground = GroundUnit(ParkedVehicle(ground_enu), origin, partner_port, seed=seed)
        stop = threading.Event()

        def vision() -> None:  # as the companion's own vision thread: a slow frame delays no setpoint
            while not stop.is_set():
                frame = camera.read(0.2)
                if frame is not None and app is not None:
                    app.loop.process_frame(frame)

        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(switch_interval, 0.001))  # as CompanionApp.run: the control loop wakes on time
        vision_thread = threading.Thread(target=vision, name="copter-vision", daemon=True)
        vision_thread.start()
        pacer = Pacer(lambda v: monitor.set_param("SIM_SPEEDUP", v), flight.vision_speedup,
                      missed_fn=lambda: camera.missed)
        phase, t_phase, next_report = "boot", 0.0, 0.0
        while True:
            wall = time.monotonic() - wall0
            if wall > flight.wall_timeout_s:
                raise TimeoutError(f"copter run: {wall:.0f} s of wall time in phase {phase!r} "
                                   f"(firmware at {s.t_s:.1f} s)")
            if not sitl.alive():
                raise RuntimeError(f"SITL exited: {sitl.console()[-2000:]}")
            got = monitor.poll()
            monitor.tick(wall)
            if app is None and f"SERIAL1 on TCP port {sitl.port(1)}" in sitl.console() and s.t_s > 1.0:
                ap = cfg.autopilot
                link = RecordingMavLink(ap.connection, ap.source_system, ap.source_component, clock,
                                        heartbeat_timeout_s=ap.heartbeat_timeout_s, tlog=tlog_sent,
                                        time_fn=clock.monotonic_s)
                app = CompanionApp(cfg, clock, camera, autopilot_link=link)
            clock.set(s.t_s)
            if app is not None:
                ground.step(s.t_s)
                app.step(inline_vision=False)
            t = s.t_s
            if phase == "boot" and t >= flight.min_boot_s and s.ekf_flags is not None and ekf_accepts(s.ekf_flags):
                monitor.set_mode(MODE_GUIDED)
                monitor.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                phase, t_phase = "arming", t
            elif phase == "arming":
                if s.armed:
                    monitor.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, flight.altitude_m)
                    events["takeoff_s"] = t
                    pacer.start(wall)
                    camera.enabled = True
                    phase, t_phase = "takeoff", t
                elif t - t_phase > 5.0:
                    monitor.set_mode(MODE_GUIDED)
                    monitor.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                    t_phase = t
            elif phase == "takeoff" and s.gp is not None and s.gp["relative_alt_m"] >= flight.altitude_m - 1.5:
                events["at_altitude_s"] = t
                phase, t_phase = "track", t
            elif phase == "track" and t - t_phase >= flight.track_s:
                # the UAV's own receiver goes (jamming). SITL's simulated receiver 1 is on the first serial
                # GPS port, which AP_GPS gives to GPS2 when GPS1 is the MAVLink GPS: SIM_GPS1_ENABLE 0
                # ends GPS2's fix at once; SIM_GPS2_ENABLE / SIM_GPS2_JAM changed nothing (measured)
                monitor.set_param("SIM_GPS1_ENABLE", 0)
                events["gps2_cut_s"] = t
                phase, t_phase = "settle", t
            elif phase == "settle" and t - t_phase >= flight.settle_s:
                if flight.stop_after == "accepted":
                    break
                monitor.goto(float(wp_lat), float(wp_lon), flight.altitude_m)
                events["goto_s"] = t
                phase, t_phase = "goto", t
            elif phase == "goto":
                reached = s.gp is not None and _ne_dist_m(s.gp, wp_lat, wp_lon) <= 2.0
                if reached and "reached_s" not in events:
                    events["reached_s"] = t
                if ("reached_s" in events and t - events["reached_s"] >= flight.hold_s) or t - t_phase > 60.0:
                    monitor.set_mode(MODE_RTL)
                    events["rtl_s"] = t
                    phase, t_phase = "rtl", t
            elif phase == "rtl" and not s.armed and t - t_phase > 3.0:
                events["landed_s"] = t
                break
            elif phase == "rtl" and t - t_phase > 120.0:
                break
            if s.mode == MODE_LAND and "land_mode_s" not in events:
                events["land_mode_s"] = t  # an EKF failsafe lands the copter where it is
            if progress and t >= next_report:
                next_report = t + 10.0
                print(f"  firmware {t:6.1f} s  wall {wall:6.1f} s  {phase:8s}  EKF {s.ekf_flags}  "
                      f"GPS1 fix {s.gps1_fix}  GPS2 fix {s.gps2_fix}  frames {camera.rendered}", flush=True)
            pacer.step(s.t_s, time.monotonic() - wall0)
            if not got:
                time.sleep(0.0005)
        wall_s = time.monotonic() - wall0
    finally:
        if stop is not None:
            stop.set()
            vision_thread.join(timeout=5.0)
            sys.setswitchinterval(switch_interval)
        close_run(sitl, app, ground, monitor and monitor.conn, tlog_sent, tlog_fw)
    t_end = s.t_s
    t_cut = events.get("gps2_cut_s")
    write_truth_csv(out / "scenario" / "truth.csv", s, origin, ground_enu)
    if app is not None:
        write_looks_csv(out / LOOKS_CSV, app.solver, origin)
    vision_s = t_end - events.get("takeoff_s", t_end)
    metrics = flight_metrics(s, t_cut, t_end, origin, home_enu, waypoint_enu, events.get("goto_s"), events.get("rtl_s"))
    if t_cut is not None:
        metrics.update(echo_share(s, out / "uav_autopilot.tlog", t_cut))
    summary = {"wall_s": round(wall_s, 1), "firmware_s": round(t_end, 2),
               "events_s": {k: round(v, 2) for k, v in events.items()}, "frames": camera.rendered,
               "frames_per_s": round(camera.rendered / vision_s, 2) if vision_s > 0 else None,
               **pacer.summary(),
               "role_events": list(app.roles.events) if app is not None else [],
               "companion_sent": dict(app.autopilot_link.sent) if app is not None else {},
               "statustext": [[t, x] for t, x in s.texts]}
    run = {"version": RUN_VERSION, "scenario_dir": "scenario", "t_start_s": t_cut if t_cut is not None else 0.0,
           "t_end_s": t_end, "vehicles": {"uav": {"autopilot_tlog": "uav_autopilot.tlog"}},
           "ardupilot": {"uav": {"tlog": "uav_ardupilot.tlog", "binary": str(bins / "arducopter"),
                                 "mode": "firmware-flown (SITL quad physics)", "flight": asdict(flight),
                                 "params": [str(p) for p in defaults], "extra_params": COPTER_PARAMS, **metrics}},
           "thresholds": {}, "summary": summary}
    return finish_run(out, run, "uav")


def copter_ok(m: dict) -> bool:
    """The flight's verdict: our feed in GPS_RAW_INT after the cut, every EKF report from the cut +
    :data:`GPS_LOST_S` on accepting a horizontal position, no EKF failsafe until the final descent is
    :data:`TOUCHDOWN_M` up, and (a whole flight) the copter disarmed."""
    whole = m.get("flight", {}).get("stop_after", "landed") == "landed"
    return m.get("gps1_first_3d_fix_s") is not None and m.get("ekf_kept_share") == 1.0 \
        and not m.get("land_mode") and not m.get("failsafe_texts") and (m.get("disarmed") or not whole)


def copter_lines(m: dict) -> list[str]:
    def f(key, fmt="{:.2f}"):
        v = m.get(key)
        return "-" if v is None else fmt.format(v)

    lines = [f"copter: own GPS (GPS2) cut at {f('gps2_cut_s', '{:.1f}')} s, its fix gone {f('gps2_lost_s')} s later; "
             f"our GPS_INPUT a 3-D fix in GPS_RAW_INT {f('gps1_first_3d_fix_s')} s after the cut "
             f"({f('gps1_echo_share', '{:.0%}')} of its {m.get('gps1_reports_3d', 0)} 3-D reports then are our "
             "positions exactly)",
             f"copter: EKF3 kept a horizontal position in {f('ekf_kept_share', '{:.0%}')} of the "
             f"{m.get('ekf_reports_on_ours', 0)} reports from {GPS_LOST_S:g} s after the cut (only ours can give it "
             f"then) to {TOUCHDOWN_M:g} m up in the final descent; first loss {f('ekf_first_loss_s')} s; below "
             f"{TOUCHDOWN_M:g} m {f('ekf_touchdown_kept_share', '{:.0%}')}; "
             f"failsafe: {m.get('failsafe_texts') or 'none'} (below {TOUCHDOWN_M:g} m: "
             f"{m.get('failsafe_texts_touchdown') or 'none'})",
             f"copter: its own position vs the simulator's truth {f('autopilot_median_error_m')} m median, "
             f"{f('autopilot_p95_error_m')} m p95, {f('autopilot_max_error_m')} m max (hover "
             f"{f('autopilot_hover_median_error_m')}, GUIDED {f('autopilot_guided_median_error_m')}, RTL "
             f"{f('autopilot_rtl_median_error_m')} m median)"]
    if "waypoint_miss_m" in m:
        ending = "landed and disarmed" if m.get("disarmed_in_rtl") else \
            "landed and disarmed in LAND, not RTL (WARNING: an EKF failsafe below the feed's end)" \
            if m.get("disarmed") else "did not end disarmed"
        lines.append(f"copter: GUIDED waypoint missed by {f('waypoint_miss_m')} m (truth at the RTL command), "
                     f"RTL {ending} "
                     f"{f('landing_miss_m')} m from home")
    return lines


def _failsafe(text: str) -> bool:
    """An EKF failsafe or variance STATUSTEXT of ArduCopter."""
    return "ailsafe" in text or "variance" in text


def _ne_dist_m(gp: dict, lat_deg: float, lon_deg: float) -> float:
    dn = (gp["lat_deg"] - lat_deg) * 111_320.0
    de = (gp["lon_deg"] - lon_deg) * 111_320.0 * math.cos(math.radians(lat_deg))
    return math.hypot(dn, de)
