"""What the companion sends: the UAV's position for GPS_INPUT / VISION_POSITION_ESTIMATE
(:meth:`Estimates.uav_estimate`, from its EKF with the looks' floor and the partner's own error) and
the ground vehicle's for CAMERA_TRACKING_GEO_STATUS (:meth:`Estimates.target_estimate`, the UAV's
own position plus the relative vector, Eq. 17-18). One job, taken out of
:class:`companion.positions.PositionSolver`, which flushes the IMU before each call. Pure."""

from __future__ import annotations

import math

import numpy as np

from shared.geometry.accuracy import horizontal_accuracy_m
from shared.geometry.geodesy import geodetic_from_ned
from shared.mavlink.autopilot_feed import ECHO_ALT, ECHO_VEL_DOWN, ECHO_YAW, PositionEstimate
from shared.process.health import FixHealthPolicy

MAX_SIGMA_VEL_MPS = 0.7
"""Above this velocity sigma (per axis) the velocity is reported unknown (GPS_INPUT ignore flags):
only fixes spread over time shrink it from the prior (as the ground's ``MAX_SIGMA_VEL_MPS``)."""

VELOCITY_FLOOR_SIGMA_MPS = 0.3
"""The UAV's reported velocity sigma per horizontal axis is at least this (``noise.sigma_velocity_floor_mps``).
The EKF integrates the IMU levelled with the autopilot's ATTITUDE. On ArduCopter 4.7 SITL flying on our
feed (the test flight of ``tests/test_ardupilot_copter.py``), after the UAV's GPS was cut that tilt
was 0.2-0.6 deg off the simulator's for tens of seconds: 0.03-0.1 m/s^2 of false horizontal
acceleration, which the EKF's bias states (a random walk of 1e-3 m/s^2/sqrt(s)) do not follow. Without
a floor the velocity sent was off by 0.20-0.24 m/s median, 0.55-0.74 m/s p95, with a steady
+0.1-0.3 m/s north, against the EKF's claim of 0.16 m/s per axis (speed_accuracy 0.22-0.23):
error / claim median 0.86-1.02, 12-17 % beyond twice the claim (three flights). 0.3 m/s per axis is a
2-D Gaussian whose p95 (2.45 sigma) is that p95.

It also weakens a loop. The autopilot's EKF fuses the velocity with its own IMU at the weight the claim
gives (per axis ``max(speed_accuracy, EK3_VELNE_M_NSE)``, 0.3 m/s by default on Copter); its attitude
follows our velocity's error and comes back to us in ATTITUDE. With a floor of 0.32 m/s (three flights,
alternating with the three without) the velocity error fell to 0.18-0.22 m/s median, 0.43-0.55 m/s p95
(error / claim 0.40-0.49, 0 % beyond 2x: conservative), our position error to 0.49-0.69 m median (without:
0.60-0.75), and the autopilot's own to 0.80-1.05 m median, 1.80-2.22 m p95 (without: 1.12-1.38 m, 2.36-2.98 m).
Raising the bias random walk instead (0.015, one flight) made it worse: velocity error / claim 1.57, 38 %
beyond 2x, the autopilot 15 m off in the last 2 m of the descent. Not sending the velocity at all
(IGNORE_VEL_HORIZ, one flight, with EK3_SRC1_VELXY 3) is far worse: ArduPilot keeps the GPS's last velocity
(zero) and fuses it, the autopilot's position 4.8 m median, 106 m p95 off."""


