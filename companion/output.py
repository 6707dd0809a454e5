"""The output stage: what goes to the UAV autopilot (GPS_INPUT, or SET_GPS_GLOBAL_ORIGIN +
VISION_POSITION_ESTIMATE) through the conformance rules shared with the ground process
(:mod:`shared.autopilot_feed`), and CAMERA_TRACKING_GEO_STATUS for the ground unit. Every field
set is checked finite before it is handed to the link: no NaN is ever sent."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np

from shared import units
from shared.autopilot_feed import (
    GpsInputConfig,
    PositionEstimate,
    gps_input_fields,
    odometry_fields,
    set_gps_global_origin_fields,
    vision_position_estimate_fields,
)

log = logging.getLogger(__name__)

CAMERA_TRACKING_STATUS_FLAGS_ACTIVE = 1
CAMERA_TRACKING_STATUS_FLAGS_COASTING = 8


def all_finite(fields: dict) -> bool:
    for v in fields.values():
        vals = v if isinstance(v, (list, tuple)) else [v]
        for x in vals:
            if isinstance(x, float) and not math.isfinite(x):
                return False
    return True


class AutopilotFeed:
    """Sends one estimate per call in the configured ``mode``: ``gps_input``, ``vision``
    (VISION_POSITION_ESTIMATE) or ``odometry`` (ODOMETRY, frame 20 / child 12, which ArduPilot
    prefers; an estimate without a velocity goes out as VISION_POSITION_ESTIMATE instead)."""

    def __init__(self, send: Callable[[str, dict], None], mode: str, target_system: int,
                 satellites_visible: int = 10) -> None:
        self._send = send
        self.mode = mode
        self.target_system = target_system
        self.gps_config = GpsInputConfig(satellites_visible=satellites_visible)
        self.origin_sent = False
        self.reset_counter = 0
        self.sent = 0
        self.refused = 0

    def reset(self) -> None:
        """After an autopilot reboot its EKF has no origin any more."""
        self.origin_sent = False

    def _checked_send(self, name: str, fields: dict) -> None:
        if not all_finite(fields):
            self.refused += 1
            log.error("%s with a non-finite field not sent: %s", name, fields)
            return
        self._send(name, fields)
        self.sent += 1

    def publish(self, est: PositionEstimate, origin) -> None:
        if self.mode == "gps_input":
            self._checked_send("GPS_INPUT", gps_input_fields(est, self.gps_config))
        elif self.mode in ("vision", "odometry"):
            if not self.origin_sent:
                self._checked_send("SET_GPS_GLOBAL_ORIGIN", set_gps_global_origin_fields(
                    self.target_system, origin.lat_deg, origin.lon_deg, origin.alt_m, est.t_boot_us))
                self.origin_sent = True
            if self.mode == "odometry" and est.vel_ned_mps is not None:
                self._checked_send("ODOMETRY", odometry_fields(est, self.reset_counter))
            else:
                self._checked_send("VISION_POSITION_ESTIMATE", vision_position_estimate_fields(est, self.reset_counter))


def camera_tracking_geo_status_fields(lat_deg: float, lon_deg: float, alt_amsl_m: float, cov_ne_m2,
                                      vel_ned_mps, dist_m: float, coasting: bool) -> dict:
    """CAMERA_TRACKING_GEO_STATUS (276) for the tracked ground vehicle: degE7, m, m/s; heading
    unknown is sent as 0 with a pi accuracy (finite, never NaN)."""
    cov = np.asarray(cov_ne_m2, float)
    h_acc = float(math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0)))
    v = [float(c) for c in vel_ned_mps]
    return {"tracking_status": CAMERA_TRACKING_STATUS_FLAGS_ACTIVE | (CAMERA_TRACKING_STATUS_FLAGS_COASTING
                                                                      if coasting else 0),
            "lat": units.degE7_from_deg(lat_deg), "lon": units.degE7_from_deg(lon_deg), "alt": float(alt_amsl_m),
            "h_acc": h_acc, "v_acc": 1.0, "vel_n": v[0], "vel_e": v[1], "vel_d": v[2], "vel_acc": 1.0,
            "dist": float(dist_m), "hdg": 0.0, "hdg_acc": float(math.pi), "camera_device_id": 0}
