"""Both vehicles on the real ArduPilot 4.7 firmware at once (``scenefix-sitl ardupilot --vehicle pair``,
:func:`run_pair`): ArduRover drives the scenario's route on scenefix-ground's GPS_INPUT alone while
ArduCopter follows it on scenefix-companion's, its own GPS cut; the two scenefix processes talk to each
other over the partner link as on the vehicles.

*Firmware-flown*, both: SITL's own rover and quad physics and controllers, two SITL processes side by
side (their own instance numbers, ``SYSID_THISMAV`` 2 and 1). The harness is the ground station of both
(serial 0) and the telemetry radio between them: every GLOBAL_POSITION_INT of the rover goes, as
received, to the copter, whose FOLLOW mode (``FOLL_ENABLE 1``, ``FOLL_SYSID 2``; the offset is where it
is when FOLLOW starts) flies after it. The rover's position there is its own EKF's, i.e. ours.

- The ground unit is the real :class:`ground.app.GroundApp` in its own threads on the rover's serial 1
  (:mod:`sitl.ardupilot_rover`: :class:`~sitl.ardupilot_rover.FirmwareGroundCamera` renders its D435i at
  the pose the rover's SIM_STATE reports, the head sweeping at every stop), ``partner.connection`` a UDP
  port the companion sends to: its cross fixes are the real companion's CAMERA_TRACKING_GEO_STATUS, not
  an emulation.
- The companion is the real :class:`companion.app.CompanionApp` on the copter's serial 1 (vision in its own
  thread), its camera (:class:`~sitl.ardupilot_copter.FirmwareCamera`) rendering the world at the copter's
  SIM_STATE pose through the firmware's servo mount, the ground vehicle drawn where the rover's SIM_STATE
  says it is at that moment; its FOLLOW_TARGET is the ground unit's.
- One clock for the world: both firmwares run at the same SIM_SPEEDUP (:class:`~sitl.ardupilot_copter.Pacer`
  lowers both when the harness lags), so the copter's camera shows the rover where it is at the same instant
  (the ground unit's camera draws no UAV). Each process is on its own vehicle's firmware clock (a
  :class:`~shared.mavlink.link.SimClock` set from its ATTITUDE), as on two real vehicles; each vehicle's tlogs
  and truth are on its own clock, so ``evaluate`` compares each with its own truth whatever the offset between
  the two boots (``summary.clock_offset_s``: copter minus rover; events ``*_s`` of the rover are on its clock,
  of the copter on its own).

The run: both boot (fast), the copter takes off on its own GPS to ``altitude_m`` beside the standing
rover while the ground process starts and the head sweeps; once the rover's EKF3 takes our position and
the copter is up, the copter goes to FOLLOW; ``track_s`` later its own GPS is cut (``cut_uav_gps``; without
the cut the UAV positions the rover throughout, the scheme's cross fixes); ``settle_s`` after that the
rover drives its AUTO mission (``legs`` stops); after the last stop the copter is sent home (RTL) and the
run ends when it has landed. The rover's verdict and evaluation window end at its last stop.

The run folder is a ``scenefix-sitl evaluate`` folder with both vehicles (``ground_*`` and ``uav_*``
tlogs, the two SITL logs, ``ardupilot.png`` of the rover and ``ardupilot_uav.png`` of the copter), its
``truth.csv`` on one grid but each vehicle's columns on its own clock; the ground's evaluation window
runs from the ground process's start to the rover's last stop, the UAV's from the cut (per-vehicle
windows in ``run.json``; no UAV window when its GPS is kept).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import re
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from shared.geometry.validation import require_finite, require_positive  # noqa: E402
from sitl.ardupilot import (  # noqa: E402
    COPTER_SYSID,
    DEFAULT_BIN,
    ENV_BIN,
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
    plot_run,
    rover_defaults,
)
from sitl.ardupilot_copter import (  # noqa: E402
    COPTER_PARAMS,
    LOOKS_CSV,
    MODE_GUIDED,
    MODE_LAND,
    MODE_RTL,
    CopterMonitor,
    FirmwareCamera,
    Pacer,
    echo_share,
    flight_metrics,
    read_parm,
    write_looks_csv,
)
from sitl.ardupilot_copter import MONITOR_TYPES as COPTER_TYPES  # noqa: E402
from sitl.ardupilot_rover import (  # noqa: E402
    MISSION_TYPES,
    MONITOR_STREAMS_HZ,
    ROVER_FLOWN_PARAMS,
    ROVER_MODE_AUTO,
    CameraHead,
    FirmwareGroundCamera,
    MissionUpload,
    drive_metrics,
    route_targets,
)

log = logging.getLogger(__name__)
M = mavutil.mavlink

COPTER_MODE_FOLLOW = 23
AERIAL_SCENES_M = 50.0
"""``PairRun.uav_aerial``: the aerial database holds the scenes within this distance of the rover's legs."""
AERIAL_FRAME_PX = (1280, 720)
LOST_END_S = 15.0
"""The drive ends when the rover's EKF3 has not used our position for this long (its failsafe holds it)."""


def lost_for(state, t_s: float) -> float:
    """How long (s) up to ``t_s`` the EKF reports have not accepted a horizontal position (0 if the last did)."""
    since = t_s
    for t, f in reversed(state.ekf):
        if ekf_accepts(f):
            break
        since = t
    return t_s - since