class Estimates:
    """The outputs from ``inputs`` (:class:`companion.inputs.VehicleInputs`), ``frame``
    (:class:`companion.uav_track.LocalFrame`), ``track`` (:class:`companion.uav_track.UavTrack`),
    ``relative`` (:class:`shared.estimation.relative_filter.RelativeFilter`) and ``looks``
    (:class:`companion.looks.Looks`, its floor)."""

    def __init__(self, inputs, freshness, frame, track, relative, looks,
                 sigma_velocity_floor_mps: float = VELOCITY_FLOOR_SIGMA_MPS) -> None:
        self.inputs = inputs
        self.velocity_floor_var_m2ps2 = sigma_velocity_floor_mps ** 2
        self.fresh = freshness
        self.frame = frame
        self.track = track
        self.relative = relative
        self.looks = looks

    def target_estimate(self, now_s: float):
        """(lat, lon, alt, cov_ne, vel_ned, range, cov_vel_ne) of the ground vehicle now: the UAV's own position
        plus the relative vector propagated since the last look (Eq. 17-18); None when too old."""
        r = self.relative.relative_ned_m()
        gp = self.inputs.get("GLOBAL_POSITION_INT")
        if r is None or gp is None or self.relative.t_look_s is None or self.frame.origin is None \
                or not self.relative.confirmed:
            return None
        if now_s - self.relative.t_look_s > self.fresh.max_propagation_s:
            return None
        if self.inputs.age_s("GLOBAL_POSITION_INT", now_s) > self.fresh.position_max_age_s:
            return None
        p_uav = self.frame.ned(gp.lat_deg, gp.lon_deg, gp.alt_amsl_m)
        p_t = p_uav + r
        lat, lon, alt = geodetic_from_ned(p_t, self.frame.origin)
        v = np.asarray(gp.vel_ned_mps) + self.relative.relative_velocity_ned_mps()
        return (float(lat), float(lon), float(alt), self.relative.P[:2, :2].copy(), v, float(np.linalg.norm(r)),
                self.relative.P[3:5, 3:5].copy())

    def uav_estimate(self, now_s: float, t_unix_s: float, health_policy) -> PositionEstimate | None:
        """The EKF's UAV position for GPS_INPUT / VISION_POSITION_ESTIMATE, or None before any fix;
        ``health_policy``: :class:`shared.process.health.FixHealthPolicy` (or the LOST age in s)."""
        ekf, origin = self.track.ekf, self.frame.origin
        if not ekf.initialised or self.track.last_fix_t_s is None or origin is None:
            return None
        pne = ekf.position_ne_m
        cov_ne_m2 = self.looks.floor(ekf.cov_position_ne_m2)
        ft = self.inputs.get("FOLLOW_TARGET")
        if ft is not None and ft.position_cov_m2 is not None:
            # The ground unit's own error is common to every look: repeated Eq. 16 fixes do not average
            # it away, so what we report can never be better than what the ground reports.
            cov_ne_m2 = cov_ne_m2 + np.diag([max(ft.position_cov_m2[0], 0.0), max(ft.position_cov_m2[1], 0.0)])
        gp = self.inputs.get("GLOBAL_POSITION_INT")
        alt = None
        if gp is not None and self.inputs.age_s("GLOBAL_POSITION_INT", now_s) <= self.fresh.position_max_age_s:
            alt = gp.alt_amsl_m
        down = origin.alt_m - alt if alt is not None else 0.0
        lat, lon, _ = geodetic_from_ned(np.array([pne[0], pne[1], down]), origin)
        cov = np.zeros((3, 3))
        cov[:2, :2] = cov_ne_m2
        cov[2, 2] = 1.0
        v = ekf.velocity_ne_mps
        vd = float(gp.vel_ned_mps[2]) if alt is not None else 0.0
        var_vn, var_ve = np.diag(ekf.P)[2:4]
        floor = self.velocity_floor_var_m2ps2
        cov_v = np.diag([max(var_vn, floor), max(var_ve, floor), 0.25])
        # the age of a measured fix: an Eq. 18 propagation between looks does not make it younger
        measured_t_s = self.track.last_measured_fix_t_s
        age = now_s - (measured_t_s if measured_t_s is not None else -math.inf)
        hacc = horizontal_accuracy_m(cov_ne_m2)
        if not isinstance(health_policy, FixHealthPolicy):  # a bare number: the LOST age, the rest defaults
            health_policy = FixHealthPolicy(2.5, 10.0, min(1.0, float(health_policy)), float(health_policy))
        health = health_policy.classify(hacc, age)
        att = self.inputs.get("ATTITUDE")
        # What is the autopilot's own and goes back marked so (shared.mavlink.autopilot_feed.gps_input_fields):
        # the altitude and vertical speed (GLOBAL_POSITION_INT) and the yaw (the EKF's heading follows
        # ATTITUDE.yaw). A velocity whose sigma is still the start's prior is no evidence: unknown.
        echoed = {ECHO_YAW} | ({ECHO_ALT, ECHO_VEL_DOWN} if alt is not None else set())
        vel_known = math.sqrt(max(var_vn, var_ve)) <= MAX_SIGMA_VEL_MPS  # the EKF's own, not the floor
        return PositionEstimate(t_unix_s=t_unix_s, t_boot_us=int(round(now_s * 1e6)), lat_deg=float(lat),
                                lon_deg=float(lon), alt_amsl_m=alt, pos_ned_m=(float(pne[0]), float(pne[1]), down),
                                cov_pos_ned_m2=cov, vel_ned_mps=(float(v[0]), float(v[1]), vd) if vel_known else None,
                                cov_vel_ned_m2ps2=cov_v if vel_known else None, roll_rad=att.roll_rad if att else 0.0,
                                pitch_rad=att.pitch_rad if att else 0.0, yaw_rad=ekf.yaw_rad,
                                sigma_yaw_rad=ekf.sigma_yaw_rad, health=health, echoed=frozenset(echoed))
