"""Composition root of ``scenefix-ground``: wires camera, vision stages, estimator and links from the
config, and runs them. No math here.

Two ways to run the same wiring:

- :meth:`GroundApp.step` (simulated clock, deterministic): poll both links, read at most one frame
  (timeout 0) and process it inline (IMU -> EKF, then the scene fix), send what is due; the caller
  advances the clock (``sitl.ground_loop``).
- :meth:`GroundApp.run` (a real process): a vision thread reads the camera and runs the slow
  stages; the calling thread polls the links and sends GPS_INPUT / VISION_POSITION_ESTIMATE,
  FOLLOW_TARGET and HEARTBEAT on time from the estimator (under a lock), so a slow frame or an
  unplugged camera never delays an output: the estimate coasts and its accuracy says so.

Links: the UAV link accepts only ``partner.uav_sysid`` and, with ``partner.signing_key_file``, only
messages signed with that key (unsigned, wrongly signed and replayed ones are dropped and counted);
``autopilot.signing_key_file`` signs towards the autopilot. Health (:mod:`shared.process.health`): a status
line at 1 Hz in the log and SF_* NAMED_VALUE_FLOATs to the autopilot, a STATUSTEXT when the fix
source changes (own_fix / other_vehicle / coasting / none), with the reason when degraded.
"""

from __future__ import annotations

import logging
import math
import sys
import threading
import time
from collections import Counter, deque

from ground.camera import EndOfRecording, FinalCameraError
from ground.config import GroundConfig
from ground.estimator import GroundEstimator
from ground.odometry import DepthOdometer
from ground.output import SafeSender
from ground.partner import decode_camera_tracking_geo_status, follow_target_fields, should_send_follow_target
from ground.scene_fix import SceneFixer, load_reference_poses
from ground.sources import ReconnectingCamera, open_camera_factory
from shared.geometry.accuracy import horizontal_accuracy_m
from shared.mavlink.autopilot_feed import AutopilotFeed, FixHealth
from shared.mavlink.link import MavLink, SystemClock
from shared.mavlink.mavlink_decode import Rejected, decode_system_time
from shared.mavlink.signing import load_key
from shared.process.config import describe_config
from shared.process.health import HealthReporter, HealthSnapshot
from shared.process.log_once import log_once
from shared.process.utc_clock import UtcClock

log = logging.getLogger(__name__)

HEALTH_RECENT_FIX_S = 3.0
"""A fix (scene or UAV) fused within this long makes it the reported fix source; older = coasting."""
IMU_CHUNK = 8
"""IMU samples per lock hold in the vision thread (the output loop interleaves between chunks)."""
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MSG_ID_SYSTEM_TIME = 2
AUTOPILOT_READS = frozenset({"HEARTBEAT", "SYSTEM_TIME"})
"""What :meth:`GroundApp._poll_links` reads from the autopilot link; the link skips the rest
before decoding (:meth:`shared.mavlink.link.MavLink.read_only`)."""


def autopilot_reads(signed: bool) -> frozenset:
    """What the ground's autopilot link decodes: :data:`AUTOPILOT_READS`, and on a signed link ATTITUDE
    too (a skipped signed frame is unverified and feeds no reboot detection; ATTITUDE carries the boot
    time and is streamed by default)."""
    return AUTOPILOT_READS | ({"ATTITUDE"} if signed else frozenset())


def _build_recogniser(scene_cfg):
    if not scene_cfg.database:
        log.warning("scene.database is empty: no scene fixes, only the UAV's cross fixes")
        return None
    from shared.scenedb.features import FeatureConfig
    from shared.scenedb.recognise import RecogniserConfig, open_recogniser

    # the recogniser's own resolutions: retrieval at the database's 320 px, matching on the 640x480 frame
    # (or on upsampled detector box crops)
    rc = RecogniserConfig(features=FeatureConfig(max_keypoints=scene_cfg.max_keypoints),
                          box_fallback_whole_frame=scene_cfg.whole_frame_fallback)
    # a tiled database: a window of tiles around the estimate, swapped in the background
    return open_recogniser(scene_cfg.database, rc, window_radius_m=scene_cfg.tile_window_m or None)


