"""Closed-loop runs of the UAV companion against the fake autopilot + gimbal, over real UDP.

``sitl`` hands the companion a simulated camera through the companion's camera port
(:class:`SimCamera` renders what the live fake gimbal looks at), plays the ground unit (FOLLOW_TARGET
from the ground vehicle's true position plus noise, sysid 2, on its own UDP socket) and steps
everything on one simulated clock, deterministically: fake autopilot, then ground unit, then one
companion tick. ``companion`` never imports ``sitl``; the MAVLink crosses real sockets.
"""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from companion.app import CompanionApp  # noqa: E402
from companion.config import CompanionConfig  # noqa: E402
from companion.ports import Frame  # noqa: E402
from shared.geometry.camera import pixel_from_ned_point  # noqa: E402
from shared.geometry.geodesy import geodetic_from_enu, ned_from_enu, ned_from_geodetic  # noqa: E402
from shared.geometry.rotations import euler_from_quat, quat_from_euler  # noqa: E402
from shared.mavlink.link import SimClock, SystemClock  # noqa: E402
from shared.mavlink.mavlink_decode import FOLLOW_ACCEL, FOLLOW_POS, FOLLOW_VEL  # noqa: E402
from shared.process.config import load_config  # noqa: E402
from sitl.assets import VEHICLE_HEIGHT_M  # noqa: E402
from sitl.fake_autopilot import FakeAutopilot  # noqa: E402
from sitl.net import free_udp_port  # noqa: E402 (the demo, the loops and tests import it from here)
from sitl.render import uav_intrinsics  # noqa: E402
from sitl.telemetry import BOOT_OFFSET_S  # noqa: E402


class SimCamera:
    """The companion's camera port backed by the fake autopilot's renderer: a frame every
    1/``fps`` s of simulated time, delivered ``latency_s`` after capture; ``stall`` windows
    (t0, t1) deliver nothing (a camera stall)."""

    def __init__(self, ap: FakeAutopilot, clock: SimClock, fps: float, latency_s: float = 0.0, stalls=()) -> None:
        self.ap, self.clock = ap, clock
        self.period_s = 1.0 / fps
        self.latency_s = latency_s
        self.stalls = [tuple(s) for s in stalls]
        self.next_capture_s = 0.0
        self.pending: list[Frame] = []
        self.captured: list[tuple[float, np.ndarray]] = []  # (t, true pixel of the roof marker or NaN)

    def _true_pixel(self) -> np.ndarray:
        k = self.ap.index(self.ap.t_s)
        pose = self.ap.camera_pose()
        tgt = self.ap.truth.ground_pos_enu[k].copy()
        tgt[2] = VEHICLE_HEIGHT_M
        uv, ok = pixel_from_ned_point(ned_from_enu(tgt), ned_from_enu(pose.position_enu_m), self.ap.uav_intrinsics,
                                      pose.yaw_rad, pose.pitch_rad, pose.roll_rad)
        return np.asarray(uv, float) if bool(np.all(ok)) else np.array([np.nan, np.nan])

    def read(self, timeout_s: float) -> Frame | None:
        now = self.clock.monotonic_s()
        if now + 1e-9 >= self.next_capture_s:
            self.next_capture_s += self.period_s
            if not any(a <= now < b for a, b in self.stalls):
                res = self.ap.render_uav_frame()
                self.pending.append(Frame(now, res.colour_bgr))
                self.captured.append((now, self._true_pixel()))
        if self.pending and now + 1e-9 >= self.pending[0].t_s + self.latency_s:
            return self.pending.pop(0)
        return None

    def close(self) -> None:
        pass


class WallClockCamera:
    """The camera port on the wall clock (real-time runs): renders the fake autopilot's live gimbal
    view at ``fps``, blocking in ``read`` until the next frame is due (the vision thread's job)."""

    def __init__(self, ap: FakeAutopilot, clock, fps: float) -> None:
        self.ap, self.clock, self.period_s = ap, clock, 1.0 / fps
        self.next_s = clock.monotonic_s()

    def read(self, timeout_s: float) -> Frame | None:
        now = self.clock.monotonic_s()
        if now < self.next_s:
            time.sleep(self.next_s - now)
        self.next_s = max(self.next_s + self.period_s, self.clock.monotonic_s())
        return Frame(self.clock.monotonic_s(), self.ap.render_uav_frame().colour_bgr)

    def close(self) -> None:
        pass


