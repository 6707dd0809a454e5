"""The output stage: what goes to the UAV autopilot is :class:`shared.mavlink.autopilot_feed.AutopilotFeed`
(the same feed and conformance rules as the ground process, re-exported here), and
CAMERA_TRACKING_GEO_STATUS for the ground unit. Every field set is checked finite before it is
handed to the link: no NaN is ever sent."""

from __future__ import annotations

import math

import numpy as np

from shared.geometry import units
from shared.geometry.accuracy import horizontal_accuracy_m
from shared.mavlink.autopilot_feed import AutopilotFeed, all_finite
from shared.mavlink.mavlink_decode import CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, CAMERA_TRACKING_STATUS_FLAGS_COASTING

__all__ = ["AutopilotFeed", "all_finite", "camera_tracking_geo_status_fields"]


UAV_VELOCITY_SIGMA_MPS = 0.2
"""1-sigma of the UAV's own horizontal velocity (its autopilot's EKF on GPS) per axis, added to the
relative filter's: the target's velocity is the UAV's plus the relative one."""


def camera_tracking_geo_status_fields(lat_deg: float, lon_deg: float, alt_amsl_m: float, cov_ne_m2,
                                      vel_ned_mps, dist_m: float, coasting: bool, cov_vel_ne_m2ps2=None) -> dict:
    """CAMERA_TRACKING_GEO_STATUS (276) for the tracked ground vehicle: degE7, m, m/s; heading
    unknown is sent as 0 with a pi accuracy (finite, never NaN). ``vel_acc``: the DRMS of
    ``cov_vel_ne_m2ps2`` (the relative filter's) with the UAV's own :data:`UAV_VELOCITY_SIGMA_MPS`;
    1 m/s when not given."""
    h_acc = horizontal_accuracy_m(cov_ne_m2)
    vel_acc = 1.0
    if cov_vel_ne_m2ps2 is not None:
        cv = np.asarray(cov_vel_ne_m2ps2, float)
        vel_acc = float(math.sqrt(max(cv[0, 0] + cv[1, 1], 0.0) + 2.0 * UAV_VELOCITY_SIGMA_MPS ** 2))
    v = [float(c) for c in vel_ned_mps]
    return {"tracking_status": CAMERA_TRACKING_STATUS_FLAGS_ACTIVE | (CAMERA_TRACKING_STATUS_FLAGS_COASTING
                                                                      if coasting else 0),
            "lat": units.degE7_from_deg(lat_deg), "lon": units.degE7_from_deg(lon_deg), "alt": float(alt_amsl_m),
            "h_acc": h_acc, "v_acc": 1.0, "vel_n": v[0], "vel_e": v[1], "vel_d": v[2], "vel_acc": vel_acc,
            "dist": float(dist_m), "hdg": 0.0, "hdg_acc": float(math.pi), "camera_device_id": 0}