PAIR_COPTER_PARAMS = {
    **COPTER_PARAMS,
    "FOLL_ENABLE": 1,  # FOLLOW mode: after the vehicle whose GLOBAL_POSITION_INT comes from FOLL_SYSID
    "FOLL_SYSID": ROVER_SYSID,
}


@dataclass
class PairRun:
    """What the ground station asks of both (SI units)."""

    legs: int = 1
    """The rover's stops driven to after the acceptance."""
    dwell_s: float = 7.0
    altitude_m: float = 40.0
    home_from_ground_ne_m: tuple = (-8.0, 0.0)
    """The copter's home (take-off point) relative to the rover's start."""
    track_s: float = 10.0
    """In FOLLOW with its own GPS before the cut."""
    cut_uav_gps: bool = True
    """False: the copter keeps its own GPS throughout (it positions the rover: the UAV's cross fixes of
    the scheme, the real companion's); the rover drives ``track_s`` after FOLLOW starts."""
    settle_s: float = 10.0
    """After the cut, before the rover drives (the copter's EKF switches to our feed meanwhile)."""
    point_spacing_m: float = 5.0
    uav_aerial: bool = False
    """The companion's aerial sign ranging on (Eq. 9-10, ``[aerial]``): an aerial database of the scenes within
    :data:`AERIAL_SCENES_M` of the legs, surveyed at ``altitude_m`` with the UAV camera (``scenario/aerial``,
    :func:`sitl.aerial_survey.build_survey_databases`), and 1280 x 720 UAV frames as the aerial ranging needs
    (:func:`run_pair`'s ``width_px`` / ``height_px`` at least that)."""
    min_boot_s: float = 45.0
    """Both firmwares boot this long (the copter's gyro biases: ~43 s) at ``boot_speedup``."""
    boot_speedup: float = 10.0
    vision_speedup: float = 1.0
    """SIM_SPEEDUP of both once the cameras run, at most (:class:`~sitl.ardupilot_copter.Pacer` lowers it)."""
    max_step_s: float = 0.2
    accept_timeout_s: float = 120.0
    leg_timeout_s: float = 120.0
    wall_timeout_s: float = 1200.0

    def __post_init__(self) -> None:
        if not (isinstance(self.legs, int) and self.legs >= 1):
            raise ValueError(f"legs must be an integer >= 1, got {self.legs!r}")
        if not (self.dwell_s > 0 and float(self.dwell_s).is_integer()):
            raise ValueError(f"dwell_s must be a whole number of seconds > 0 (Rover's hold time), got {self.dwell_s!r}")
        require_positive(altitude_m=self.altitude_m, track_s=self.track_s, settle_s=self.settle_s,
                         point_spacing_m=self.point_spacing_m, boot_speedup=self.boot_speedup,
                         vision_speedup=self.vision_speedup, max_step_s=self.max_step_s,
                         accept_timeout_s=self.accept_timeout_s, leg_timeout_s=self.leg_timeout_s,
                         wall_timeout_s=self.wall_timeout_s)
        require_finite(min_boot_s=self.min_boot_s)


class TwoSpeedup:
    """One SIM_SPEEDUP for both firmwares (the :class:`~sitl.ardupilot_copter.Pacer`'s setter)."""

    def __init__(self, *monitors) -> None:
        self.monitors = monitors

    def __call__(self, speedup: float) -> None:
        for m in self.monitors:
            m.set_param("SIM_SPEEDUP", speedup)


def write_pair_truth_csv(path: Path, rover_truth: list, copter_truth: list, origin, grid_s: float = 0.02) -> None:
    """``truth.csv`` of both: ``rover_truth`` / ``copter_truth`` = (t_s, lat, lon, alt) per SIM_STATE, each on
    its own firmware's clock, interpolated onto one grid of ``grid_s`` (row time t: the rover at its time t,
    the copter at its time t; :mod:`sitl.evaluate` compares each vehicle with its own columns only). The grid
    spans both tracks; outside its own a vehicle's columns hold its end (each vehicle's evaluation window is
    kept inside its own track: :func:`own_span`)."""
    from shared.geometry.geodesy import enu_from_geodetic

    def track(rows):
        t = np.array([r[0] for r in rows], float)
        keep = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
        enu = np.array([enu_from_geodetic(lat, lon, alt, origin) for _, lat, lon, alt in rows], float).reshape(-1, 3)
        return t[keep], enu[keep]

    tg, g = track(rover_truth)
    tu, u = track(copter_truth)
    grid = np.arange(min(tg[0], tu[0]), max(tg[-1], tu[-1]) + grid_s / 2, grid_s)
    ge = [np.interp(grid, tg, g[:, i]) for i in range(2)]
    ue = [np.interp(grid, tu, u[:, i]) for i in range(3)]
    vn, ve = np.gradient(ge[1], grid), np.gradient(ge[0], grid)
    yaw = np.mod(np.arctan2(ve, vn), 2 * math.pi)
    lines = ["t_s,ground_e_m,ground_n_m,ground_vn_mps,ground_ve_mps,ground_yaw_rad,ground_stopped,"
             "uav_e_m,uav_n_m,uav_u_m"]
    for k, t in enumerate(grid):
        stopped = int(math.hypot(vn[k], ve[k]) < 0.05)
        lines.append(f"{t:.3f},{ge[0][k]:.3f},{ge[1][k]:.3f},{vn[k]:.3f},{ve[k]:.3f},{yaw[k]:.4f},{stopped},"
                     f"{ue[0][k]:.3f},{ue[1][k]:.3f},{ue[2][k]:.3f}")
    path.write_text("\n".join(lines) + "\n")


