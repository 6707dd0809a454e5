"""Composition root of ``scenefix-companion``: wires the adapters and tasks from the config, and
runs them. No math here.

Two ways to run the same wiring:

- :meth:`CompanionApp.run` (a real process): a vision thread reads the camera port and runs the
  detector, handing results to the control loop through a bounded queue; the control loop runs
  in the calling thread at the gimbal setpoint rate on the wall clock. A slow frame or a stalled
  camera never delays a heartbeat or a setpoint.
- :meth:`CompanionApp.step` (simulated clock, deterministic): one control tick, with at most one
  frame read (timeout 0) and processed inline; the caller advances the clock (``sitl.closed_loop``).
"""

from __future__ import annotations

import logging
import math
import sys
import threading
import time

from companion.config import CompanionConfig
from companion.control_loop import CompanionLoop
from companion.echo import EchoDetector
from companion.fov_status import FovStatusTask, HistoryInputs
from companion.gimbal_client import GimbalClient
from companion.gimbal_model_detect import GimbalModelSource
from companion.link_task import AutopilotLinkTask
from companion.output import AutopilotFeed
from companion.positions import PositionSolver
from companion.roles import GROUND_POSITIONS_UAV, RoleSelector
from companion.tracking_task import MarkerTargetDetector, TargetTracker, VehicleClassTargetDetector
from shared.estimation.cross_fix import CrossFixNoise
from shared.geometry.accuracy import horizontal_accuracy_m
from shared.mavlink.link import MavLink, SystemClock
from shared.mavlink.signing import load_key
from shared.process.config import describe_config
from shared.process.health import HealthReporter, HealthSnapshot

log = logging.getLogger(__name__)


def _sender(link):
    return lambda name, fields: link.send(name, **fields)


