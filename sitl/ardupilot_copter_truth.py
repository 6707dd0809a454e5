"""The real ArduCopter 4.7 firmware, *truth-driven*: the companion's feed into a copter that moves
exactly like the rendered one (``scenefix-sitl ardupilot --vehicle copter --truth-driven``,
:func:`run_copter_truth`).

SITL runs with ``--model JSON:127.0.0.1``: its physics is :class:`CopterTruthPhysics`, which replays
the UAV of a ``scenefix-sitl`` scenario (:func:`sitl.trajectory.simulate_truth`, the street preset:
position, velocity, attitude, body rates, specific force) in lock-step: SITL waits for each physics
reply, so the firmware's IMU, baro, compass and its own simulated receiver agree with the truth the
frames are rendered at, and the run is deterministic up to the firmware's own sensor noise and as
fast as the companion allows. The copter stands at the ground below the UAV's start until EKF3 uses
its own receiver (it needs its gyro biases first, ~45 s), climbs in ``climb_s`` to the start, then
flies the scenario; scenario time 0 is the end of the climb (``t0_s`` on the run's clock).

Wiring as on the firmware-flown copter (:mod:`sitl.ardupilot_copter`): GPS1 = scenefix (GPS1_TYPE 14),
the UAV's own receiver = GPS2, EK3_SRC1 = GPS, the servo gimbal of ``copter-servo-gimbal.parm``. The
real :class:`companion.app.CompanionApp` is wired to serial 1 over TCP, stepped every 10 ms of the
physics clock with its vision inline (one frame at a time, deterministic). Its camera
(:class:`ReplayCopterCamera`) renders the world at the truth's UAV pose turned by the servo mount's
joints, which the firmware sends with every physics step (the JSON servo packet: SERVO9/10/11 = pan,
tilt, roll): the gimbal is the real firmware's mount, driven by the companion's commands. The ground
vehicle drives the scenario's route (its truth); its ground unit is :class:`sitl.closed_loop.GroundUnit`
(FOLLOW_TARGET, truth + 0.5 m noise, on the partner link). After ``track_s`` of scenario time the
UAV's own receiver goes (``SIM_GPS1_ENABLE 0``, as the firmware-flown run's jamming) and only the
companion's GPS_INPUT can position it.

The run folder is a ``scenefix-sitl evaluate`` folder on the firmware's boot clock (SITL starts at the
run's epoch, ``--start-time``): ``scenario/`` (``world.json``; ``truth.csv``, the scenario's truth
shifted by ``t0_s``), ``uav_autopilot.tlog`` (what the companion sent the firmware),
``uav_ardupilot.tlog`` (what the firmware reported on serial 0), ``uav_sitl.log``, ``uav_looks.csv``,
``run.json`` with an ``ardupilot.uav`` section (:func:`sitl.ardupilot_copter.flight_metrics` from the
cut); the evaluation window starts at the cut.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from shared.geometry.units import GRAVITY_MPS2  # noqa: E402
from shared.geometry.validation import require_finite, require_positive  # noqa: E402
from sitl.ardupilot import (  # noqa: E402
    COPTER_SYSID,
    DEFAULT_BIN,
    ENV_BIN,
    MONITOR_SYSID,
    ArduPilotSitl,
    JsonPhysics,
    RecordingMavLink,
    TlogWriter,
    close_run,
    connect_tcp,
    ekf_accepts,
    find_ardupilot_bin,
    finish_run,
)
from sitl.ardupilot_copter import (  # noqa: E402
    COPTER_PARAMS,
    GPS_LOST_S,
    LOOKS_CSV,
    CopterMonitor,
    echo_share,
    flight_metrics,
    mount_camera_pose,
    mount_joints_rad,
    read_parm,
    write_looks_csv,
)

log = logging.getLogger(__name__)
M = mavutil.mavlink

COPTER_TRUTH_PARAMS = {
    **COPTER_PARAMS,
    "SIM_RATE_HZ": 400,  # physics steps/s (default 1200): one per main loop (SCHED_LOOP_RATE 400), fewer round trips
}
TRUTH_STREAMS_HZ = {33: 10.0, 193: 10.0, 24: 5.0, 124: 5.0, 108: 10.0}
"""The monitor's streams (message id: Hz): GLOBAL_POSITION_INT, EKF_STATUS_REPORT, GPS_RAW_INT (GPS1 =
our echo), GPS2_RAW, and SIM_STATE: where SITL itself puts the replayed UAV (recorded only to check it
against the truth; the metrics take the replayed truth)."""
NOT_FLOWN = ("disarmed", "disarmed_in_rtl", "landing_miss_m", "end_enu_m", "ekf_touchdown_s",
             "ekf_touchdown_kept_share", "failsafe_texts_touchdown", "land_mode_touchdown",
             "autopilot_hover_median_error_m", "autopilot_hover_p95_error_m", "autopilot_hover_max_error_m")
""":func:`~sitl.ardupilot_copter.flight_metrics` keys of a flight that hovers, lands: a replay neither arms,
hovers nor lands (its hover leg would be the whole replay again)."""
STEP_S = 0.01
"""The companion, the ground unit and the monitor are stepped every this of physics time."""


@dataclass
class CopterReplay:
    """The truth-driven run (SI units; scenario time from the end of the climb)."""

    duration_s: float = 60.0
    """Scenario time replayed."""
    altitude_m: float = 40.0
    """The UAV's height above the ground (the scenario's)."""
    min_stand_s: float = 10.0
    """Stand at least this long (physics s) before the climb ..."""
    stand_timeout_s: float = 120.0
    """... and until EKF3 uses the UAV's own receiver, at most this long."""
    climb_s: float = 10.0
    """The vertical climb from the ground to the scenario's start (minimum jerk, arriving at its climb rate)."""
    track_s: float = 15.0
    """Scenario time with the UAV's own receiver (the companion tracking) before the cut."""
    speedup: float = 10.0
    """SITL's ``--speedup``: a pacing limit (lock-step: it never runs ahead of the companion)."""
    stop_after: str = "end"
    """``end`` (the whole scenario) or ``accepted`` (``settle_s`` after the cut: the test suite's run)."""
    settle_s: float = 15.0
    """With ``stop_after = "accepted"``: end this long after the cut (physics s)."""
    wall_timeout_s: float = 900.0
    """The whole run, in wall-clock seconds (a harness that stalls ends instead of hanging)."""

    def __post_init__(self) -> None:
        require_positive(duration_s=self.duration_s, altitude_m=self.altitude_m, stand_timeout_s=self.stand_timeout_s,
                         climb_s=self.climb_s, speedup=self.speedup, settle_s=self.settle_s,
                         wall_timeout_s=self.wall_timeout_s)
        require_finite(min_stand_s=self.min_stand_s, track_s=self.track_s)
        if self.min_stand_s < 0 or self.track_s < 0:
            raise ValueError(f"min_stand_s and track_s must be >= 0, got {self.min_stand_s!r}, {self.track_s!r}")
        if self.min_stand_s >= self.stand_timeout_s:
            raise ValueError(f"min_stand_s ({self.min_stand_s}) must be under stand_timeout_s ({self.stand_timeout_s})")
        if self.track_s >= self.duration_s:
            raise ValueError(f"track_s ({self.track_s}) must end before duration_s ({self.duration_s})")
        if self.stop_after not in ("end", "accepted"):
            raise ValueError(f"stop_after must be 'end' or 'accepted', got {self.stop_after!r}")


