"""The companion's control loop: one non-blocking ``step`` that polls the links, runs the link
task, the gimbal client, the tracker and the position solver, and sends what is due (heartbeat,
gimbal setpoints at the configured rate, the autopilot feed, CAMERA_TRACKING_GEO_STATUS).

Vision results arrive through a bounded queue filled by :meth:`CompanionLoop.process_frame`
(called by the vision thread, or inline in a simulated-clock run), so a slow frame never delays a
heartbeat or a setpoint. Timing is recorded for the benchmark: setpoint send times and the
frame-to-setpoint latency.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.gimbal_client import GimbalMode
from companion.output import camera_tracking_geo_status_fields
from companion.ports import put_newest
from companion.roles import GROUND_POSITIONS_UAV, UAV_POSITIONS_GROUND
from companion.tracking_task import gimbal_rotation
from shared.estimation.tracking import gimbal_yaw_rad
from shared.geometry.camera import R_GIMBAL_FROM_CAMERA
from shared.geometry.geodesy import geodetic_from_ned
from shared.process.utc_clock import UtcClock

log = logging.getLogger(__name__)

TELEMETRY_KINDS = frozenset({"ATTITUDE", "GLOBAL_POSITION_INT", "HIGHRES_IMU", "SCALED_IMU", "DISTANCE_SENSOR",
                             "GPS_RAW_INT", "GIMBAL_DEVICE_ATTITUDE_STATUS"})


def sample_times_s(t_rx_s, t_boot_s) -> np.ndarray:
    """Telemetry samples' own times on our clock (s): each one's boot time (the autopilot's stamp) plus
    the smallest delay among them, ``t_rx - t_boot`` of the one that came through fastest. A link or a
    loop that stalled delivers seconds of telemetry at once, every sample at one receive time: by receive
    time a frame taken after it was paired with the burst's oldest gimbal sample, seconds stale (at 40 m
    up and 1 deg/s of pan, a stale second is 0.7 m on the ground). Where the boot times go backwards in
    arrival order (a reboot) or do not advance (a sender without a clock): the receive times, as before."""
    t_rx = np.asarray(t_rx_s, dtype=float)
    t_boot = np.asarray(t_boot_s, dtype=float)
    if len(t_boot) < 2 or np.any(np.diff(t_boot) < 0) or t_boot[-1] <= t_boot[0]:
        return t_rx
    return t_boot + float(np.min(t_rx - t_boot))


@dataclass(frozen=True)
class VisionResult:
    """What the vision thread hands the control loop: frame time and the best detection (px)."""

    t_frame_s: float
    uv_px: tuple | None
    t_done_s: float


class Periodic:
    """Fixed-rate schedule on a clock: ``due(now)`` is True once per period (no drift)."""

    def __init__(self, rate_hz: float) -> None:
        self.period_s = 1.0 / rate_hz
        self.next_s: float | None = None

    def due(self, now_s: float) -> bool:
        if self.next_s is None:
            self.next_s = now_s + self.period_s
            return True
        if now_s + 1e-9 < self.next_s:
            return False
        self.next_s += self.period_s
        if self.next_s <= now_s:
            self.next_s = now_s + self.period_s
        return True


class CompanionLoop:
    """Wired by :mod:`companion.app`; every collaborator is injected."""

    def __init__(self, cfg, clock, autopilot_link, partner_link, inputs, link_task, gimbal, tracker, detector,
                 solver, roles, feed, gimbal_model=None) -> None:
        self.cfg = cfg
        self._health_policy = cfg.output.health_policy  # shared.process.health.FixHealthPolicy, built once
        self.clock = clock
        self.ap = autopilot_link
        self.partner = partner_link
        self._next_partner_heartbeat_s = -math.inf
        self.inputs = inputs
        self.link_task = link_task
        self.gimbal = gimbal
        self.tracker = tracker
        self.detector = detector
        self.solver = solver
        self.roles = roles
        self.feed = feed
        self.utc = UtcClock(clock)
        """UTC for GPS_INPUT: the host clock, or the autopilot's SYSTEM_TIME when the host's is not set
        or is off it; unknown -> GPS_INPUT says so (:mod:`shared.process.utc_clock`)."""
        if gimbal_model is None:
            from companion.gimbal_model_detect import GimbalModelSource

            gimbal_model = GimbalModelSource(cfg.gimbal.model, lambda name, fields: None, clock.monotonic_s,
                                             cfg.autopilot.target_system, cfg.autopilot.target_component)
        self.gimbal_model = gimbal_model
        """:class:`companion.gimbal_model_detect.GimbalModelSource`: the attitude model in use."""
        self._model_in_history = None
        self.results: queue.Queue = queue.Queue(maxsize=4)
        self.dropped_results = 0
        self.setpoints = Periodic(cfg.gimbal.setpoint_rate_hz)
        self.output = Periodic(cfg.output.rate_hz)
        self.publish = Periodic(cfg.partner.publish_rate_hz)
        self.gimbal_history: deque = deque(maxlen=64)  # (t_rx_s, t_boot_s, R_ned_from_gimbal)
        self.setpoint_times_s: deque = deque(maxlen=20000)
        self.latencies_s: deque = deque(maxlen=20000)
        self.pixel_errors_px: deque = deque(maxlen=20000)  # (frame time, px from the image centre)
        self.published = 0
        self.camera_stalls = 0
        self._pending_latency: float | None = None
        self._last_mode = gimbal.mode
        self._lock = threading.Lock()
        self.stale_gimbal_frames = 0
        inputs.imu_listeners.append(solver.on_imu)
        self.aerial = None
        """Optional :class:`companion.aerial_task.AerialWorker` (``[aerial] enabled``)."""
        self.aerial_noise = None

    def autopilot_reads(self) -> frozenset[str] | None:
        """The messages :meth:`_on_message` reads from the autopilot link: what its parts declare
        (inputs, link task, gimbal client, gimbal model source); None when a part says nothing."""
        parts = [getattr(self.inputs, "reads", None), getattr(self.link_task, "reads", None),
                 getattr(self.gimbal, "READS", None), getattr(self.gimbal_model, "READS", None)]
        reads = [p() if callable(p) else p for p in parts]
        if any(r is None for r in reads):
            return None
        return frozenset().union(*reads)

    def decode_only_what_is_read(self) -> None:
        """Tell the autopilot link to skip, before decoding, every message no part reads, and
        SCALED_IMU while HIGHRES_IMU (the same IMU) flows, unless SCALED_IMU is a stream the
        link task watches or the telemetry comes from MAVSDK (issue #25)."""
        reads = self.autopilot_reads()
        if reads is None or not hasattr(self.ap, "read_only"):
            return
        self.ap.read_only(reads, skipped_boot_times=False)  # the link task sees reboots in what it reads
        skip = getattr(self.inputs, "skip_duplicate_scaled_imu", None)
        if skip is not None and self.telemetry is None and "SCALED_IMU" not in self.link_task.rates_hz:
            self.ap.skip_when("SCALED_IMU", skip)

    # --- vision side (any thread) -------------------------------------------------------------
    def process_frame(self, frame) -> VisionResult:
        if self.aerial is not None:
            self.aerial.submit(frame.t_s, frame.image)  # never blocks (own thread, or rate-limited inline)
        dets = self.detector.detect(frame.image)
        res = VisionResult(frame.t_s, dets[0] if dets else None, self.clock.monotonic_s())
        if put_newest(self.results, res) is not None:  # counted when full, as before
            self.dropped_results += 1
        return res

    # --- control side ------------------------------------------------------------------------
    def _gimbal_R_at(self, t_s: float):
        """The gimbal rotation of the kept sample nearest frame time ``t_s`` by the sample's own time
        (:func:`sample_times_s`; ties: the earlier), None when none is within the gimbal's age limit."""
        hist = self.gimbal_history
        if not hist:
            return None
        times = sample_times_s([h[0] for h in hist], [h[1] for h in hist])
        d = np.abs(times - t_s)
        k = int(np.argmin(d))
        if d[k] > self.cfg.freshness.gimbal_status_max_age_s:
            return None
        return hist[k][2]

    @property
    def model(self):
        """The gimbal attitude model in use (configured, or decided from the autopilot)."""
        return self.gimbal_model.model

    telemetry = None
    """Optional second source of the UAV's state (:class:`companion.telemetry_mavsdk.MavsdkTelemetry`):
    when set, the same kinds from the pymavlink link are not used (no double counting)."""

    def _on_message(self, msg, from_autopilot: bool, from_telemetry: bool = False) -> None:
        now = self.clock.monotonic_s()
        kind = msg.get_type()
        if from_autopilot and self.telemetry is not None and not from_telemetry and kind in TELEMETRY_KINDS:
            self.link_task.dispatch(msg)
            return
        self.inputs.handle(msg, now)
        if from_autopilot and kind == "SYSTEM_TIME":
            st = self.inputs.latest.get("SYSTEM_TIME")
            if st is not None and st.t_rx_s == now:  # decoded (from our autopilot) just now
                self.utc.on_system_time(st.sample.unix_s, now)
        if from_telemetry:
            self._gimbal_history_update(msg, now)
            return
        if not from_autopilot:
            return
        self.link_task.dispatch(msg)
        gimbal_reads = getattr(self.gimbal, "READS", None)  # a part that says what it reads gets only that
        if gimbal_reads is None or kind in gimbal_reads:
            self.gimbal.handle(msg)
        model_reads = getattr(self.gimbal_model, "READS", None)
        if model_reads is None or kind in model_reads:
            self.gimbal_model.handle(msg)
        self._gimbal_history_update(msg, now)

    def _gimbal_history_update(self, msg, now: float) -> None:
        model = self.gimbal_model.model
        if self._model_in_history is not model:  # rotations read with another model: not reused
            self.gimbal_history.clear()
            self._model_in_history = model
        kind = msg.get_type()
        if kind == "GIMBAL_DEVICE_ATTITUDE_STATUS" and msg.get_srcSystem() == self.cfg.autopilot.target_system:
            g, att = self.inputs.get(kind), self.inputs.get("ATTITUDE")
            if g is not None and att is not None and self.inputs.t_rx(kind) == now \
                    and self.inputs.age_s("ATTITUDE", now) <= self.cfg.freshness.attitude_max_age_s:
                self.gimbal_history.append((now, g.t_boot_s, gimbal_rotation(model, g, att)))

    def own_fix_ok(self, now_s: float) -> tuple[bool, str]:
        fix, t = self.inputs.gps_fix_type, self.inputs.gps_fix_t_rx_s
        echo_t = self.inputs.echo_t_rx_s
        if echo_t is not None and now_s - echo_t <= 1.5 and (t is None or t <= echo_t):
            return False, f"{self.cfg.fallback.own_fix_message} echoes our GPS_INPUT (not an independent GPS)"
        if fix is None or t is None or now_s - t > 1.5:
            return False, f"no {self.cfg.fallback.own_fix_message}"
        if fix < self.cfg.fallback.min_fix_type:
            return False, f"GPS fix_type {fix} < {self.cfg.fallback.min_fix_type}"
        age = self.inputs.age_s("GLOBAL_POSITION_INT", now_s)
        if age is None or age > self.cfg.freshness.position_max_age_s:
            return False, "GLOBAL_POSITION_INT stale"
        return True, f"GPS fix_type {fix}"

    def step(self) -> None:
        """One control tick: never blocks."""
        for msg in self.ap.poll():
            self._on_message(msg, True)
        if self.telemetry is not None:
            for msg in self.telemetry.poll():
                self._on_message(msg, True, from_telemetry=True)
        if self.partner is not None:
            for msg in self.partner.poll():
                self._on_message(msg, False)
        now = self.clock.monotonic_s()
        self.link_task.tick()
        self._partner_heartbeat(now)
        if self.link_task.link_up:
            self.gimbal.tick()
            self.gimbal_model.tick()
        self._watch_gimbal_mode()
        ok, why = self.own_fix_ok(now)
        role = self.roles.update(now, ok, why if not ok else "own fix back")
        if role == UAV_POSITIONS_GROUND and ok:
            self.solver.on_own_position(now)
        if self.setpoints.due(now):  # first: the setpoint is the deadline that matters
            self._send_setpoint(now)
        while not self.results.empty():  # the common case, no frame, without raising queue.Empty
            try:
                res = self.results.get_nowait()
            except queue.Empty:
                break
            self._on_result(res, role, now)
        if self.aerial is not None:
            for m in self.aerial.poll():
                self._on_aerial(m, role, now)
            self.aerial.prior_latlon_deg = self._aerial_prior()
        if self.output.due(now) and role == GROUND_POSITIONS_UAV and self.cfg.output.mode != "none" \
                and self.link_task.link_up:
            self.solver.propagated_uav_fix(now)  # Eq. 18 between looks (no-op right after a look)
            est = self.solver.uav_estimate(now, self.utc.now_unix_s(now), self._health_policy)
            if est is not None:
                self.feed.publish(est, self.solver.origin)
        if self.publish.due(now) and role == UAV_POSITIONS_GROUND:
            self._publish_target(now)

    def _watch_gimbal_mode(self) -> None:
        if self.gimbal.mode is self._last_mode:
            return
        if self.gimbal.mode is GimbalMode.MOUNT_FALLBACK:
            g, att = self.inputs.get("GIMBAL_DEVICE_ATTITUDE_STATUS"), self.inputs.get("ATTITUDE")
            if g is not None and att is not None:
                R = gimbal_rotation(self.model, g, att)
                pitch = math.asin(max(-1.0, min(1.0, -float(R[2, 0]))))  # boresight elevation
                self.gimbal.sync_mount_target(pitch, gimbal_yaw_rad(R) - att.yaw_rad)
        self._last_mode = self.gimbal.mode

    def _on_result(self, res: VisionResult, role: str, now_s: float) -> None:
        if now_s - res.t_frame_s > self.cfg.camera.max_frame_age_s:
            log.debug("frame %.3f s old dropped", now_s - res.t_frame_s)
            return
        R = self._gimbal_R_at(res.t_frame_s)
        if res.uv_px is not None and R is None:
            self.stale_gimbal_frames += 1
            if self.stale_gimbal_frames == 1 or self.stale_gimbal_frames % 100 == 0:
                log.warning("GIMBAL_DEVICE_ATTITUDE_STATUS stale or missing at a detection (%d so far): no "
                            "line of sight, no Eq. 16 fix", self.stale_gimbal_frames)
        look = self.tracker.on_frame(res.t_frame_s, res.uv_px, R)
        if res.uv_px is not None:
            intr = self.tracker.intrinsics
            err_px = math.hypot(res.uv_px[0] - intr.cx_px, res.uv_px[1] - intr.cy_px)
            self.pixel_errors_px.append((res.t_frame_s, err_px))
            self._pending_latency = res.t_frame_s
        if look is not None:
            self.solver.on_look(look, role, now_s)

    def _aerial_prior(self) -> tuple[float, float] | None:
        """The UAV's current estimate (EKF, else the autopilot's position) for the aerial geofence."""
        s = self.solver
        if s.origin is None:
            return None
        if s.ekf.initialised:
            lat, lon, _ = geodetic_from_ned(np.array([*s.ekf.position_ne_m, 0.0]), s.origin)
            return float(lat), float(lon)
        gp = self.inputs.get("GLOBAL_POSITION_INT")
        return None if gp is None else (float(gp.lat_deg), float(gp.lon_deg))

    def _on_aerial(self, m, role: str, now_s: float) -> None:
        a = self.cfg.aerial
        R = self._gimbal_R_at(m.t_frame_s)
        R_cam = None if R is None else R @ R_GIMBAL_FROM_CAMERA
        recs = self.solver.on_aerial(m, R_cam, self.tracker.intrinsics, self.aerial_noise, role, now_s,
                                     a.max_sigma_m, a.altitude_gate_m, math.radians(a.min_depression_deg),
                                     a.min_facing_cos)
        for r in recs:
            log.debug("aerial_signs: sign %s range %.1f m (1-sigma %.1f), fix %s%s", r.feature_id, r.fix.range_m,
                      r.fix.sigma_range_m, "fused" if r.fused else "not fused: ", r.reason)

    def _send_setpoint(self, now_s: float) -> None:
        if self.gimbal.mode not in (GimbalMode.MANAGER, GimbalMode.MOUNT_FALLBACK):
            return
        R = self._gimbal_R_at(now_s)
        cmd = self.tracker.command(now_s, R, self.solver.partner_cue(now_s) if R is not None else None)
        yaw_rate, pitch_rate = cmd.yaw_rate_rad_s, cmd.pitch_rate_rad_s
        if not (math.isfinite(yaw_rate) and math.isfinite(pitch_rate)):
            log.error("non-finite rate command not sent")
            yaw_rate = pitch_rate = 0.0
        if self.gimbal.mode is GimbalMode.MOUNT_FALLBACK:
            att = self.inputs.get("ATTITUDE")  # the mount's yaw is in the vehicle frame
            if att is not None:
                yaw_rate -= att.rates_frd_rad_s[2]
        if self.gimbal.command_rates(yaw_rate, pitch_rate):
            self.setpoint_times_s.append(now_s)
            if self._pending_latency is not None and cmd.frame_t_s == self._pending_latency:
                self.latencies_s.append(now_s - self._pending_latency)
                self._pending_latency = None
                if len(self.latencies_s) >= 10 and len(self.latencies_s) % 10 == 0:
                    lat = float(np.median(list(self.latencies_s)[-50:]))
                    self.tracker.set_loop_delay(lat + self.setpoints.period_s)

    def _partner_heartbeat(self, now_s: float) -> None:
        """HEARTBEAT at 1 Hz on the partner link (its own; none when the ground unit is heard on the
        autopilot link, which the link task heartbeats): the ground unit's shipped link listens
        (``udpin``) and can answer only a peer it has heard from. Before, the companion sent nothing there
        until it had a target estimate, which needs the ground unit's FOLLOW_TARGET first: with the ground
        on ``udpin`` the link never started (both vehicles on the real firmware, 2026-12-21: "FOLLOW_TARGET
        is never received", the copter's EKF failsafe 8 s after its own GPS was cut)."""
        if self.partner is None or now_s < self._next_partner_heartbeat_s:
            return
        self._next_partner_heartbeat_s = now_s + 1.0
        try:
            self.partner.send_heartbeat()
        except OSError as exc:  # the partner's network down: the loop goes on, the link task does not care
            log.debug("partner heartbeat not sent: %s", exc)

    def _publish_target(self, now_s: float) -> None:
        est = self.solver.target_estimate(now_s)
        if est is None:
            return
        lat, lon, alt, cov, vel, dist, cov_vel = est
        coasting = self.solver.relative.t_look_s is not None and now_s - self.solver.relative.t_look_s > 0.5
        fields = camera_tracking_geo_status_fields(lat, lon, alt, cov, vel, dist, coasting, cov_vel)
        if not all(math.isfinite(v) for v in fields.values() if isinstance(v, float)):
            log.error("CAMERA_TRACKING_GEO_STATUS with a non-finite field not sent")
            return
        link = self.partner if self.partner is not None else self.ap
        link.send("CAMERA_TRACKING_GEO_STATUS", **fields)
        self.published += 1