class GroundApp:
    """Builds every part from ``cfg``. ``camera``: a camera port (None = open ``cfg.camera``);
    links, recogniser and detector may be injected (tests, the simulator loop)."""

    def __init__(self, cfg: GroundConfig, clock=None, camera=None, autopilot_link=None, partner_link=None,
                 recogniser=None, detector=None) -> None:
        self.cfg = cfg
        self.clock = clock or SystemClock()
        for line in describe_config(cfg):
            log.debug("config: %s", line)  # -v shows it; --check-config prints it
        ap = cfg.autopilot
        self.autopilot_link = autopilot_link or MavLink(
            ap.connection, ap.source_system, ap.source_component, self.clock,
            heartbeat_timeout_s=ap.heartbeat_timeout_s,
            signing_key=load_key(ap.signing_key_file) if ap.signing_key_file else None)
        if hasattr(self.autopilot_link, "read_only"):
            # decode only what _poll_links reads (issue #25); on an unsigned link the reboot detection
            # (peers) still sees the boot time of every skipped message (CRC checked). On a signed one a
            # skipped frame is unverified and feeds nothing, so ATTITUDE (streamed by default, with
            # time_boot_ms) is read as well: a reboot is seen within its interval, not only when
            # SYSTEM_TIME is asked for again
            self.autopilot_link.read_only(autopilot_reads(bool(getattr(self.autopilot_link, "signing", False))))
        self.partner_link = partner_link
        p = cfg.partner
        if self.partner_link is None and p.connection:
            # its own link: only the configured UAV is heard on it (signed, when a key is configured)
            self.partner_link = MavLink(p.connection, ap.source_system, ap.source_component, self.clock,
                                        signing_key=load_key(p.signing_key_file) if p.signing_key_file else None,
                                        signing_link_id=1, allowed_sysids={p.uav_sysid})
        c = cfg.camera
        if camera is None:
            open_fn = open_camera_factory(c, self.clock)
        else:
            first = [camera]

            def open_fn():
                cam = first.pop() if first else camera
                return cam.reopen() if hasattr(cam, "reopen") else cam

        self.camera = ReconnectingCamera(open_fn, self.clock.monotonic_s, c.reconnect_min_s, c.reconnect_max_s,
                                         c.stall_timeout_s)
        self.recogniser = recogniser if recogniser is not None else _build_recogniser(cfg.scene)
        if detector is None and cfg.scene.detector == "onnx" and self.recogniser is not None:
            from shared.detector.backends import load_detector

            detector = load_detector(cfg.scene.detector_model or None)
        poses = load_reference_poses(cfg.scene.reference_poses) if cfg.scene.reference_poses else None
        self.fixer = SceneFixer(self.recogniser, cfg.scene, detector, poses) if self.recogniser is not None else None
        self.estimator = GroundEstimator(cfg)
        # a photo folder has no depth to run the odometer on
        e = cfg.ekf
        self.odometer = DepthOdometer(e.max_speed_mps, gyro_bias_sigma_rad_s=e.odometry_gyro_bias_sigma_rad_s,
                                      gyro_time_sigma_s=e.odometry_gyro_time_sigma_s,
                                      depth_sigma_at_1m_m=cfg.scene.depth_sigma_at_1m_m) \
            if e.depth_odometry and c.source != "frames" else None
        # UTC for GPS_INPUT: the host clock, or the rover autopilot's SYSTEM_TIME when the host's is
        # not set or is off it (shared.process.utc_clock); unknown -> GPS_INPUT says so (time_week 0)
        self.unix = UtcClock(self.clock)
        self.ap_send = SafeSender(self.autopilot_link, "autopilot")
        self.partner_send = SafeSender(self.partner_link, "partner") if self.partner_link is not None else None
        # GPS_INPUT yaw: the EKF's heading is the camera head's (it pans at stops), not the vehicle's:
        # sent as 0 = unknown. Vision estimates: withheld while LOST (ArduPilot ignores their covariance)
        self.output = AutopilotFeed(self.ap_send, ap.mode, ap.target_system, ap.satellites_visible, gps_id=ap.gps_id,
                                    send_yaw=False, withhold_vision_when_lost=True)
        self.lock = threading.RLock()
        self.counts: Counter = Counter()
        self.frame_index = 0
        self._next_output_s: float | None = None
        self._next_follow_s: float | None = None
        self._next_heartbeat_s: float | None = None
        self.health = HealthReporter(period_s=1.0)
        self._dropped = 0
        self._last_partner_rx_s: float | None = None
        self._ap_reboots = 0
        self._last_uav_fix_s: float | None = None
        self._pending_latency: deque = deque(maxlen=64)  # (t_frame_arrival_s, stage times) awaiting output
        self.latencies: deque = deque(maxlen=5000)  # (frame -> MAVLink s, {stage: s})
        self.published: deque = deque(maxlen=3000)  # (now_s, PositionEstimate): the last 10 min at 5 Hz
        self.published_count = 0
        self._stop = threading.Event()
        self.ended: str | None = None  # "end of recording ..." once a recording has played to its end
        self._fatal: Exception | None = None
        self._rejected_logged: set[str] = set()
        self.last_outcome = None
        self._scene_async = False  # real time (run): frames handed to the scene thread
        self._scene_cond = threading.Condition()
        self._scene_slot = None

    # --- inputs ----------------------------------------------------------------------------------
    def _poll_links(self, now_s: float) -> None:
        try:
            msgs = self.autopilot_link.poll()
        except Exception as exc:  # noqa: BLE001 - a dead serial port must not stop the estimates
            self.counts["autopilot_poll_errors"] += 1
            log.debug("autopilot poll failed: %s", exc)
            msgs = []
        tgt = self.cfg.autopilot.target_system
        for m in msgs:
            if m.get_srcSystem() != tgt:
                continue
            kind = m.get_type()
            if kind == "HEARTBEAT":
                self.counts["autopilot_heartbeats"] += 1
            elif kind == "SYSTEM_TIME":
                self.unix.on_system_time(decode_system_time(m).unix_s, now_s)
        if self.unix.autopilot_time_wanted(now_s):  # ArduPilot streams it only where SRn_EXTRA3 asks
            self._request_system_time()
        reboots = sum(p.reboots for (s, _), p in self.autopilot_link.peers.items() if s == tgt)
        if reboots != self._ap_reboots:
            self._ap_reboots = reboots
            log.warning("autopilot rebooted: announcing the origin again")
            self.output.reset()
        if self.partner_link is None:
            return
        try:
            msgs = self.partner_link.poll()
        except Exception as exc:  # noqa: BLE001
            self.counts["partner_poll_errors"] += 1
            log.debug("partner poll failed: %s", exc)
            return
        if msgs:
            self._last_partner_rx_s = now_s
        for m in msgs:
            if m.get_type() != "CAMERA_TRACKING_GEO_STATUS":
                continue
            if m.get_srcSystem() != self.cfg.partner.uav_sysid:
                self._refuse("CAMERA_TRACKING_GEO_STATUS.unknown_sysid", f"from sysid {m.get_srcSystem()}")
                continue
            try:
                fix = decode_camera_tracking_geo_status(m, now_s)
            except Rejected as exc:
                self._refuse(exc.kind, exc.reason)
                continue
            self.counts["uav_fixes_received"] += 1
            p = self.cfg.partner
            if not p.fuse_uav_fixes:
                continue
            if self._last_uav_fix_s is not None and now_s - self._last_uav_fix_s < p.uav_fix_min_interval_s:
                continue
            self._last_uav_fix_s = now_s
            with self.lock:
                self.estimator.add_uav_fix(fix, now_s)

    def _request_system_time(self) -> None:
        ap = self.cfg.autopilot
        self.counts["system_time_requests"] += 1
        self.ap_send("COMMAND_LONG", {"target_system": ap.target_system, "target_component": ap.target_component,
                                      "command": MAV_CMD_SET_MESSAGE_INTERVAL, "confirmation": 0,
                                      "param1": float(MSG_ID_SYSTEM_TIME), "param2": 1e6, "param3": 0.0,
                                      "param4": 0.0, "param5": 0.0, "param6": 0.0, "param7": 0.0})

    def _refuse(self, kind: str, text: str) -> None:
        self.counts[kind] += 1
        self._dropped += 1
        log_once(log, self._rejected_logged, kind, logging.WARNING,
                 "input ignored (%s): %s (logged once per kind; counted)", kind, text)

    def _origin_for(self, lat_deg: float, lon_deg: float):
        with self.lock:
            return self.estimator.ensure_origin(lat_deg, lon_deg)

    def process_frame(self, frame, now_s: float) -> None:
        """IMU of the frame into the EKF, the depth odometer's speed, then (every
        ``every_n_frames``) the scene fix. Stage times go to ``latencies`` with the frame -> MAVLink
        time once the next output has been sent."""
        t_arrival = time.perf_counter()
        stages = {}
        with self.lock:
            self.estimator.add_frame_time(frame.t_s, now_s)
        imu = frame.imu
        for i in range(0, max(len(imu), 1), IMU_CHUNK):  # the output loop never waits long for the lock
            with self.lock:
                self.estimator.add_imu(imu[i:i + IMU_CHUNK], now_s, new_batch=i == 0)
        t = time.perf_counter()
        stages["imu_ekf_s"] = t - t_arrival
        self.frame_index += 1
        self.counts["frames"] += 1
        if self.odometer is not None:
            try:
                speed = self.odometer.process(frame)
            except Exception:  # noqa: BLE001 - one bad frame must not stop the process
                self.counts["odometry_errors"] += 1
                log.exception("depth odometry failed on a frame")
                speed = None
            if speed is not None:
                with self.lock:
                    self.estimator.add_forward_speed(speed.speed_mps, speed.sigma_mps, now_s, speed.lateral_mps,
                                                     speed.sigma_lateral_mps, (speed.t0_s, speed.t1_s))
            t, stages["odometry_s"] = time.perf_counter(), time.perf_counter() - t
        if self.fixer is not None and (self.frame_index - 1) % self.cfg.scene.every_n_frames == 0:
            if self._scene_async:  # real time: the scene thread takes it when free (newest wins)
                with self.lock:
                    snap = self.estimator.motion_snapshot()
                with self._scene_cond:
                    if self._scene_slot is not None:
                        self.counts["scene_frames_superseded"] += 1
                    self._scene_slot = (frame, now_s, snap)
                    self._scene_cond.notify()
            else:
                self._scene_fix(frame, now_s, stages)
        stages["frame_total_s"] = time.perf_counter() - t_arrival
        self._pending_latency.append((t_arrival, stages))

    def _scene_thread(self) -> None:
        """Real time: the scene stages (detector, recogniser, ranging: the slow part) on the newest
        frame handed over, beside the vision thread, which keeps feeding every frame's IMU and
        odometer at the camera's rate. A fix made on an older frame is brought forward by what the
        INS says the vehicle did meanwhile (:meth:`GroundEstimator.bring_forward`)."""
        try:
            while not self._stop.is_set():
                with self._scene_cond:
                    while self._scene_slot is None and not self._stop.is_set():
                        self._scene_cond.wait(0.1)
                    if self._stop.is_set():
                        return
                    frame, t_frame_s, snap = self._scene_slot
                    self._scene_slot = None
                self.counts["scene_async"] += 1
                self._scene_fix(frame, t_frame_s, {}, snap)
        except Exception as exc:  # noqa: BLE001 - see _thread_failed
            self._thread_failed("scene", exc)

    def _scene_fix(self, frame, now_s: float, stages: dict, snapshot=False) -> None:
        """``snapshot``: False = inline (the EKF is at the frame's time); else the estimator's
        motion snapshot at the frame (None: not initialised then), and the fix is brought forward."""
        with self.lock:
            est = self.estimator.estimate(now_s, self.unix.now_unix_s(now_s))
            e = self.estimator.ekf
            # a provisional start's heading is what is in doubt: fixes then use their own (reference photo) heading.
            # Now's heading, as before. The frame's (the snapshot's) was tried: in one pair run the start then went
            # 1.9 m off claiming 0.66 m, and why was not found (tests/test_ground_heading_age.py)
            heading = (e.yaw_rad, e.sigma_yaw_rad) if e.initialised and self.estimator.confirmed \
                and e.sigma_yaw_rad < math.radians(20) else None
        prior = None if est is None else (est.lat_deg, est.lon_deg)
        prior_sigma = None if est is None else horizontal_accuracy_m(est.cov_pos_ned_m2)
        try:
            outcome = self.fixer.process(frame, self._origin_for, prior, prior_sigma, heading)
        except Exception:  # noqa: BLE001 - one bad frame must not stop the process
            self.counts["vision_errors"] += 1
            log.exception("scene fix stage failed on a frame")
            return
        self.last_outcome = outcome
        t = time.perf_counter()
        with self.lock:
            if outcome.fix is not None:
                if snapshot is False:
                    self.estimator.add_scene_fix(outcome.fix, now_s)
                else:
                    self.estimator.add_scene_fix(self.estimator.bring_forward(outcome.fix, snapshot),
                                                 self.clock.monotonic_s())
            elif outcome.heading_only is not None:
                # the head may have turned since the frame (it sweeps at the stops): the heading at the state's time
                heading = outcome.heading_only if snapshot is False else \
                    self.estimator.bring_heading_forward(outcome.heading_only, snapshot)
                if heading is not None:
                    self.estimator.add_heading(*heading, key=outcome.reference_key, now_s=now_s)
        stages.update(detect_s=outcome.times.detect_s, recognise_s=outcome.times.recognise_s,
                      range_fix_s=outcome.times.range_s, ekf_update_s=time.perf_counter() - t)

    # --- outputs ---------------------------------------------------------------------------------
    def _due(self, attr: str, now_s: float, period_s: float) -> bool:
        nxt = getattr(self, attr)
        if nxt is not None and now_s + 1e-9 < nxt:
            return False
        nxt = now_s + period_s if nxt is None or now_s - nxt > period_s else nxt + period_s
        setattr(self, attr, nxt)
        return True

    def _send_outputs(self, now_s: float) -> None:
        cfg = self.cfg
        if self._due("_next_heartbeat_s", now_s, 1.0):
            try:
                self.autopilot_link.send_heartbeat()
                if self.partner_link is not None:
                    self.partner_link.send_heartbeat()
            except (OSError, ConnectionError) as exc:
                self.counts["heartbeat_failed"] += 1
                log.debug("heartbeat not sent: %s", exc)
        out_due = self._due("_next_output_s", now_s, 1.0 / cfg.autopilot.rate_hz)
        follow_due = self.partner_send is not None and self._due("_next_follow_s", now_s,
                                                                 1.0 / cfg.partner.follow_target_rate_hz)
        if not (out_due or follow_due):
            return
        with self.lock:
            est = self.estimator.estimate(now_s, self.unix.now_unix_s(now_s))
            origin = self.estimator.origin
            reset_counter = self.estimator.reset_counter
            acc = self.estimator.accel_ned_mps2(now_s)
            rates = self.estimator.rates_frd_rad_s(now_s)
        if est is None:
            self._pending_latency.clear()  # nothing goes out for these frames
            if out_due:
                self.counts["no_estimate_yet"] += 1
                if self.counts["no_estimate_yet"] == 1:
                    log.info("no fix yet: nothing sent to the autopilot until the EKF starts")
            return
        if out_due:
            self.output.publish(est, origin, reset_counter)
            self.published.append((now_s, est))
            self.published_count += 1
            t_done = time.perf_counter()
            while self._pending_latency:
                t_arr, times = self._pending_latency.popleft()
                self.latencies.append((t_done - t_arr, times))
        if follow_due and should_send_follow_target(est):
            alt = cfg.vehicle.ground_alt_amsl_m if cfg.vehicle.ground_alt_amsl_m is not None else origin.alt_m
            try:
                fields = follow_target_fields(est, acc, rates, now_s, alt)
            except ValueError as exc:
                self.counts["follow_target_refused"] += 1
                log.error("FOLLOW_TARGET not sent: %s", exc)
                return
            self.partner_send("FOLLOW_TARGET", fields)

    # --- health ---------------------------------------------------------------------------------
    def health_snapshot(self, now_s: float) -> HealthSnapshot:
        """Where the fix comes from (own scene fix, the UAV's cross fix, coasting, none), how good
        what is sent is, how old the inputs are, what was dropped, and why it is degraded."""
        with self.lock:
            est_obj = self.estimator
            c = est_obj.counts
            last_scene, last_uav, last_fix = est_obj.last_scene_fix_s, est_obj.last_uav_fix_s, est_obj.last_fix_s
            initialised, confirmed = est_obj.initialised, est_obj.confirmed
            imu_gap = est_obj.imu_gap_s(now_s)
            health_age = est_obj.fusion.health_fix_age_s(now_s)
            counters = {"scene": c["scene_accepted"], "uav": c["uav_accepted"], "reloc": c["relocalisations"]
                        + c["provisional_restarts"], "frames": self.counts["frames"]}
            if initialised:  # the camera's heading and its sigma: what a coast's drift follows
                counters["hdg"] = f"{math.degrees(est_obj.ekf.yaw_rad) % 360:.1f}deg"
                counters["hdg_sd"] = f"{math.degrees(est_obj.ekf.sigma_yaw_rad):.1f}deg"
        est = self.published[-1][1] if self.published and now_s - self.published[-1][0] < 1.0 else None

        def recent(t):
            return t is not None and now_s - t <= HEALTH_RECENT_FIX_S

        if not initialised:
            source = "none"
        elif recent(last_scene) and (not recent(last_uav) or last_scene >= last_uav):
            source = "own_fix"
        elif recent(last_uav):
            source = "other_vehicle"
        else:
            source = "coasting"
        sigma = None if est is None else horizontal_accuracy_m(est.cov_pos_ned_m2)
        health = None if est is None else est.health
        counters["fix"] = "-" if health is None else health.name.lower()
        reason = ""
        if health is not FixHealth.HEALTHY:
            reason = self._degraded_reason(now_s, initialised, confirmed, imu_gap, sigma, last_fix, health_age)
        ap = self.cfg.autopilot
        ap_age = self.autopilot_link.heartbeat_age_s(ap.target_system, ap.target_component) \
            if hasattr(self.autopilot_link, "heartbeat_age_s") else None
        partner_age = None if self._last_partner_rx_s is None else now_s - self._last_partner_rx_s
        dropped = self._dropped
        for link in (self.autopilot_link, self.partner_link):
            if link is not None and hasattr(link, "rejected"):
                dropped += sum(link.rejected.values())
        meas = None if last_fix is None else now_s - last_fix
        return HealthSnapshot("ground", now_s, source, sigma, meas, ap_age, partner_age, dropped, counters, reason)

    def _degraded_reason(self, now_s, initialised, confirmed, imu_gap_s, sigma_m, last_fix_s, health_age_s) -> str:
        if not self.camera.connected:
            return "camera disconnected"
        if not self.estimator.has_imu and initialised:
            return "no IMU (photos): position only, between fixes the sigma grows"
        if self.estimator.has_imu and imu_gap_s > self.cfg.ekf.max_imu_gap_s:
            return f"no IMU for {imu_gap_s:.1f}s"
        if not initialised:
            o = self.last_outcome
            return "no start yet: waiting for 2 agreeing fixes" + ("" if o is None or o.fix is not None
                                                                    else f", last frame {o.reason}")
        if not confirmed:
            return "provisional: one survey photo"
        e = self.cfg.ekf
        if health_age_s > e.max_fix_age_s:  # the odometer carries a fix up to max_odometry_coast_s
            age = math.inf if last_fix_s is None else now_s - last_fix_s
            return (f"no fix for >{max(e.max_fix_age_s, e.max_odometry_coast_s):.0f}s"
                    if age > e.max_odometry_coast_s else f"no fix for >{e.max_fix_age_s:.0f}s, the odometer silent")
        if sigma_m is not None and sigma_m > e.healthy_max_hacc_m:
            o = self.last_outcome
            why = "" if o is None or o.fix is not None else f", {o.reason}"
            return f"sigma {sigma_m:.1f}m > {e.healthy_max_hacc_m:.1f}m{why}"
        return "heading uncertain"

    def report_health(self, now_s: float) -> None:
        """The 1 Hz status line in the log, SF_* NAMED_VALUE_FLOATs and, on a fix-source change, a
        STATUSTEXT to the autopilot (for its ground station)."""
        line, nvf, text = self.health.update(self.health_snapshot(now_s), int(now_s * 1000))
        if line:
            log.info("status: %s", line)
        for fields in nvf:
            self.ap_send("NAMED_VALUE_FLOAT", fields)
        if text:
            self.ap_send("STATUSTEXT", text)

    # --- simulated clock ---------------------------------------------------------------------------
    def step(self) -> None:
        now = self.clock.monotonic_s()
        self._poll_links(now)
        frame = self.camera.read(0.0)
        if frame is not None:
            self.process_frame(frame, now)
        self._send_outputs(now)
        self.report_health(now)

    # --- real time ---------------------------------------------------------------------------------
    def _vision_thread(self) -> None:
        try:
            while not self._stop.is_set():
                frame = self.camera.read(self.cfg.camera.read_timeout_s)
                if frame is None:
                    self._stop.wait(0.01 if self.camera.connected else 0.1)
                    continue
                self.process_frame(frame, self.clock.monotonic_s())
        except EndOfRecording as exc:
            log.info("%s: stopping", exc)
            self.ended = str(exc)
            self._stop.set()
        except FinalCameraError as exc:  # e.g. the recording is not there: no retrying for ever
            self._fatal = exc
            self._stop.set()
        except Exception as exc:  # noqa: BLE001 - a defect: the process ends (and its service restarts it)
            self._thread_failed("vision", exc)

    def _thread_failed(self, name: str, exc: Exception) -> None:
        """A worker thread died of an unexpected error (a defect, not a bad frame: those are caught per
        stage). Left alone, the output loop would go on publishing a state that no frame or IMU sample
        moves any more, in a process that looks alive to its service: instead it is logged, and
        :meth:`run` stops and raises it (exit status 1, ``Restart=on-failure``)."""
        log.critical("the %s thread failed (%s: %s): stopping the ground process", name, type(exc).__name__, exc,
                     exc_info=exc)
        if self._fatal is None:
            self._fatal = exc
        self._stop.set()

    def run(self, duration_s: float | None = None) -> None:
        """Run until :meth:`stop` (or ``duration_s``): vision in a thread, links and outputs here."""
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.001))
        scene = None
        if self.fixer is not None:
            self._scene_async = True
            scene = threading.Thread(target=self._scene_thread, name="ground-scene", daemon=True)
            scene.start()
        vision = threading.Thread(target=self._vision_thread, name="ground-vision", daemon=True)
        vision.start()
        t_end = None if duration_s is None else self.clock.monotonic_s() + duration_s
        try:
            while not self._stop.is_set():
                now = self.clock.monotonic_s()
                self._poll_links(now)
                self._send_outputs(now)
                self.report_health(now)
                if t_end is not None and now >= t_end:
                    break
                wake = min(x for x in (self._next_output_s, self._next_follow_s, now + 0.005) if x is not None)
                self._stop.wait(max(min(wake - self.clock.monotonic_s(), 0.005), 0.0))
        finally:
            self._stop.set()
            with self._scene_cond:
                self._scene_cond.notify_all()
            vision.join(timeout=5.0)
            if scene is not None:
                scene.join(timeout=5.0)
            self._scene_async = False
        if self._fatal is not None:
            raise self._fatal

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        self.stop()
        for link in (self.autopilot_link, self.partner_link):
            if link is not None:
                link.close()
        self.camera.close()
        if self.recogniser is not None and hasattr(self.recogniser, "close"):
            self.recogniser.close()