class GroundUnit:
    """Plays the ground vehicle's process: FOLLOW_TARGET (position = truth + noise, velocity and
    acceleration NED) at ``rate_hz`` from ``sysid`` to the companion's partner port."""

    def __init__(self, truth, origin, port: int, rate_hz: float = 10.0, sigma_m: float = 0.5, seed: int = 0,
                 sysid: int = 2) -> None:
        self.truth, self.origin = truth, origin
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=1)
        self.period_s = 1.0 / rate_hz
        self.sigma_m = sigma_m
        self.rng = np.random.default_rng([seed, 77])
        self.next_s = 0.0
        self.sent = 0
        self.received: list = []
        self.corrupt: dict | None = None

    def fields(self, t_s: float) -> dict:
        k = self.truth.index(t_s)
        p = self.truth.ground_pos_enu[k] + np.r_[self.rng.normal(0.0, self.sigma_m, 2), 0.0]
        lat, lon, alt = geodetic_from_enu(p, self.origin)
        v, a = ned_from_enu(self.truth.ground_vel_enu[k]), ned_from_enu(self.truth.ground_acc_enu[k])
        return {"timestamp": int(round((BOOT_OFFSET_S + t_s) * 1000)),
                "est_capabilities": FOLLOW_POS | FOLLOW_VEL | FOLLOW_ACCEL,
                "lat": int(round(float(lat) * 1e7)), "lon": int(round(float(lon) * 1e7)), "alt": float(alt),
                "vel": [float(c) for c in v], "acc": [float(c) for c in a], "attitude_q": [1.0, 0.0, 0.0, 0.0],
                "rates": [0.0, 0.0, 0.0], "position_cov": [self.sigma_m ** 2] * 3, "custom_state": 0}

    def step(self, t_s: float) -> None:
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                break
            if m.get_type() == "CAMERA_TRACKING_GEO_STATUS":
                self.received.append((t_s, m.to_dict()))
        if t_s + 1e-9 < self.next_s:
            return
        self.next_s += self.period_s
        f = self.fields(t_s)
        if self.corrupt:
            f.update(self.corrupt)
        self.conn.mav.send(self.conn.mav.follow_target_encode(**f))
        self.sent += 1

    def close(self) -> None:
        self.conn.close()


class SensorErrors:
    """Gauss-Markov (first-order, correlation time ``tau_s``) errors added to what the fake
    autopilot reports: gimbal pitch and yaw in GIMBAL_DEVICE_ATTITUDE_STATUS (rad) and the
    DISTANCE_SENSOR range (m), with the given 1-sigma steady-state spreads. Slowly varying, as a
    gimbal IMU's drift or a rangefinder over uneven ground: the EKF cannot average them away."""

    def __init__(self, ap: FakeAutopilot, sigma_pitch_rad: float, sigma_yaw_rad: float, sigma_range_m: float,
                 tau_s: float = 5.0, seed: int = 0) -> None:
        self.sigmas = np.array([sigma_pitch_rad, sigma_yaw_rad, sigma_range_m])
        self.tau_s = tau_s
        self.rng = np.random.default_rng([seed, 91])
        self.e = self.rng.normal(0.0, 1.0, 3) * self.sigmas
        self.t_s = 0.0
        self.ap = ap
        tel = ap.tel
        orig_gimbal, orig_range = tel.gimbal_device_attitude_status, tel.distance_sensor

        def gimbal_status(t_s, gimbal, gimbal_device_id=1):
            m = orig_gimbal(t_s, gimbal, gimbal_device_id)
            self._advance(ap.t_s)
            roll, pitch, yaw = euler_from_quat(m.q)
            m.q = [float(c) for c in quat_from_euler(roll, pitch + self.e[0], yaw + self.e[1])]
            return m

        def distance(s):
            m = orig_range(s)
            self._advance(ap.t_s)
            m.current_distance = int(round(max(m.current_distance + self.e[2] * 100.0, m.min_distance + 1)))
            return m

        tel.gimbal_device_attitude_status = gimbal_status
        tel.distance_sensor = distance

    def _advance(self, t_s: float) -> None:
        dt = t_s - self.t_s
        if dt <= 0:
            return
        a = math.exp(-dt / self.tau_s)
        self.e = a * self.e + math.sqrt(1 - a * a) * self.rng.normal(0.0, 1.0, 3) * self.sigmas
        self.t_s = t_s