def own_span(rows: list, t0_s: float, t1_s: float) -> tuple[float, float]:
    """[``t0_s``, ``t1_s``] cut to the time span of one vehicle's SIM_STATE ``rows`` (its truth)."""
    if not rows:
        return t0_s, t1_s
    return max(t0_s, rows[0][0]), min(t1_s, rows[-1][0])


def pair_aerial_database(world, assets, folder: Path, legs: list, altitude_m: float, intrinsics,
                         progress: bool = False) -> tuple[Path, list[str]]:
    """(aerial database, its scene ids) for ``PairRun.uav_aerial``: the scenes within :data:`AERIAL_SCENES_M`
    of the ``legs``' route points (EN m; the rover's start as a leg of one point), surveyed from the ground
    (depth: the signs' sizes, Eq. 9) and from ``altitude_m`` with ``intrinsics``; built once per scenario
    folder and height."""
    from sitl.aerial_survey import build_survey_databases, scenes_near

    pts = np.concatenate([np.asarray(leg, float).reshape(-1, 2) for leg in legs])
    ids = scenes_near(world, pts, AERIAL_SCENES_M)
    if not ids:
        raise ValueError(f"uav_aerial: no scene within {AERIAL_SCENES_M:.0f} m of the rover's legs")
    folder = Path(folder) / f"h{altitude_m:.0f}m_{intrinsics.width_px}x{intrinsics.height_px}"
    aerial = folder / "aerial.sqlite"
    if not aerial.is_file():
        _, aerial = build_survey_databases(world, assets, folder, altitude_m, intrinsics, ids, progress=progress)
    return aerial, ids


def aerial_counts(companion) -> dict:
    """What the companion's aerial ranging did (``PairRun.uav_aerial``): the recogniser's counts (frames,
    ``scene_fixes``, ``signs_observed`` ...) and the solver's (``fixes``, ``fused``, ``sigma_too_large`` ...)."""
    if companion is None or companion.aerial is None:
        return {}
    rec = getattr(companion.aerial, "recogniser", None)
    return {"recogniser": dict(getattr(rec, "counts", {})), "solver": dict(companion.solver.aerial_counts)}


