"""The output stage: what goes to the UAV autopilot is :class:`shared.autopilot_feed.AutopilotFeed`
(the same feed and conformance rules as the ground process, re-exported here), and
CAMERA_TRACKING_GEO_STATUS for the ground unit. Every field set is checked finite before it is
handed to the link: no NaN is ever sent."""

from __future__ import annotations

import math

from shared import units
from shared.accuracy import horizontal_accuracy_m
from shared.autopilot_feed import AutopilotFeed, all_finite
from shared.mavlink_decode import CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, CAMERA_TRACKING_STATUS_FLAGS_COASTING

__all__ = ["AutopilotFeed", "all_finite", "camera_tracking_geo_status_fields"]


def camera_tracking_geo_status_fields(lat_deg: float, lon_deg: float, alt_amsl_m: float, cov_ne_m2,
                                      vel_ned_mps, dist_m: float, coasting: bool) -> dict:
    """CAMERA_TRACKING_GEO_STATUS (276) for the tracked ground vehicle: degE7, m, m/s; heading
    unknown is sent as 0 with a pi accuracy (finite, never NaN)."""
    h_acc = horizontal_accuracy_m(cov_ne_m2)
    v = [float(c) for c in vel_ned_mps]
    return {"tracking_status": CAMERA_TRACKING_STATUS_FLAGS_ACTIVE | (CAMERA_TRACKING_STATUS_FLAGS_COASTING
                                                                      if coasting else 0),
            "lat": units.degE7_from_deg(lat_deg), "lon": units.degE7_from_deg(lon_deg), "alt": float(alt_amsl_m),
            "h_acc": h_acc, "v_acc": 1.0, "vel_n": v[0], "vel_e": v[1], "vel_d": v[2], "vel_acc": 1.0,
            "dist": float(dist_m), "hdg": 0.0, "hdg_acc": float(math.pi), "camera_device_id": 0}