@dataclass
class ClosedLoopRun:
    """Everything a closed-loop run produced."""

    app: CompanionApp
    ap: FakeAutopilot
    ground: GroundUnit
    camera: SimCamera
    clock: SimClock
    t_s: float = 0.0
    hooks: list = field(default_factory=list)

    def run_until(self, t_end_s: float, dt_s: float = 0.01) -> None:
        while self.t_s < t_end_s - 1e-9:
            self.t_s = round(self.t_s + dt_s, 6)
            self.ap.step(self.t_s)
            self.clock.set(self.t_s)
            for hook in self.hooks:
                hook(self)
            self.ground.step(self.t_s)
            self.app.step()

    def close(self) -> None:
        self.app.close()
        self.ground.close()
        self.ap.close()

    # --- measurements -------------------------------------------------------------------------
    def true_pixel_errors_px(self, t_from_s: float = 0.0) -> np.ndarray:
        """Distance of the true target pixel from the image centre per captured frame (NaN when the
        target was outside the image)."""
        intr = self.ap.uav_intrinsics
        out = []
        for t, uv in self.camera.captured:
            if t >= t_from_s:
                out.append(math.hypot(uv[0] - intr.cx_px, uv[1] - intr.cy_px))
        return np.asarray(out, float)

    def gps_input_errors_m(self, t_from_s: float = 0.0) -> np.ndarray:
        """Horizontal error (m) of every GPS_INPUT the fake autopilot received, against the UAV's truth."""
        errs = []
        origin = self.ap.origin
        for m in self.ap.received["GPS_INPUT"]:
            if m["t_s"] < t_from_s:
                continue
            k = self.ap.index(m["t_s"])
            p = ned_from_geodetic(m["lat"] * 1e-7, m["lon"] * 1e-7, origin.alt_m, origin)
            truth = ned_from_enu(self.ap.truth.uav_pos_enu[k])
            errs.append(math.hypot(p[0] - truth[0], p[1] - truth[1]))
        return np.asarray(errs, float)

    def geo_status_errors_m(self, t_from_s: float = 0.0) -> np.ndarray:
        """Horizontal error (m) of the CAMERA_TRACKING_GEO_STATUS the ground unit received."""
        errs = []
        origin = self.ap.origin
        for t, f in self.ground.received:
            if t < t_from_s:
                continue
            k = self.ap.index(t)
            p = ned_from_geodetic(f["lat"] * 1e-7, f["lon"] * 1e-7, origin.alt_m, origin)
            truth = ned_from_enu(self.ap.truth.ground_pos_enu[k])
            errs.append(math.hypot(p[0] - truth[0], p[1] - truth[1]))
        return np.asarray(errs, float)

    def gps_input_stream(self) -> list[tuple[float, str, dict]]:
        return [(m["t_s"], "GPS_INPUT", m) for m in self.ap.received["GPS_INPUT"]]


def gps_wiring(cfg: CompanionConfig) -> dict:
    """The fake autopilot's GPS wiring for a companion configuration, as an ArduPilot set up for it:
    GPS1 = the MAVLink GPS (GPS1_TYPE = 14, echoing GPS_INPUT in GPS_RAW_INT) and the receiver as
    GPS2, unless the companion reads its own fix from GPS_RAW_INT without feeding GPS_INPUT (then
    the receiver is GPS1 and there is no GPS2)."""
    if cfg.output.mode != "gps_input" and cfg.fallback.own_fix_message == "GPS_RAW_INT":
        return {"gps1": "receiver", "gps2": "none"}
    return {"gps1": "gps_input", "gps2": "receiver"}