def run_pair(out: str | os.PathLike, bin_dir: str | os.PathLike | None = None, seed: int = 0,
             pair: PairRun | None = None, ground_overrides=(), companion_overrides=(), ground_fps: float = 5.0,
             uav_fps: float = 5.0, width_px: int = 640, height_px: int = 360, progress: bool = False) -> dict:
    """Both vehicles on the firmware into folder ``out`` (see the module notes); returns the evaluate
    record (``ground`` and ``uav`` with the ``autopilot_*`` keys) with ``ardupilot`` = ``{"ground": the
    drive's metrics, "uav": the flight's}``. ``seed``: the world (street preset) and the rover's first stop."""
    from companion.app import CompanionApp
    from companion.config import CompanionConfig
    from ground.app import GroundApp
    from ground.config import load_ground_config
    from shared.geometry.geodesy import enu_from_geodetic, geodetic_from_enu
    from shared.mavlink.link import SimClock
    from shared.process.config import load_config
    from sitl.assets import WorldAssets
    from sitl.closed_loop import free_udp_port
    from sitl.evaluate import RUN_VERSION
    from sitl.ground_loop import ensure_database
    from sitl.render import uav_intrinsics
    from sitl.survey import write_survey
    from sitl.telemetry import EPOCH_UNIX_US
    from sitl.trajectory import RoutePath
    from sitl.world import generate_world

    pair = pair or PairRun()
    out = Path(out)
    scenario_dir = out / "scenario"
    scenario_dir.mkdir(parents=True, exist_ok=True)
    bins = find_ardupilot_bin(bin_dir)
    if bins is None or not (bins / "arducopter").is_file() or not (bins / "ardurover").is_file():
        where = bin_dir or os.environ.get(ENV_BIN) or DEFAULT_BIN
        raise FileNotFoundError(f"no ArduPilot SITL binaries (ardurover and arducopter) in {where}")
    params_dir = bins.parent / "params"
    copter_defaults = [params_dir / "copter.parm", params_dir / "copter-servo-gimbal.parm",
                       params_dir / "gps-input.parm"]
    mount = {k: v for p in copter_defaults for k, v in read_parm(p).items() if k.startswith("MNT1_")}
    world = generate_world(seed, "street")
    origin = world.origin
    path = RoutePath(world.route_nodes_en_m)
    start = int(np.random.default_rng([int(seed), 11]).integers(0, len(path.stop_s)))  # as simulate_truth
    stop_idx = [(start + k) % len(path.stop_s) for k in range(pair.legs + 1)]
    stops_s = [float(path.stop_s[k]) for k in stop_idx]
    p0, h0, _ = path.eval(stops_s[0])
    rover_enu = np.array([float(p0[0, 0]), float(p0[0, 1]), 0.0])
    rover_home = geodetic_from_enu(rover_enu, origin)
    copter_home_enu = rover_enu + np.array([pair.home_from_ground_ne_m[1], pair.home_from_ground_ne_m[0], 0.0])
    copter_home = geodetic_from_enu(copter_home_enu, origin)
    legs = [route_targets(path, a, b, pair.point_spacing_m) for a, b in zip(stops_s, stops_s[1:], strict=False)]
    stops_en = [leg[-1] for leg in legs]
    assets = WorldAssets(world)
    if not (scenario_dir / "survey" / "manifest.csv").is_file():
        (scenario_dir / "survey" / "photos").mkdir(parents=True, exist_ok=True)
        write_survey(scenario_dir / "survey", world, assets, progress=progress)
    (scenario_dir / "world.json").write_text(world.dumps({"scenario": {
        "seed": seed, "preset": "street", "epoch_unix_us": EPOCH_UNIX_US,
        "mode": "ardupilot pair, firmware-flown", "start_stop": start,
        "stops_en_m": [[round(float(v), 3) for v in p] for p in stops_en],
        "copter_home_enu_m": [round(float(v), 3) for v in copter_home_enu]}}))
    db = ensure_database(scenario_dir, progress=progress)
    if pair.uav_aerial:
        width_px, height_px = max(width_px, AERIAL_FRAME_PX[0]), max(height_px, AERIAL_FRAME_PX[1])
        aerial_db, aerial_ids = pair_aerial_database(world, assets, scenario_dir / "aerial",
                                                     [[(float(rover_enu[0]), float(rover_enu[1]))], *legs],
                                                     pair.altitude_m, uav_intrinsics(width_px, height_px), progress)
        log.info("aerial ranging on: %s (scenes %s, surveyed at %.0f m)", aerial_db, ", ".join(aerial_ids),
                 pair.altitude_m)
        companion_overrides = ["aerial.enabled=true", f'aerial.database="{aerial_db.as_posix()}"',
                               "aerial.rate_hz=1.0", *companion_overrides]
    rover = ArduPilotSitl(bins / "ardurover", (float(rover_home[0]), float(rover_home[1]), float(origin.alt_m),
                                               math.degrees(float(h0[0])) % 360), rover_defaults(bins),
                          ROVER_FLOWN_PARAMS, model="rover", speedup=pair.boot_speedup,
                          keep_log=out / "ground_sitl.log", start_time_unix_s=EPOCH_UNIX_US * 1e-6)
    copter = ArduPilotSitl(bins / "arducopter", (float(copter_home[0]), float(copter_home[1]), float(origin.alt_m),
                                                 0.0), copter_defaults, PAIR_COPTER_PARAMS, model="+",
                           speedup=pair.boot_speedup,
                           keep_log=out / "uav_sitl.log",
                           start_time_unix_s=EPOCH_UNIX_US * 1e-6)
    tlogs = {k: TlogWriter(out / f"{k}.tlog", EPOCH_UNIX_US) for k in
             ("ground_autopilot", "ground_ardupilot", "uav_autopilot", "uav_ardupilot")}
    clock_g = SimClock(t0_unix_s=EPOCH_UNIX_US * 1e-6, t0_monotonic_s=0.0)
    clock_u = SimClock(t0_unix_s=EPOCH_UNIX_US * 1e-6, t0_monotonic_s=0.0)
    mon_r = mon_c = ground = companion = gcam = ucam = pacer = ground_thread = vision_thread = None
    stop = threading.Event()
    ground_error: list[BaseException] = []
    events: dict = {"stops_reached_s": []}
    rover_rows: list = []
    offsets = [math.inf, -math.inf]  # copter minus rover firmware time, once both run at the cameras' speed
    head = CameraHead(pair.dwell_s)
    wall0 = time.monotonic()
    switch_interval = sys.getswitchinterval()
    try:
        rover.start()
        copter.start()
        mon_r = CopterMonitor(connect_tcp(rover.port(0), MONITOR_SYSID, proc_alive=rover.alive),
                              tlogs["ground_ardupilot"], sysid=ROVER_SYSID, streams_hz=MONITOR_STREAMS_HZ,
                              types=COPTER_TYPES + MISSION_TYPES)
        mon_c = CopterMonitor(connect_tcp(copter.port(0), MONITOR_SYSID, proc_alive=copter.alive),
                              tlogs["uav_ardupilot"])
        r, c = mon_r.state, mon_c.state
        gcam = FirmwareGroundCamera(mon_r, assets, origin, head, ground_fps, seed)

        def rover_pose():
            sim = r.sim
            if sim is None:
                return None
            e, n, _ = enu_from_geodetic(sim["lat_deg"], sim["lon_deg"], sim["alt_m"], origin)
            return np.array([float(e), float(n), 0.0]), float(sim["yaw_rad"])

        intr = uav_intrinsics(width_px, height_px)
        ucam = FirmwareCamera(mon_c, assets, intr, origin, rover_enu, float(h0[0]), mount, uav_fps)
        ucam.vehicle_fn = rover_pose

        items = []
        for leg_pts in legs:
            for k, (e, n) in enumerate(leg_pts):
                lat, lon, _ = geodetic_from_enu([float(e), float(n), 0.0], origin)
                last_stop = leg_pts is legs[-1]
                items.append((float(lat), float(lon), pair.dwell_s if k == len(leg_pts) - 1 and not last_stop else 0.0))
        stop_seqs = list(np.cumsum([len(p) for p in legs]))
        mission = MissionUpload(mon_r, items)

        def on_rover(m, t_s):
            mission.take(m, t_s)
            if m.get_type() == "GLOBAL_POSITION_INT" and mon_c is not None and (m.lat or m.lon):
                mon_c.conn.write(m.get_msgbuf())  # the radio: the rover's own position to the copter's FOLLOW

        def on_rover_sim(t_s, sim):
            rover_rows.append((t_s, sim["lat_deg"], sim["lon_deg"], sim["alt_m"]))
            if gcam.enabled:
                gcam.push_imu(t_s, sim)

        mon_r.on_message = on_rover
        mon_r.on_sim_state = on_rover_sim
        partner_port = free_udp_port()
        gcfg = load_ground_config(None, [
            'camera.source="external"', f"vehicle.ground_alt_amsl_m={float(origin.alt_m)!r}",
            f'scene.database="{db.as_posix()}"', f"autopilot.target_system={ROVER_SYSID}",
            'autopilot.mode="gps_input"', f'autopilot.connection="tcp:127.0.0.1:{rover.port(1)}"',
            f'scene.reference_poses="{(scenario_dir / "survey" / "manifest.csv").as_posix()}"',
            f'partner.connection="udpin:127.0.0.1:{partner_port}"', f"partner.uav_sysid={COPTER_SYSID}",
            *ground_overrides])
        ccfg = load_config(CompanionConfig, None, [
            f'autopilot.connection="tcp:127.0.0.1:{copter.port(1)}"', f"autopilot.target_system={COPTER_SYSID}",
            f"autopilot.source_system={COPTER_SYSID}", f'partner.connection="udpout:127.0.0.1:{partner_port}"',
            f"partner.sysid={ROVER_SYSID}", 'camera.source="external"', f"camera.width_px={width_px}",
            f"camera.height_px={height_px}",
            f"camera.hfov_deg={math.degrees(2 * math.atan(intr.cx_px / intr.fx_px))!r}", *companion_overrides])
        pacer = Pacer(TwoSpeedup(mon_r, mon_c), pair.vision_speedup, floor=0.1, max_step_s=pair.max_step_s,
                      calm_s=2.0, missed_fn=lambda: gcam.missed + ucam.missed)

        def run_ground() -> None:
            try:
                ground.run()
            except BaseException as exc:  # noqa: BLE001 - handed to the harness's thread
                ground_error.append(exc)

        def vision() -> None:
            while not stop.is_set():
                frame = ucam.read(0.2)
                if frame is not None and companion is not None:
                    companion.loop.process_frame(frame)

        rphase, cphase, t_rphase, t_cphase, next_report, rest_since, leg = "boot", "boot", 0.0, 0.0, 0.0, None, 0
        while True:
            wall = time.monotonic() - wall0
            if wall > pair.wall_timeout_s:
                raise TimeoutError(f"pair run: {wall:.0f} s of wall time (rover {rphase!r} at {r.t_s:.1f} s, "
                                   f"copter {cphase!r} at {c.t_s:.1f} s)")
            for name, proc in (("ArduRover", rover), ("ArduCopter", copter)):
                if not proc.alive():
                    raise RuntimeError(f"{name} SITL exited: {proc.console()[-2000:]}")
            if ground_error:
                raise RuntimeError(f"the ground process failed: {ground_error[0]!r}") from ground_error[0]
            if ground_thread is not None and not ground_thread.is_alive():
                raise RuntimeError(f"the ground process stopped by itself (rover {rphase!r})")
            got = mon_r.poll() + mon_c.poll()
            mon_r.tick(wall)
            mon_c.tick(wall)
            if r.sim is not None:
                mission.tick(wall)
            if mission.accepted is False:
                raise RuntimeError(f"pair run: the rover refused the mission (MISSION_ACK type {mission.result})")
            tr, tc = r.t_s, c.t_s
            clock_g.set(tr)
            clock_u.set(tc)
            if companion is not None:
                companion.step(inline_vision=False)
            if pacer.speedup is not None and r.sim is not None and c.sim is not None:
                offsets[0], offsets[1] = min(offsets[0], tc - tr), max(offsets[1], tc - tr)
            # --- both boot; the processes power up with their vehicles
            if ground is None and f"SERIAL1 on TCP port {rover.port(1)}" in rover.console():
                link = RecordingMavLink(gcfg.autopilot.connection, gcfg.autopilot.source_system,
                                        gcfg.autopilot.source_component, clock_g,
                                        heartbeat_timeout_s=gcfg.autopilot.heartbeat_timeout_s,
                                        tlog=tlogs["ground_autopilot"], time_fn=clock_g.monotonic_s)
                try:
                    ground = GroundApp(gcfg, clock_g, gcam, autopilot_link=link)
                except BaseException:
                    link.close()
                    raise
            if companion is None and f"SERIAL1 on TCP port {copter.port(1)}" in copter.console() and tc > 1.0:
                ap = ccfg.autopilot
                link = RecordingMavLink(ap.connection, ap.source_system, ap.source_component, clock_u,
                                        heartbeat_timeout_s=ap.heartbeat_timeout_s, tlog=tlogs["uav_autopilot"],
                                        time_fn=clock_u.monotonic_s)
                companion = CompanionApp(ccfg, clock_u, ucam, autopilot_link=link)
                sys.setswitchinterval(min(switch_interval, 0.001))
                vision_thread = threading.Thread(target=vision, name="pair-vision", daemon=True)
                vision_thread.start()
            booted = (rphase == "boot" and cphase == "boot" and ground is not None and companion is not None
                      and tr >= pair.min_boot_s and tc >= pair.min_boot_s and r.sim is not None
                      and c.ekf_flags is not None and ekf_accepts(c.ekf_flags))
            if rphase == "boot" and max(tr, tc) > pair.min_boot_s + 60.0 and not booted:
                raise RuntimeError(f"pair run: not booted {pair.min_boot_s + 60:.0f} s in (rover SIM_STATE "
                                   f"{r.sim is not None}, copter EKF flags {c.ekf_flags}, processes "
                                   f"{ground is not None}/{companion is not None}; copter statustext {c.texts[-5:]})")
            if cphase in ("arming", "takeoff", "follow_asked") and tc - events.get(f"{cphase}_since_s", tc) > 60.0:
                raise RuntimeError(f"pair run: the copter stuck in {cphase!r} for 60 s (mode {c.mode}, armed "
                                   f"{c.armed}, statustext {c.texts[-5:]})")
            if booted:
                pacer.start(wall)  # both to the cameras' speed at once
                gcam.next_s = tr + 0.5
                gcam.enabled = True
                head.sweep(tr + 0.5)
                ground_thread = threading.Thread(target=run_ground, name="pair-ground", daemon=True)
                ground_thread.start()
                events["ground_start_s"] = tr
                mon_c.set_mode(MODE_GUIDED)
                mon_c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                rphase, cphase, t_rphase, t_cphase = "stand", "arming", tr, tc
                events["arming_since_s"] = tc
            # --- the copter
            if cphase == "arming":
                if c.armed:
                    mon_c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, pair.altitude_m)
                    events["takeoff_s"] = tc
                    ucam.enabled = True
                    cphase, t_cphase = "takeoff", tc
                    events["takeoff_since_s"] = tc
                elif tc - t_cphase > 5.0:
                    mon_c.set_mode(MODE_GUIDED)
                    mon_c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                    t_cphase = tc
            elif cphase == "takeoff" and c.gp is not None and c.gp["relative_alt_m"] >= pair.altitude_m - 1.5:
                events["at_altitude_s"] = tc
                cphase, t_cphase = "up", tc
            elif cphase == "up" and "accepted_s" in events:
                mon_c.set_mode(COPTER_MODE_FOLLOW)
                cphase, t_cphase = "follow_asked", tc
                events["follow_asked_since_s"] = tc
            elif cphase == "follow_asked":
                if c.mode == COPTER_MODE_FOLLOW:
                    events["follow_s"] = tc
                    cphase, t_cphase = "follow", tc
                elif tc - t_cphase > 3.0:
                    mon_c.set_mode(COPTER_MODE_FOLLOW)
                    t_cphase = tc
            elif cphase == "follow" and pair.cut_uav_gps and tc - t_cphase >= pair.track_s:
                mon_c.set_param("SIM_GPS1_ENABLE", 0)  # the UAV's own receiver goes (see run_copter)
                events["gps2_cut_s"] = tc
                cphase, t_cphase = "denied", tc
            elif cphase in ("follow", "denied") and rphase == "done":
                mon_c.set_mode(MODE_RTL)
                events["rtl_s"] = tc
                cphase, t_cphase = "rtl", tc
            elif cphase == "rtl" and ((not c.armed and tc - t_cphase > 3.0) or tc - t_cphase > 120.0):
                if not c.armed:
                    events["landed_s"] = tc
                break
            if c.mode == MODE_LAND and "land_mode_s" not in events and cphase != "boot":
                events["land_mode_s"] = tc  # an EKF failsafe lands the copter where it is
            # --- the rover (as sitl.ardupilot_rover.run_rover_flown)
            if rphase == "stand":
                accepted = r.ekf_flags is not None and ekf_accepts(r.ekf_flags)
                if accepted and "accepted_s" not in events:
                    events["accepted_s"] = tr
                ready = (cphase == "denied" and tc - t_cphase >= pair.settle_s) or \
                    (cphase == "follow" and not pair.cut_uav_gps and tc - t_cphase >= pair.track_s)
                if not head.busy(tr):
                    if "accepted_s" in events and mission.accepted and ready:
                        mon_r.set_mode(ROVER_MODE_AUTO)
                        mon_r.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                        rphase, t_rphase = "arming", tr
                    elif tr - events["ground_start_s"] > pair.accept_timeout_s and (
                            "accepted_s" not in events or not mission.accepted):
                        why = "never took our position" if "accepted_s" not in events else "has no mission"
                        raise RuntimeError(f"pair run: {pair.accept_timeout_s:.0f} s standing and ArduRover {why} "
                                           f"(flags {r.ekf_flags}, MISSION_ACK {mission.result})")
                    else:
                        head.sweep(tr)
            elif rphase == "arming":
                if r.armed and r.mode == ROVER_MODE_AUTO:
                    events["armed_s"] = tr
                    events.setdefault("leg_start_s", []).append(tr)
                    leg = 0
                    rphase, t_rphase = "drive", tr
                elif tr - t_rphase > 5.0:
                    events["arm_retries"] = events.get("arm_retries", 0) + 1
                    if events["arm_retries"] > 10:
                        raise RuntimeError("pair run: ArduRover would not arm in AUTO")
                    mon_r.set_mode(ROVER_MODE_AUTO)
                    mon_r.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                    t_rphase = tr
            elif rphase == "drive":
                seq = stop_seqs[leg]
                arrived = any(ts >= t_rphase and re.match(rf"Reached waypoint #{seq}\b", x) for ts, x in r.texts)
                if arrived or any(q == seq for _, q in mission.reached):
                    events["stops_reached_s"].append(tr)
                    if leg + 1 < len(legs):
                        head.sweep(tr)
                    rphase, t_rphase, rest_since = "arrive", tr, None
                elif tr - t_rphase > pair.leg_timeout_s or lost_for(r, tr) > LOST_END_S:
                    events["drive_end_s"] = tr
                    rphase = "done"  # the leg timed out, or EKF3 lost our position (Rover holds then)
            elif rphase == "arrive":
                slow = r.sim is not None and math.hypot(*r.sim["vel_ned_mps"][:2]) < 0.1
                rest_since = (tr if rest_since is None else rest_since) if slow else None
                if (rest_since is not None and tr - rest_since >= 1.0) or tr - t_rphase > 10.0:
                    if rest_since is None:
                        events["rest_timeouts"] = events.get("rest_timeouts", 0) + 1
                    events.setdefault("stops_stood_s", []).append(tr if rest_since is None else rest_since)
                    rphase = "done" if leg + 1 >= len(legs) else "dwell"
            elif rphase == "dwell" and not head.busy(tr) and any(q == stop_seqs[leg] for _, q in mission.reached):
                leg += 1
                events["leg_start_s"].append(tr)
                rphase, t_rphase = "drive", tr
            if progress and tr >= next_report:
                next_report = tr + 10.0
                print(f"  rover {tr:6.1f} s {rphase:6s} EKF {r.ekf_flags} GPS1 {r.gps1_fix} frames {gcam.rendered} | "
                      f"copter {tc:6.1f} s {cphase:8s} EKF {c.ekf_flags} GPS1 {c.gps1_fix} GPS2 {c.gps2_fix} "
                      f"frames {ucam.rendered} | wall {wall:6.1f} s", flush=True)
            pacer.step(tc, time.monotonic() - wall0)  # the copter's steps: its loop is the heavier
            if not got:
                time.sleep(0.0005)
        wall_s = time.monotonic() - wall0
    finally:
        stop.set()
        for cam in (gcam, ucam):
            if cam is not None:
                cam.enabled = False
        if ground is not None:
            ground.stop()
        if ground_thread is not None:
            ground_thread.join(timeout=15.0)  # its own vision and scene joins take up to 5 s each
            if ground_thread.is_alive():
                log.warning("the ground process's threads did not end within 15 s: closing its links anyway")
        for exc in ground_error:
            log.error("the ground process failed: %r", exc)
        if vision_thread is not None:
            vision_thread.join(timeout=5.0)
        sys.setswitchinterval(switch_interval)
        try:
            close_run(rover, ground, mon_r and mon_r.conn, tlogs["ground_autopilot"], tlogs["ground_ardupilot"])
        finally:
            close_run(copter, companion, mon_c and mon_c.conn, tlogs["uav_autopilot"], tlogs["uav_ardupilot"])
    t_ground = events.get("ground_start_s", 0.0)
    t_cut = events.get("gps2_cut_s")
    write_pair_truth_csv(scenario_dir / "truth.csv", rover_rows, c.truth, origin)
    if companion is not None:
        write_looks_csv(out / LOOKS_CSV, companion.solver, origin)
    # the rover's verdict ends where its drive does (its last stop): after it, it stands until the copter has
    # landed, where the run's scene has nothing to recognise and no UAV positions it any more
    t_drive_end = (events.get("stops_stood_s") or [events.get("drive_end_s", r.t_s)])[-1]
    drive = drive_metrics(dataclasses.replace(r, ekf=[(t, f) for t, f in r.ekf if t <= t_drive_end],
                                              truth=[row for row in r.truth if row[0] <= t_drive_end],
                                              texts=[(t, x) for t, x in r.texts if t <= t_drive_end]),
                          t_ground, origin, stops_en, events)
    drive["after_drive_texts"] = [[t, x] for t, x in r.texts if t > t_drive_end]
    drive["after_drive_ekf_kept_share"] = round(float(np.mean([ekf_accepts(f) for t, f in r.ekf if t > t_drive_end])),
                                                4) if any(t > t_drive_end for t, _ in r.ekf) else None
    flight = flight_metrics(c, t_cut, c.t_s, origin, copter_home_enu, None, events.get("follow_s"),
                            events.get("rtl_s"))
    flight = {k.replace("_guided_", "_follow_").replace("guided_leg_s", "follow_leg_s"): v for k, v in flight.items()
              if k != "waypoint_miss_m"}
    flight.update({"uav_gps_cut": pair.cut_uav_gps, "disarmed": not c.armed,
                   "disarmed_in_rtl": not c.armed and c.mode == MODE_RTL})
    if c.truth:
        end = np.asarray(enu_from_geodetic(*c.truth[-1][1:], origin), float)
        flight["landing_miss_m"] = round(float(np.hypot(*(end[:2] - copter_home_enu[:2]))), 2)
    if t_cut is not None:
        flight.update(echo_share(c, out / "uav_autopilot.tlog", t_cut))
    summary = {"wall_s": round(wall_s, 1), "rover_firmware_s": round(r.t_s, 2), "copter_firmware_s": round(c.t_s, 2),
               "clock_offset_s": [round(v, 3) for v in offsets] if math.isfinite(offsets[0]) else None,
               "events_s": {k: (round(v, 2) if isinstance(v, float) else v) for k, v in events.items()},
               "ground_frames": gcam.rendered, "uav_frames": ucam.rendered, **pacer.summary(),
               "scene_outcomes": dict(ground.fixer.counts) if ground is not None and ground.fixer else {},
               "ground_sent": dict(ground.autopilot_link.sent) if ground is not None else {},
               "companion_sent": dict(companion.autopilot_link.sent) if companion is not None else {},
               "role_events": list(companion.roles.events) if companion is not None else [],
               "aerial_counts": aerial_counts(companion),
               "rover_statustext": [[t, x] for t, x in r.texts], "copter_statustext": [[t, x] for t, x in c.texts]}
    g_span = own_span(rover_rows, t_ground, t_drive_end)
    u_span = own_span(c.truth, t_cut if t_cut is not None else t_ground, c.t_s)
    run = {"version": RUN_VERSION, "scenario_dir": "scenario", "t_start_s": min(g_span[0], u_span[0]),
           "t_end_s": max(g_span[1], u_span[1]),
           "vehicles": {"ground": {"autopilot_tlog": "ground_autopilot.tlog", "t_start_s": g_span[0],
                                   "t_end_s": g_span[1]},
                        # the UAV on our feed only once its own GPS is cut (kept: nothing of ours to evaluate)
                        **({"uav": {"autopilot_tlog": "uav_autopilot.tlog", "t_start_s": u_span[0],
                                    "t_end_s": u_span[1]}} if t_cut is not None else {})},
           "ardupilot": {
               "ground": {"tlog": "ground_ardupilot.tlog", "binary": str(bins / "ardurover"),
                          "mode": "firmware-flown (SITL rover physics), with the UAV", **drive},
               "uav": {"tlog": "uav_ardupilot.tlog", "binary": str(bins / "arducopter"),
                       "mode": "firmware-flown (SITL quad physics), following the rover", **flight},
               "pair": asdict(pair), "extra_params": {"rover": ROVER_FLOWN_PARAMS, "copter": PAIR_COPTER_PARAMS}},
           "thresholds": {}, "summary": summary}
    result = finish_run(out, run, "ground", attach=False)  # ardupilot.png: the rover
    if t_cut is not None:
        try:
            plot_run(out, "uav", "ardupilot_uav.png")  # and the copter on our feed
        except ImportError:
            pass
    result["ardupilot"] = {"ground": run["ardupilot"]["ground"], "uav": run["ardupilot"]["uav"]}
    result["summary"] = summary
    return result