class CompanionApp:
    """Builds every part from ``cfg``. ``camera``: a :class:`~shared.process.ports.CameraPort` of
    :class:`~companion.ports.Frame` (None = open ``cfg.camera.source`` with OpenCV); links and
    detector may be injected for tests."""

    def __init__(self, cfg: CompanionConfig, clock=None, camera=None, autopilot_link=None, partner_link=None,
                 detector=None) -> None:
        self.cfg = cfg
        self.clock = clock or SystemClock()
        for line in describe_config(cfg):  # -v shows it; --check-config prints it
            log.debug("config: %s", line)
        ap_cfg = cfg.autopilot
        self.autopilot_link = autopilot_link or MavLink(
            ap_cfg.connection, ap_cfg.source_system, ap_cfg.source_component, self.clock,
            heartbeat_timeout_s=ap_cfg.heartbeat_timeout_s,
            signing_key=load_key(ap_cfg.signing_key_file) if ap_cfg.signing_key_file else None)
        self.partner_link = partner_link
        if self.partner_link is None and cfg.partner.connection:
            # its own link: only the configured partner is heard on it
            self.partner_link = MavLink(
                cfg.partner.connection, ap_cfg.source_system, ap_cfg.source_component, self.clock,
                signing_key=load_key(cfg.partner.signing_key_file) if cfg.partner.signing_key_file else None,
                signing_link_id=1, allowed_sysids={cfg.partner.sysid})
        if camera is None and cfg.camera.source != "none":
            if cfg.camera.source == "external":
                raise ValueError("camera.source = 'external' needs a camera handed to CompanionApp")
            from companion.camera_opencv import OpenCvCamera

            camera = OpenCvCamera(cfg.camera.source, cfg.camera.width_px, cfg.camera.height_px, self.clock)
        self.camera = camera
        now = self.clock.monotonic_s
        send = _sender(self.autopilot_link)
        fb = cfg.fallback
        # what we send as GPS_INPUT is remembered: an own-fix report at that position is our echo
        self.echo = EchoDetector(fb.echo_tolerance_m, fb.echo_window_s)
        self.inputs = HistoryInputs(ap_cfg.target_system, cfg.partner.sysid, fb.own_fix_message, echo=self.echo)
        g = cfg.gimbal
        if g.backend == "mavsdk":
            from companion.gimbal_mavsdk import MavsdkGimbal

            self.gimbal = MavsdkGimbal(g.mavsdk_connection, g.mavsdk_system, g.mavsdk_component, g.limits, g.yaw_lock)
        else:
            self.gimbal = GimbalClient(send, now, ap_cfg.source_system, ap_cfg.source_component,
                                       ap_cfg.target_system, ap_cfg.target_component, g.limits, g.answer_timeout_s,
                                       g.retries, g.yaw_lock, g.setpoint_message)
        # which attitude model the gimbal's reports need: configured, or asked of the autopilot ("auto")
        self.gimbal_model = GimbalModelSource(g.model, send, now, ap_cfg.target_system, ap_cfg.target_component,
                                              g.answer_timeout_s, g.retries)
        self.feed = AutopilotFeed(self.echo.wrap(send, self.clock), cfg.output.mode, ap_cfg.target_system,
                                  cfg.output.satellites_visible)

        def on_handshake(reason: str) -> None:
            self.gimbal.start()
            self.gimbal_model.start()
            if reason == "reboot":
                self.feed.reset()

        self.link_task = AutopilotLinkTask(send, self.autopilot_link.send_heartbeat, now, ap_cfg.target_system,
                                           ap_cfg.target_component, cfg.streams.rates_hz(),
                                           ap_cfg.heartbeat_timeout_s, ap_cfg.stream_check_s, on_handshake)
        t = cfg.tracker
        self.tracker = TargetTracker(cfg.camera.intrinsics, t.gains, cfg.gimbal.limits.rate_max_rad_s, t.loop_delay_s,
                                     t.lost_after_s, t.feed_forward, t.los_rate_tau_s,
                                     math.radians(t.search_sweep_rate_deg_s), math.radians(t.search_half_width_deg),
                                     t.search_period_s, t.search_kp_per_s)
        if detector is None:
            detector = (VehicleClassTargetDetector(t.detector_model or None, min_confidence=t.detector_min_confidence)
                        if t.detector == "vehicle_class" else MarkerTargetDetector(t.marker_dictionary, t.marker_id))
        self.detector = detector
        n = cfg.noise
        noise = CrossFixNoise(math.radians(n.sigma_pitch_deg), math.radians(n.sigma_yaw_deg), n.sigma_height_m,
                              n.sigma_partner_position_m)
        self.solver = PositionSolver(self.inputs, noise, cfg.freshness, t.target_height_m, n.accel_noise_mps2_rthz,
                                     cfg.height.max_disagreement_m, cfg.height.max_disagreement_frac,
                                     n.look_correlation_s, n.sigma_velocity_floor_mps)
        self.roles = RoleSelector(cfg.fallback.role, cfg.fallback.own_fix_lost_s, cfg.fallback.own_fix_back_s)
        self.loop = CompanionLoop(cfg, self.clock, self.autopilot_link, self.partner_link, self.inputs,
                                  self.link_task, self.gimbal, self.tracker, self.detector, self.solver, self.roles,
                                  self.feed, self.gimbal_model)
        self.telemetry = None
        if cfg.telemetry.backend == "mavsdk":
            from companion.telemetry_mavsdk import MavsdkTelemetry

            t = cfg.telemetry
            self.telemetry = MavsdkTelemetry(t.mavsdk_connection, t.mavsdk_system, t.mavsdk_component, self.clock,
                                             autopilot_sysid=ap_cfg.target_system)
            self.loop.telemetry = self.telemetry
        self.health = HealthReporter(period_s=1.0)
        self.aerial = None
        if cfg.aerial.enabled:
            self.aerial = self._aerial_worker(cfg)
            self.loop.aerial = self.aerial
            self.loop.aerial_noise = self._aerial_noise(cfg)
        self.fov = None
        if cfg.camera.fov_status_hz > 0:
            self.fov = FovStatusTask(self.inputs, self.gimbal_model, cfg.camera.intrinsics, cfg.freshness,
                                     cfg.camera.fov_status_hz, send)
        self.loop.decode_only_what_is_read()
        self._stop = threading.Event()

    @staticmethod
    def _aerial_noise(cfg):
        from shared.geometry.aerial_ranging import AerialNoise

        a, n = cfg.aerial, cfg.noise
        return AerialNoise(a.sigma_outline_px, a.sigma_size_rel, math.radians(a.sigma_normal_deg),
                           math.radians(math.hypot(n.sigma_pitch_deg, n.sigma_yaw_deg) / math.sqrt(2.0)),
                           a.sigma_sign_position_m)

    def _aerial_worker(self, cfg, threaded: bool = False):
        """The aerial-sign recogniser (``[aerial]``); inline until :meth:`run` moves it to its thread.
        A database without sizes is refused here with a clear message (``ValueError``)."""
        from companion.aerial_task import AerialSignRecogniser, AerialWorker

        a = cfg.aerial
        det = None
        if a.detector_boxes:
            from shared.detector.backends import load_detector

            det = load_detector(a.detector_model or None)
        rec = AerialSignRecogniser(a.database, a.geofence_radius_m, a.frame_match_max_side_px or None, det)
        log.info("aerial ranging on: %s (%d photos), at most %.1f frames/s", a.database, len(rec.recogniser.db.photos),
                 a.rate_hz)
        return AerialWorker(rec, a.rate_hz, threaded)

    # --- simulated clock ---------------------------------------------------------------------
    def step(self, inline_vision: bool = True) -> None:
        if inline_vision and self.camera is not None:
            frame = self.camera.read(0.0)
            if frame is not None:
                self.loop.process_frame(frame)
        self.loop.step()
        if self.fov is not None:
            self.fov.tick(self.clock.monotonic_s())
        self.report_health(self.clock.monotonic_s())

    # --- real time -----------------------------------------------------------------------------
    def _vision_thread(self) -> None:
        stalled_since = None
        while not self._stop.is_set():
            try:
                frame = self.camera.read(0.5)
            except Exception:  # a camera driver error must not kill the process: log and retry
                log.exception("camera read failed")
                frame = None
            if frame is None:
                if stalled_since is None:
                    stalled_since = time.monotonic()
                    self.loop.camera_stalls += 1
                    log.warning("camera: no frame (stall); tracking coasts, then searches")
                self._stop.wait(0.05)
                continue
            if stalled_since is not None:
                log.info("camera: frames back after %.1f s", time.monotonic() - stalled_since)
                stalled_since = None
            self.loop.process_frame(frame)

    def run(self, duration_s: float | None = None) -> None:
        """Run until :meth:`stop` (or ``duration_s``): vision in a thread, control loop here."""
        # a CPU-bound vision thread may hold the GIL for the whole switch interval (5 ms by default):
        # hand it back sooner so the control loop wakes on time
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.001))
        vision = threading.Thread(target=self._vision_thread, name="companion-vision", daemon=True)
        if self.aerial is not None and self.aerial._thread is None:
            # real time: the aerial recogniser gets its own thread (a slow frame delays nothing)
            from companion.aerial_task import AerialWorker

            self.aerial = AerialWorker(self.aerial.recogniser, self.cfg.aerial.rate_hz, threaded=True)
            self.loop.aerial = self.aerial
        if self.camera is not None:
            vision.start()
        else:
            log.warning("camera.source = 'none': no vision, the gimbal is only negotiated and held")
        poll_s = 0.005  # link polling period; setpoints wake the loop exactly when due
        t_end = None if duration_s is None else self.clock.monotonic_s() + duration_s
        try:
            while not self._stop.is_set():
                self.loop.step()
                now = self.clock.monotonic_s()
                if self.fov is not None:
                    self.fov.tick(now)
                self.report_health(now)
                if t_end is not None and now >= t_end:
                    break
                wake = now + poll_s
                if self.loop.setpoints.next_s is not None:
                    wake = min(wake, self.loop.setpoints.next_s)
                self._stop.wait(max(wake - self.clock.monotonic_s(), 0.0))
        finally:
            self._stop.set()
            if vision.is_alive():
                vision.join(timeout=2.0)
            self.gimbal.stop()

    def stop(self) -> None:
        self._stop.set()

    # --- health ---------------------------------------------------------------------------------
    def health_snapshot(self, now_s: float) -> HealthSnapshot:
        """Who positions whom, how well, how old the inputs are, what was dropped."""
        roles, solver = self.roles, self.solver
        sigma = None
        if solver.ekf.initialised:
            sigma = horizontal_accuracy_m(solver.ekf.cov_position_ne_m2)
        if roles.role == GROUND_POSITIONS_UAV:
            # what the autopilot is told: the EKF's own plus the ground unit's error and the looks' floor (in a pair
            # run the EKF's 1.5-1.9 m stood here while GPS_INPUT claimed 6.8-8.0 m from a coasting ground unit)
            est = solver.uav_estimate(now_s, None, self.cfg.output.health_policy)
            if est is not None:
                sigma = horizontal_accuracy_m(est.cov_pos_ned_m2)
            fresh = solver.last_measured_uav_fix_t_s is not None and \
                now_s - solver.last_measured_uav_fix_t_s <= self.cfg.output.max_fix_age_s
            source = (solver.last_uav_fix_source or "other_vehicle") if fresh else \
                ("coasting" if solver.ekf.initialised else "none")
            reason = "own GPS lost: positioned from aerial signs (Eq. 10)" if source == "aerial_signs" else \
                "own GPS lost: positioned from the ground unit"
        else:
            source, reason, sigma = "own_fix", "", None  # the autopilot's own GPS; we only publish the target
        ap_age = None if self.link_task.last_autopilot_heartbeat_s is None else \
            now_s - self.link_task.last_autopilot_heartbeat_s
        dropped = sum(self.inputs.rejected.values()) + sum(self.inputs.ignored.values())
        for link in (self.autopilot_link, self.partner_link):
            if link is not None:
                dropped += sum(link.rejected.values())
        meas = None if solver.last_measured_uav_fix_t_s is None else now_s - solver.last_measured_uav_fix_t_s
        return HealthSnapshot("companion", now_s, source, sigma, meas, ap_age,
                              self.inputs.age_s("FOLLOW_TARGET", now_s), dropped,
                              {"role": roles.role, "gimbal": self.gimbal.mode.value}, reason)

    def report_health(self, now_s: float) -> None:
        if now_s < getattr(self, "_next_health_s", -1.0):
            return  # 10 Hz is plenty to notice a change of source; the report itself is 1 Hz
        self._next_health_s = now_s + 0.1
        line, nvf, text = self.health.update(self.health_snapshot(now_s), int(now_s * 1000))
        if line is None and text is None:
            return
        if line:
            log.info("status: %s", line)
        try:
            for fields in nvf:
                self.autopilot_link.send("NAMED_VALUE_FLOAT", **fields)
            if text:
                self.autopilot_link.send("STATUSTEXT", **text)
        except OSError as exc:  # a link down must not stop the loop; the link task notices
            log.debug("health report not sent: %s", exc)

    def close(self) -> None:
        self.stop()
        for link in (self.autopilot_link, self.partner_link):
            if link is not None:
                link.close()
        if self.camera is not None and hasattr(self.camera, "close"):
            self.camera.close()
        if hasattr(self.gimbal, "close"):
            self.gimbal.close()
        if self.aerial is not None:
            self.aerial.close()
        if self.telemetry is not None:
            self.telemetry.close()