def climb_profile(tau: float, height_m: float, climb_s: float, end_rate_mps: float = 0.0) -> tuple[float, float, float]:
    """Height, climb rate and vertical acceleration (m, m/s, m/s^2; up positive) of a minimum-jerk climb
    (a quintic) from rest at 0 to ``height_m`` in ``climb_s``, arriving at ``end_rate_mps`` with no
    acceleration (the scenario's start: its vertical velocity, so the firmware sees no step), ``tau`` in
    [0, 1] the share of it done."""
    tau = min(max(tau, 0.0), 1.0)
    T = float(climb_s)
    h = height_m * (10 * tau**3 - 15 * tau**4 + 6 * tau**5) + end_rate_mps * T * (-4 * tau**3 + 7 * tau**4 - 3 * tau**5)
    v = (height_m * (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / T
         + end_rate_mps * (-12 * tau**2 + 28 * tau**3 - 15 * tau**4))
    a = (height_m * (60 * tau - 180 * tau**2 + 120 * tau**3) / T**2
         + end_rate_mps * (-24 * tau + 84 * tau**2 - 60 * tau**3) / T)
    return h, v, a


AP_EARTH_RADIUS_M = 6378100.0
"""ArduPilot's sphere (``LOCATION_SCALING_FACTOR``): SITL turns a JSON position (NED from home) into its
lat/lon (its simulated GPS, SIM_STATE) with ``Location::offset`` on it."""


def sitl_ne_from_geodetic(lat_deg, lon_deg, home_lat_deg: float, home_lon_deg: float) -> tuple:
    """The JSON position (north, east m from home) whose lat/lon SITL computes as ``lat_deg``, ``lon_deg``:
    ``Location::offset`` inverted (north = dlat R, east = dlon R cos(lat of home)). A flat ENU offset instead
    puts SITL's GPS 0.39 % short north and 0.1 % long east of the WGS84 truth (at 32 deg)."""
    k = math.pi / 180.0 * AP_EARTH_RADIUS_M
    north = (np.asarray(lat_deg, float) - home_lat_deg) * k
    east = (np.asarray(lon_deg, float) - home_lon_deg) * k * math.cos(math.radians(home_lat_deg))
    return north, east


class CopterTruthPhysics(JsonPhysics):
    """SITL's JSON physics backend replaying the UAV of ``truth`` (:class:`sitl.trajectory.Truth`, ENU
    around ``origin``): position relative to home (the ground below the UAV's start; the WGS84 truth as
    SITL's own arithmetic will read it back, :func:`sitl_ne_from_geodetic`), NED velocity, attitude, body
    rates and specific force, linearly interpolated on its 200 Hz grid (:meth:`sample`). Before
    :attr:`t0_ground_s` minus ``climb_s`` the copter stands level on the ground facing the start's heading;
    then it climbs (:func:`climb_profile`) to the start; from ``t0_ground_s`` the scenario plays (its end
    held)."""

    def __init__(self, truth, origin, port: int, climb_s: float) -> None:
        from shared.geometry.geodesy import geodetic_from_enu

        self.truth = truth
        self.climb_s = float(climb_s)
        home = np.array([truth.uav_pos_enu[0, 0], truth.uav_pos_enu[0, 1], 0.0])
        self.home_lat_deg, self.home_lon_deg, _ = (float(v) for v in geodetic_from_enu(home, origin))
        lat, lon, _ = geodetic_from_enu(truth.uav_pos_enu, origin)
        self.north_m, self.east_m = sitl_ne_from_geodetic(lat, lon, self.home_lat_deg, self.home_lon_deg)
        self.start_up_m = float(truth.uav_pos_enu[0, 2])
        self.start_rate_mps = float(truth.uav_vel_enu[0, 2])
        self.yaw0_rad = float(truth.uav_yaw_rad[0])
        self.yaw_unwrapped_rad = np.unwrap(truth.uav_yaw_rad)
        self.dt_s = float(truth.t_s[1] - truth.t_s[0])
        super().__init__(port)
        self.t0_ground_s = math.inf
        """Physics time at which scenario time 0 starts (set when the stand ends: the climb before it)."""

    def sample(self, t_s: float) -> dict:
        """The truth at scenario time ``t_s`` (>= 0), interpolated: ``pos_enu_m`` (3,), ``vel_enu_mps`` (3,),
        ``roll_rad``, ``pitch_rad``, ``yaw_rad``, ``omega_body_rad_s`` (3,), ``f_body_mps2`` (3,), ``north_m`` /
        ``east_m`` (the JSON position)."""
        tr = self.truth
        x = t_s / self.dt_s
        i = int(min(max(math.floor(x), 0), len(tr.t_s) - 2))
        w = min(max(x - i, 0.0), 1.0)

        def at(a):
            return (1.0 - w) * a[i] + w * a[i + 1]

        return {"pos_enu_m": at(tr.uav_pos_enu), "vel_enu_mps": at(tr.uav_vel_enu),
                "roll_rad": float(at(tr.uav_roll_rad)), "pitch_rad": float(at(tr.uav_pitch_rad)),
                "yaw_rad": math.remainder(float(at(self.yaw_unwrapped_rad)), 2 * math.pi),
                "omega_body_rad_s": at(tr.uav_omega_body), "f_body_mps2": at(tr.uav_f_body),
                "north_m": float(at(self.north_m)), "east_m": float(at(self.east_m))}

    def state(self, t_s: float) -> dict:
        if t_s < 0.0:  # standing, or climbing to the start
            tau = (t_s + self.climb_s) / self.climb_s if math.isfinite(t_s) else 0.0
            h, v, a = climb_profile(tau, self.start_up_m, self.climb_s, self.start_rate_mps) if tau > 0 \
                else (0.0, 0.0, 0.0)
            return {"imu": {"gyro": [0.0, 0.0, 0.0], "accel_body": [0.0, 0.0, -GRAVITY_MPS2 - a]},
                    "position": [0.0, 0.0, -h], "attitude": [0.0, 0.0, math.remainder(self.yaw0_rad, 2 * math.pi)],
                    "velocity": [0.0, 0.0, -v]}
        q = self.sample(t_s)
        p, v = q["pos_enu_m"], q["vel_enu_mps"]
        return {"imu": {"gyro": [float(c) for c in q["omega_body_rad_s"]],
                        "accel_body": [float(c) for c in q["f_body_mps2"]]},
                "position": [q["north_m"], q["east_m"], -float(p[2])],
                "attitude": [q["roll_rad"], q["pitch_rad"], q["yaw_rad"]],
                "velocity": [float(v[1]), float(v[0]), -float(v[2])]}


class ReplayCopterCamera:
    """The companion's camera port in lock-step: a frame every 1/``fps`` s of ``clock`` (the run's),
    rendered at the truth's UAV pose at that scenario time (the clock minus ``t0_s``) turned by the servo
    mount's joints of the physics step's servo packet (``physics.pwm``; ``mount``: MNT1_* limits), the
    ground vehicle at its truth. ``enabled`` False: no frames. ``captured``: (t_s, true pixel of the
    roof marker or NaN) per frame."""

    connected = True

    def __init__(self, physics: CopterTruthPhysics, truth, assets, intrinsics, mount: dict, clock,
                 fps: float = 5.0) -> None:
        self.physics, self.truth, self.assets, self.intr, self.mount, self.clock = (physics, truth, assets,
                                                                                   intrinsics, mount, clock)
        self.period_s = 1.0 / fps
        self.t0_s = 0.0
        self.next_s = 0.0
        self.enabled = False
        self.captured: list[tuple[float, np.ndarray]] = []
        self.rendered = 0

    def joints_rad(self):
        pwm = self.physics.pwm
        return mount_joints_rad({k + 1: int(v) for k, v in enumerate(pwm)}, self.mount) if len(pwm) >= 11 else None

    def pose(self, t_s: float):
        """The camera's CameraPose at scenario time ``t_s`` (the physics' interpolation), None before the
        first servo packet."""
        joints = self.joints_rad()
        if joints is None:
            return None
        q = self.physics.sample(t_s)
        return mount_camera_pose(q["pos_enu_m"], q["roll_rad"], q["pitch_rad"], q["yaw_rad"], joints)

    def read(self, timeout_s: float):
        from companion.ports import Frame
        from shared.geometry.camera import pixel_from_ned_point
        from shared.geometry.geodesy import ned_from_enu
        from sitl.assets import VEHICLE_HEIGHT_M

        now = self.clock.monotonic_s()
        if not self.enabled or now + 1e-9 < self.next_s:
            return None
        t = now - self.t0_s
        pose = self.pose(t)
        if pose is None:
            return None
        self.next_s = max(self.next_s + self.period_s, now)
        k = self.truth.index(t)
        ground = self.truth.ground_pos_enu[k]
        planes = self.assets.vehicle_planes(ground, float(self.truth.ground_yaw_rad[k]))
        res = self.assets.uav_renderer.render(pose, self.intr, planes)
        self.rendered += 1
        tgt = np.array([ground[0], ground[1], VEHICLE_HEIGHT_M], float)
        uv, ok = pixel_from_ned_point(ned_from_enu(tgt), ned_from_enu(pose.position_enu_m), self.intr, pose.yaw_rad,
                                      pose.pitch_rad, pose.roll_rad)
        self.captured.append((now, np.asarray(uv, float) if bool(np.all(ok)) else np.array([np.nan, np.nan])))
        return Frame(now, res.colour_bgr)

    def close(self) -> None:
        pass


class ShiftedTruth:
    """``truth`` seen on the run's clock (scenario time + ``t0_s``), in the shape
    :class:`sitl.closed_loop.GroundUnit` reads one (``index``, ``ground_*_enu``)."""

    def __init__(self, truth, t0_s: float) -> None:
        self.truth, self.t0_s = truth, float(t0_s)
        self.ground_pos_enu, self.ground_vel_enu = truth.ground_pos_enu, truth.ground_vel_enu
        self.ground_acc_enu = truth.ground_acc_enu

    def index(self, t_s: float) -> int:
        return self.truth.index(t_s - self.t0_s)


def with_mount(truth, t0_s: float, mount_track: list):
    """``truth`` on the run's clock (its times + ``t0_s``) with the gimbal columns of the real mount:
    the camera's earth-frame roll, pitch, yaw (and yaw relative to the UAV) as the firmware's servos
    set them, ``mount_track`` = (scenario t_s, roll, pitch, yaw) per tick, held between ticks; NaN before
    the first tick and after the last; ``gimbal_flags`` 0 (the servo mount reports none)."""
    n = len(truth.t_s)
    g = np.full((n, 3), np.nan)
    if mount_track:
        tr = np.asarray(mount_track, float)
        k = np.searchsorted(tr[:, 0], truth.t_s + 1e-9, side="right") - 1
        ok = (k >= 0) & (truth.t_s <= tr[-1, 0] + STEP_S)  # none after the run
        g[ok] = tr[k[ok], 1:]
    yaw = np.mod(g[:, 2], 2 * np.pi)
    return dataclasses.replace(truth, t_s=truth.t_s + t0_s, gimbal_roll_rad=g[:, 0], gimbal_pitch_rad=g[:, 1],
                               gimbal_yaw_rad=yaw,
                               gimbal_yaw_body_rad=np.remainder(yaw - truth.uav_yaw_rad + np.pi, 2 * np.pi) - np.pi,
                               gimbal_flags=np.zeros(n, np.int32))


def run_copter_truth(out: str | os.PathLike, bin_dir: str | os.PathLike | None = None, seed: int = 0,
                     replay: CopterReplay | None = None, overrides=(), uav_fps: float = 5.0, width_px: int = 640,
                     height_px: int = 360, progress: bool = False, params: dict | None = None) -> dict:
    """The truth-driven ArduCopter run into folder ``out`` (see the module notes); returns the evaluate
    record (:func:`sitl.evaluate.evaluate_run`) with ``ardupilot`` = the flight's metrics from the cut.
    ``overrides``: companion config ``section.key=value``; ``seed``: the world and the trajectories
    (street preset), as ``scenefix-sitl scenario --seed``; ``params``: firmware parameters over
    :data:`COPTER_TRUTH_PARAMS`."""
    from companion.app import CompanionApp
    from companion.config import CompanionConfig
    from shared.geometry.geodesy import geodetic_from_enu
    from shared.mavlink.link import SimClock
    from shared.process.config import load_config
    from sitl.assets import WorldAssets
    from sitl.closed_loop import GroundUnit, free_udp_port
    from sitl.evaluate import RUN_VERSION
    from sitl.render import uav_intrinsics
    from sitl.scenario import write_truth_csv
    from sitl.telemetry import EPOCH_UNIX_US
    from sitl.trajectory import simulate_truth
    from sitl.world import generate_world

    replay = replay or CopterReplay()
    fw_params = {**COPTER_TRUTH_PARAMS, **(params or {})}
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
    truth = simulate_truth(world, replay.duration_s, replay.altitude_m, seed)
    home_enu = np.array([float(truth.uav_pos_enu[0, 0]), float(truth.uav_pos_enu[0, 1]), 0.0])
    home_lat, home_lon, _ = geodetic_from_enu(home_enu, origin)
    assets = WorldAssets(world)
    intr = uav_intrinsics(width_px, height_px)
    sitl = ArduPilotSitl(bins / "arducopter", (float(home_lat), float(home_lon), float(origin.alt_m),
                                               math.degrees(float(truth.uav_yaw_rad[0])) % 360), defaults,
                         fw_params, model="JSON:127.0.0.1", speedup=replay.speedup,
                         keep_log=out / "uav_sitl.log", start_time_unix_s=EPOCH_UNIX_US * 1e-6)
    tlog_sent = TlogWriter(out / "uav_autopilot.tlog", EPOCH_UNIX_US)
    tlog_fw = TlogWriter(out / "uav_ardupilot.tlog", EPOCH_UNIX_US)
    clock = SimClock(t0_unix_s=EPOCH_UNIX_US * 1e-6, t0_monotonic_s=0.0)
    physics = monitor = app = ground = camera = None
    events: dict[str, float] = {}
    mount_track: list[tuple[float, float, float, float]] = []  # (scenario t_s, camera roll, pitch, yaw) per tick
    wall0 = time.monotonic()
    try:
        physics = CopterTruthPhysics(truth, origin, sitl.json_port, replay.climb_s)
        sitl.start()
        monitor = CopterMonitor(connect_tcp(sitl.port(0), MONITOR_SYSID, proc_alive=sitl.alive), tlog_fw,
                                streams_hz=TRUTH_STREAMS_HZ)
        s = monitor.state
        camera = ReplayCopterCamera(physics, truth, assets, intr, mount, clock, uav_fps)
        partner_port = free_udp_port()
        cfg = load_config(CompanionConfig, None, [
            f'autopilot.connection="tcp:127.0.0.1:{sitl.port(1)}"', f"autopilot.target_system={COPTER_SYSID}",
            f"autopilot.source_system={COPTER_SYSID}", f'partner.connection="udpin:127.0.0.1:{partner_port}"',
            'camera.source="external"', f"camera.width_px={width_px}", f"camera.height_px={height_px}",
            f"camera.hfov_deg={math.degrees(2 * math.atan(intr.cx_px / intr.fx_px))!r}", *overrides])
        phase, next_tick, next_ask, next_report = "stand", 0.0, 0.0, 0.0
        t0 = t_last = math.inf
        while True:
            t = t_last = physics.step()
            while (m := monitor.conn.recv_match(blocking=False)) is not None:  # each physics step: on time
                if monitor.take(m, t):
                    tlog_fw.write(t, m)
            if t + 1e-9 < next_tick:
                continue
            next_tick = round(next_tick + STEP_S, 6)
            wall = time.monotonic() - wall0
            if wall > replay.wall_timeout_s:
                raise TimeoutError(f"copter replay: {wall:.0f} s of wall time in phase {phase!r} (physics {t:.1f} s)")
            if not sitl.alive():
                raise RuntimeError(f"SITL exited: {sitl.console()[-2000:]}")
            if t >= next_ask:  # a ground station's heartbeat, and the streams until they flow
                next_ask = t + 1.0
                monitor.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                if s.ekf_flags is None or s.gp is None or s.gps1_fix is None:
                    for msg_id, hz in TRUTH_STREAMS_HZ.items():
                        monitor.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
            if phase == "stand":
                if t >= replay.min_stand_s and s.ekf_flags is not None and ekf_accepts(s.ekf_flags):
                    t0 = t + replay.climb_s
                    physics.t0_ground_s = t0
                    camera.t0_s = t0
                    events["climb_s"] = t
                    phase = "climb"
                elif t > replay.stand_timeout_s:
                    raise RuntimeError(f"copter replay: EKF3 did not use the UAV's own receiver in "
                                       f"{replay.stand_timeout_s:.0f} s standing (flags {s.ekf_flags}, "
                                       f"statustext {s.texts[-5:]})")
            elif phase == "climb" and t + 1e-9 >= t0:
                if f"SERIAL1 on TCP port {sitl.port(1)}" not in sitl.console():
                    raise RuntimeError("copter replay: SITL's serial 1 is not open at the scenario's start")
                clock.set(t)
                ap = cfg.autopilot
                link = RecordingMavLink(ap.connection, ap.source_system, ap.source_component, clock,
                                        heartbeat_timeout_s=ap.heartbeat_timeout_s, tlog=tlog_sent,
                                        time_fn=clock.monotonic_s)
                try:
                    app = CompanionApp(cfg, clock, camera, autopilot_link=link)
                except BaseException:
                    link.close()
                    raise
                ground = GroundUnit(ShiftedTruth(truth, t0), origin, partner_port, seed=seed)
                ground.next_s = t
                camera.next_s = t
                camera.enabled = True
                events["scenario_start_s"] = t
                phase = "track"
            ts = t - t0  # scenario time
            if app is not None:
                clock.set(t)
                ground.step(t)
                app.step()
                pose = camera.pose(ts)
                if pose is not None:
                    mount_track.append((ts, pose.roll_rad, pose.pitch_rad, pose.yaw_rad))
            if phase == "track" and ts >= replay.track_s:
                # the UAV's own receiver goes (jamming): SITL's simulated receiver 1 feeds GPS2 (see
                # sitl.ardupilot_copter.run_copter)
                monitor.set_param("SIM_GPS1_ENABLE", 0)
                events["gps2_cut_s"] = t
                phase = "denied"
            elif phase == "denied" and replay.stop_after == "accepted" and t - events["gps2_cut_s"] >= replay.settle_s:
                break
            if phase in ("track", "denied") and ts >= replay.duration_s:
                break
            if progress and t >= next_report:
                next_report = t + 10.0
                print(f"  physics {t:6.1f} s  scenario {ts if math.isfinite(ts) else float('nan'):6.1f} s  "
                      f"wall {wall:6.1f} s  {phase:6s}  EKF {s.ekf_flags}  GPS1 fix {s.gps1_fix}  "
                      f"GPS2 fix {s.gps2_fix}  frames {camera.rendered}", flush=True)
        wall_s = time.monotonic() - wall0
    finally:
        close_run(sitl, app, ground, monitor and monitor.conn, physics, tlog_sent, tlog_fw)
    t_end = t_last
    t_cut = events.get("gps2_cut_s")
    if math.isfinite(t0):
        write_truth_csv(out / "scenario" / "truth.csv", with_mount(truth, t0, mount_track), origin)
    (out / "scenario" / "world.json").write_text(world.dumps({"scenario": {
        "seed": seed, "preset": "street", "epoch_unix_us": EPOCH_UNIX_US, "mode": "ardupilot copter, truth-driven",
        "duration_s": replay.duration_s, "t0_s": None if not math.isfinite(t0) else round(t0, 3)}}))
    if app is not None:
        write_looks_csv(out / LOOKS_CSV, app.solver, origin)
    # the flight's truth as flight_metrics reads SIM_STATE's: (t_s, lat, lon, alt AMSL) at 50 Hz
    every = max(1, int(round(0.02 / float(truth.t_s[1] - truth.t_s[0]))))
    lat, lon, alt = geodetic_from_enu(truth.uav_pos_enu[::every], origin)
    s.truth = [(float(t0 + tt), float(a), float(b), float(c))
               for tt, a, b, c in zip(truth.t_s[::every], lat, lon, alt, strict=True) if t0 + tt <= t_end]
    metrics = {k: v for k, v in flight_metrics(s, t_cut, t_end, origin, home_enu).items() if k not in NOT_FLOWN}
    if t_cut is not None:
        metrics.update(echo_share(s, out / "uav_autopilot.tlog", t_cut))
    scenario_s = t_end - t0 if math.isfinite(t0) else 0.0
    # where the ground vehicle's roof marker truly was in the frames (the mount's aim): inside the image or not
    inside = [bool(np.all(np.isfinite(uv))) and 0.0 <= uv[0] < width_px and 0.0 <= uv[1] < height_px
              for _, uv in camera.captured]
    first = next((k for k, ok in enumerate(inside) if ok), None)
    seen = [float(np.hypot(uv[0] - intr.cx_px, uv[1] - intr.cy_px)) for (_, uv), ok in zip(camera.captured, inside,
                                                                                              strict=True) if ok]
    summary = {"wall_s": round(wall_s, 1), "physics_s": round(t_end, 2), "physics_steps": physics.steps,
               "sitl_rate_hz": physics.frame_rate_hz, "t0_s": round(t0, 2) if math.isfinite(t0) else None,
               "events_s": {k: round(v, 2) for k, v in events.items()}, "frames": camera.rendered,
               "frames_per_s": round(camera.rendered / scenario_s, 2) if scenario_s > 0 else None,
               "marker_in_view_share": round(sum(inside) / len(inside), 4) if inside else None,
               # from the scenario's start (the companion's first tick, the mount still at its default)
               "marker_acquired_s": round(camera.captured[first][0] - t0, 2) if first is not None else None,
               "marker_in_view_share_after": round(float(np.mean(inside[first:])), 4) if first is not None else None,
               "marker_off_centre_px_median": round(float(np.median(seen)), 1) if seen else None,
               "marker_off_centre_px_p95": round(float(np.percentile(seen, 95)), 1) if seen else None,
               "role_events": list(app.roles.events) if app is not None else [],
               "companion_sent": dict(app.autopilot_link.sent) if app is not None else {},
               "statustext": [[t, x] for t, x in s.texts]}
    run = {"version": RUN_VERSION, "scenario_dir": "scenario", "t_start_s": t_cut if t_cut is not None else t0,
           "t_end_s": t_end, "vehicles": {"uav": {"autopilot_tlog": "uav_autopilot.tlog"}},
           "ardupilot": {"uav": {"tlog": "uav_ardupilot.tlog", "binary": str(bins / "arducopter"),
                                 "mode": "truth-driven (JSON physics)", "replay": asdict(replay),
                                 "params": [str(p) for p in defaults], "extra_params": fw_params,
                                 **metrics}},
           "thresholds": {}, "summary": summary}
    return finish_run(out, run, "uav")


def copter_truth_ok(m: dict) -> bool:
    """The replay's verdict: our feed in GPS_RAW_INT after the cut, every EKF report from the cut +
    :data:`~sitl.ardupilot_copter.GPS_LOST_S` on accepting a horizontal position, no EKF failsafe."""
    return m.get("gps1_first_3d_fix_s") is not None and m.get("ekf_kept_share") == 1.0 \
        and m.get("ekf_reports_on_ours", 0) > 0 and not m.get("land_mode") and not m.get("failsafe_texts")


def copter_truth_lines(m: dict) -> list[str]:
    def f(key, fmt="{:.2f}"):
        v = m.get(key)
        return "-" if v is None else fmt.format(v)

    return [f"copter (truth-driven): own GPS (GPS2) cut at {f('gps2_cut_s', '{:.1f}')} s, its fix gone "
            f"{f('gps2_lost_s')} s later; our GPS_INPUT a 3-D fix in GPS_RAW_INT {f('gps1_first_3d_fix_s')} s after "
            f"the cut ({f('gps1_echo_share', '{:.0%}')} of its {m.get('gps1_reports_3d', 0)} 3-D reports then are our "
            "positions exactly)",
            f"copter (truth-driven): EKF3 kept a horizontal position in {f('ekf_kept_share', '{:.0%}')} of the "
            f"{m.get('ekf_reports_on_ours', 0)} reports from {GPS_LOST_S:g} s after the cut (only ours can give it "
            f"then); first loss {f('ekf_first_loss_s')} s; failsafe: {m.get('failsafe_texts') or 'none'}",
            f"copter (truth-driven): its own position vs the replayed truth {f('autopilot_median_error_m')} m median, "
            f"{f('autopilot_p95_error_m')} m p95, {f('autopilot_max_error_m')} m max"]