def pair_ok(m: dict) -> bool:
    """The pair's verdict: the rover accepted our position, kept it to its last stop and reached every
    stop; the copter (when its GPS was cut) kept ours from cut + 7.1 s with no failsafe, and landed in RTL."""
    g, u = m.get("ground", {}), m.get("uav", {})
    fed = not u.get("uav_gps_cut", True) or (u.get("gps1_first_3d_fix_s") is not None
                                             and u.get("ekf_kept_share") == 1.0 and not u.get("land_mode")
                                             and not u.get("failsafe_texts"))
    return g.get("ekf_first_accept_s") is not None and g.get("ekf_kept_share") == 1.0 \
        and g.get("stops_reached") == g.get("stops_asked") and not g.get("failsafe_texts") and fed \
        and bool(u.get("disarmed_in_rtl"))


def pair_lines(m: dict) -> list[str]:
    from sitl.ardupilot_rover import rover_lines

    u = m.get("uav", {})

    def f(key, fmt="{:.2f}"):
        v = u.get(key)
        return "-" if v is None else fmt.format(v)

    return [*rover_lines(m.get("ground", {})),
            f"copter: own GPS (GPS2) cut at {f('gps2_cut_s', '{:.1f}')} s; our GPS_INPUT a 3-D fix in GPS_RAW_INT "
            f"{f('gps1_first_3d_fix_s')} s after; EKF3 kept a horizontal position in {f('ekf_kept_share', '{:.0%}')} "
            f"of {u.get('ekf_reports_on_ours', 0)} reports from 7.1 s after the cut to 2 m up in the descent; "
            f"failsafe: {u.get('failsafe_texts') or 'none'}",
            f"copter: its own position vs the truth {f('autopilot_median_error_m')} m median, "
            f"{f('autopilot_p95_error_m')} m p95 (FOLLOW {f('autopilot_follow_median_error_m')}, RTL "
            f"{f('autopilot_rtl_median_error_m')} m median); "
            f"{'landed and disarmed in RTL' if u.get('disarmed_in_rtl') else 'not disarmed in RTL'} "
            f"{f('landing_miss_m')} m from home"]