def start_closed_loop(world, truth, assets, overrides=(), gps_denied_windows_s=(), fps: float = 10.0,
                      width_px: int = 640, height_px: int = 360, ground_sigma_m: float = 0.5, seed: int = 0,
                      camera_latency_s: float = 0.0, camera_stalls=(), gimbal_rate_timeout_s: float | None = 3.0,
                      ground_rate_hz: float = 10.0, ground_sysid: int = 2,
                      sensor_errors: tuple[float, float, float] | None = None,
                      gimbal_report: str = "stabilised") -> ClosedLoopRun:
    """Build the fake autopilot, the ground unit, the simulated camera and the companion (config
    defaults + ``overrides``, ``section.key=value``), ready to :meth:`ClosedLoopRun.run_until`.
    ``sensor_errors``: (sigma gimbal pitch rad, sigma gimbal yaw rad, sigma range m) of slowly
    varying errors in what the fake autopilot reports (:class:`SensorErrors`); None = exact.
    ``gimbal_report``: how the fake gimbal reports its attitude (see :class:`FakeAutopilot`)."""
    intr = uav_intrinsics(width_px, height_px)
    wiring = gps_wiring(load_config(CompanionConfig, None, list(overrides)))
    ap = FakeAutopilot(truth, world.origin, assets=assets, uav_intrinsics=intr,
                       gps_denied_windows_s=gps_denied_windows_s, gimbal_rate_timeout_s=gimbal_rate_timeout_s,
                       seed=seed, gimbal_report=gimbal_report, **wiring)
    if sensor_errors is not None:
        SensorErrors(ap, *sensor_errors, seed=seed)
    partner_port = free_udp_port()
    base = [f'autopilot.connection="udpout:127.0.0.1:{ap.port}"',
            f'partner.connection="udpin:127.0.0.1:{partner_port}"',
            'camera.source="external"', f"camera.width_px={width_px}", f"camera.height_px={height_px}",
            f"camera.hfov_deg={math.degrees(2 * math.atan(intr.cx_px / intr.fx_px))!r}"]
    cfg = load_config(CompanionConfig, None, base + list(overrides))
    clock = SimClock()
    camera = SimCamera(ap, clock, fps, camera_latency_s, camera_stalls)
    app = CompanionApp(cfg, clock, camera)
    ground = GroundUnit(truth, world.origin, partner_port, ground_rate_hz, ground_sigma_m, seed, ground_sysid)
    return ClosedLoopRun(app, ap, ground, camera, clock)


def run_realtime(world, truth, assets, duration_s: float, overrides=(), fps: float = 10.0, width_px: int = 640,
                 height_px: int = 360, until=None) -> tuple[CompanionApp, FakeAutopilot]:
    """The companion as a real process for ``duration_s`` of wall-clock time: the fake autopilot in
    its thread, the ground unit's FOLLOW_TARGET from a thread, the companion's vision thread on a
    :class:`WallClockCamera` and its control loop here. ``{ap_port}`` in an override is replaced
    by the fake autopilot's UDP port (e.g. for ``gimbal.mavsdk_connection``). ``until(app, ap)``:
    stop as soon as it holds (checked every 0.1 s), ``duration_s`` then being a time-out, so that a
    test waits for what it checks instead of for a wall time a loaded machine may not meet. Returns
    the (closed) app and fake autopilot for inspection."""
    intr = uav_intrinsics(width_px, height_px)
    wiring = gps_wiring(load_config(CompanionConfig, None, [o for o in overrides if "{ap_port}" not in o]))
    ap = FakeAutopilot(truth, world.origin, assets=assets, uav_intrinsics=intr, **wiring)
    clock = SystemClock()
    partner_port = free_udp_port()
    cfg = load_config(CompanionConfig, None, [
        f'autopilot.connection="udpout:127.0.0.1:{ap.port}"', 'camera.source="external"',
        f'partner.connection="udpin:127.0.0.1:{partner_port}"', f"camera.width_px={width_px}",
        f"camera.height_px={height_px}", *(o.replace("{ap_port}", str(ap.port)) for o in overrides)])
    app = CompanionApp(cfg, clock, WallClockCamera(ap, clock, fps))
    ground = GroundUnit(truth, world.origin, partner_port)
    done = threading.Event()

    def ground_loop():  # FOLLOW_TARGET at 10 Hz on the fake autopilot's time
        while not done.wait(0.02):
            ground.step(ap.t_s)

    def watch():
        while not done.wait(0.1):
            if until(app, ap):
                app.stop()
                return

    ap.start()
    threading.Thread(target=ground_loop, name="ground-unit", daemon=True).start()
    if until is not None:
        threading.Thread(target=watch, name="until", daemon=True).start()
    try:
        app.run(duration_s)
    finally:
        done.set()
        ap.stop()
        app.close()
        ground.close()
        ap.close()
    return app, ap
