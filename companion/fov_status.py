"""CAMERA_FOV_STATUS (271): where the gimbal camera is and where the centre of its image lands on
the ground, from telemetry alone (no camera frame is needed for the boresight).

Inputs, all decoded at the boundary (:mod:`shared.mavlink.mavlink_decode`): GIMBAL_DEVICE_ATTITUDE_STATUS
(read with the configured per-gimbal attitude model, :mod:`shared.mavlink.gimbal_models`), the ATTITUDE
sample closest in autopilot boot time to the gimbal sample (a servo mount's report is a body-frame
demand: it must be composed with the attitude of the same instant), and GLOBAL_POSITION_INT
extrapolated with its velocity to the gimbal sample's boot time.

Ground altitude, flat ground, in the order the companion already uses: a fresh downward
DISTANCE_SENSOR (terrain under the vehicle), else the home altitude (HOME_POSITION when the
autopilot sent one, else GLOBAL_POSITION_INT ``alt - relative_alt``, which is the same number).

The message: ``time_boot_ms`` = the gimbal sample's autopilot boot time (the instant described);
camera lat/lon degE7 and alt mm AMSL; image-centre lat/lon/alt, or the spec's INT32_MIN ("at
infinity") when the line of sight does not reach the ground (the integer fields cannot carry NaN);
``q`` = the camera's earth-frame (NED) attitude, x along the boresight; hfov/vfov in degrees from
the camera intrinsics. Nothing is sent while an input is missing or stale (logged once, counted).
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from collections.abc import Callable

import numpy as np

from companion.inputs import Stamped, VehicleInputs
from companion.tracking_task import gimbal_rotation
from shared.estimation.cross_fix import height_above_target_m
from shared.geometry import units
from shared.geometry.rotations import R_ned_from_body_euler, quat_from_R
from shared.mavlink.gimbal_models import GimbalAttitudeModel, boresight_ground_point
from shared.mavlink.mavlink_decode import Rejected
from shared.process.log_once import log_once

log = logging.getLogger(__name__)

INT32_MAX = 2**31 - 1
INT32_MIN = -(2**31)
"""CAMERA_FOV_STATUS: INT32_MAX = unknown, INT32_MIN = at infinity (no ground intersection)."""
MAV_SENSOR_ROTATION_PITCH_270 = 25


def decode_home_position_alt_m(msg) -> float:
    """HOME_POSITION (242) altitude AMSL in m (mm on the wire); Rejected when it has no home."""
    if msg.latitude == 0 and msg.longitude == 0:
        raise Rejected("HOME_POSITION.nohome", "lat = lon = 0: no home set")
    alt_m = units.m_from_mm(msg.altitude)
    if not math.isfinite(alt_m) or abs(alt_m) > 20_000.0:
        raise Rejected("HOME_POSITION.range", f"home altitude {alt_m} m")
    return alt_m


class HistoryInputs(VehicleInputs):
    """:class:`VehicleInputs` that also keeps the last second of ATTITUDE and GLOBAL_POSITION_INT
    samples (so a gimbal sample can be paired with the attitude of its own instant) and the
    autopilot's HOME_POSITION altitude."""

    def __init__(self, *args, history_len: int = 64, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.history: dict[str, deque] = {"ATTITUDE": deque(maxlen=history_len),
                                          "GLOBAL_POSITION_INT": deque(maxlen=history_len)}
        self._history_t_boot_s: dict[str, deque] = {k: deque(maxlen=history_len) for k in self.history}
        """The kept samples' own boot times, in the same order (for :meth:`closest`)."""
        self.home_alt_amsl_m: float | None = None

    def reads(self) -> frozenset[str]:
        return super().reads() | {"HOME_POSITION"}

    def _stored(self, kind: str, stamped: Stamped) -> None:
        history = self.history.get(kind)
        if history is not None:
            history.append(stamped)
            self._history_t_boot_s[kind].append(stamped.sample.t_boot_s)

    def handle(self, msg, now_s: float) -> None:
        if msg.get_type() != "HOME_POSITION":
            super().handle(msg, now_s)
        elif msg.get_srcSystem() == self.autopilot_sysid:
            try:
                self.home_alt_amsl_m = decode_home_position_alt_m(msg)
            except Rejected as exc:
                self._refuse(self.rejected, exc.kind, exc.reason)

    def closest(self, kind: str, t_boot_s: float) -> Stamped | None:
        """The kept sample of ``kind`` whose own boot time is closest to ``t_boot_s`` (the first of
        equally close ones)."""
        ts = self._history_t_boot_s.get(kind)
        if not ts:
            return None
        return self.history[kind][int(np.argmin(np.abs(np.fromiter(ts, float, len(ts)) - t_boot_s)))]


class FovStatusTask:
    """Publishes CAMERA_FOV_STATUS at ``rate_hz`` through ``send(msg_name, fields)``."""

    def __init__(self, inputs: HistoryInputs, model, intrinsics, freshness, rate_hz: float,
                 send: Callable[[str, dict], None], camera_device_id: int = 0) -> None:
        self.inputs = inputs
        self._model = model
        """A :class:`GimbalAttitudeModel`, or a :class:`companion.gimbal_model_detect.GimbalModelSource`
        (``gimbal.model = "auto"``: nothing is sent until it knows the model)."""
        self.fresh = freshness
        self.period_s = 1.0 / rate_hz
        self._send = send
        self.camera_device_id = camera_device_id
        self.hfov_deg = math.degrees(2.0 * math.atan(intrinsics.width_px / 2.0 / intrinsics.fx_px))
        self.vfov_deg = math.degrees(2.0 * math.atan(intrinsics.height_px / 2.0 / intrinsics.fy_px))
        self.next_s: float | None = None
        self.sent = 0
        self.no_ground = 0
        self.skipped: Counter = Counter()
        self._logged: set[str] = set()
        self._last_gimbal_t_boot_s: float | None = None

    @property
    def model(self) -> GimbalAttitudeModel:
        return self._model if isinstance(self._model, GimbalAttitudeModel) else self._model.model

    def _skip(self, key: str, text: str) -> None:
        self.skipped[key] += 1
        log_once(log, self._logged, key, logging.WARNING,
                 "CAMERA_FOV_STATUS not sent: %s (logged once per reason; counted as %s)", text, key)

    def tick(self, now_s: float) -> None:
        if self.next_s is not None and now_s + 1e-9 < self.next_s:
            return
        self.next_s = now_s + self.period_s if self.next_s is None or self.next_s + self.period_s <= now_s \
            else self.next_s + self.period_s
        fields = self.fields(now_s)
        if fields is not None:
            self._send("CAMERA_FOV_STATUS", fields)
            self.sent += 1

    def ground_alt_amsl_m(self, now_s: float, R_ned_from_body, camera_alt_amsl_m: float, gp) -> float:
        rng = self.inputs.get("DISTANCE_SENSOR")
        age = self.inputs.age_s("DISTANCE_SENSOR", now_s)
        if rng is not None and age is not None and age <= self.fresh.height_max_age_s \
                and rng.orientation == MAV_SENSOR_ROTATION_PITCH_270:
            return camera_alt_amsl_m - height_above_target_m(0.0, 0.0, rng.distance_m, R_ned_from_body)
        if self.inputs.home_alt_amsl_m is not None:
            return self.inputs.home_alt_amsl_m
        return gp.alt_amsl_m - gp.relative_alt_m

    def fields(self, now_s: float) -> dict | None:
        """The message's fields from the latest gimbal sample, or None (reason logged once)."""
        g_age = self.inputs.age_s("GIMBAL_DEVICE_ATTITUDE_STATUS", now_s)
        if g_age is None or g_age > self.fresh.gimbal_status_max_age_s:
            self._skip("no_gimbal", "no fresh GIMBAL_DEVICE_ATTITUDE_STATUS")
            return None
        if not isinstance(self._model, GimbalAttitudeModel) and not self._model.known:
            self._skip("no_model", "the gimbal attitude model is not known yet (gimbal.model = \"auto\")")
            return None
        g = self.inputs.get("GIMBAL_DEVICE_ATTITUDE_STATUS")
        att_s = self.inputs.closest("ATTITUDE", g.t_boot_s)
        if att_s is None or abs(att_s.sample.t_boot_s - g.t_boot_s) > self.fresh.attitude_max_age_s:
            self._skip("no_attitude", "no ATTITUDE near the gimbal sample's boot time")
            return None
        gp_s = self.inputs.closest("GLOBAL_POSITION_INT", g.t_boot_s)
        if gp_s is None or abs(gp_s.sample.t_boot_s - g.t_boot_s) > self.fresh.position_max_age_s:
            self._skip("no_position", "no GLOBAL_POSITION_INT (the autopilot has no position) near the gimbal sample")
            return None
        att, gp = att_s.sample, gp_s.sample
        dt = g.t_boot_s - gp.t_boot_s
        v = np.asarray(gp.vel_ned_mps, float)
        cos_lat = math.cos(math.radians(gp.lat_deg))
        lat = gp.lat_deg + math.degrees(v[0] * dt / 6_378_137.0)
        lon = gp.lon_deg + math.degrees(v[1] * dt / (6_378_137.0 * max(cos_lat, 1e-6)))
        alt = gp.alt_amsl_m - v[2] * dt
        R_body = R_ned_from_body_euler(att.roll_rad, att.pitch_rad, att.yaw_rad)
        R = gimbal_rotation(self.model, g, att)
        ground_alt = self.ground_alt_amsl_m(now_s, R_body, alt, gp)
        hit = boresight_ground_point(lat, lon, alt, ground_alt, R)
        if hit is None:
            self.no_ground += 1
            lat_i = lon_i = alt_i = INT32_MIN
        else:
            lat_i, lon_i = units.degE7_from_deg(hit[0]), units.degE7_from_deg(hit[1])
            alt_i = units.mm_from_m(ground_alt)
        q = [float(c) for c in quat_from_R(R)]
        fields = {"time_boot_ms": int(round(g.t_boot_s * 1000.0)) & 0xFFFFFFFF,
                  "lat_camera": units.degE7_from_deg(lat), "lon_camera": units.degE7_from_deg(lon),
                  "alt_camera": units.mm_from_m(alt), "lat_image": lat_i, "lon_image": lon_i, "alt_image": alt_i,
                  "q": q, "hfov": float(self.hfov_deg), "vfov": float(self.vfov_deg),
                  "camera_device_id": self.camera_device_id}
        if not all(math.isfinite(c) for c in q) or not math.isfinite(fields["hfov"]):
            self._skip("nonfinite", "a non-finite attitude or field of view")
            return None
        return fields
