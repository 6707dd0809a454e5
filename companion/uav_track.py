"""The companion's local frame and the UAV's own filter, the two things every position stage of
:class:`companion.positions.PositionSolver` shares:

- :class:`LocalFrame`: the local NED frame (m) around a tangent point, the first position seen.
- :class:`UavTrack`: the UAV's :class:`~shared.estimation.ins_ekf.PlanarInsEkf` with when and from
  what it was last fixed (the output's age and source).

Pure: no I/O; time is the companion clock (s)."""

from __future__ import annotations

import logging
import math

import numpy as np

from shared.estimation.ins_ekf import MAX_FIX_AGE_S, PlanarInsEkf, chi2_gate
from shared.geometry.geodesy import GeodeticOrigin, ned_from_geodetic

IMU_SILENT_S = 0.5
"""A fix this much newer than the UAV EKF's state (s) finds the IMU silent (:meth:`UavTrack.fix_age_s`)."""

log = logging.getLogger("companion.positions")  # the position stages log under one name, as before the split

OTHER_VEHICLE = "other_vehicle"
"""Source of a UAV fix from the looks (Eq. 16-18)."""
AERIAL_SIGNS = "aerial_signs"
"""Source of a UAV fix from recognised signs below (Eq. 10)."""
UNKNOWN_SPEED_SIGMA_MPS = 10.0
"""Velocity prior (1-sigma per axis) of an EKF started from looks or aerial signs: a flying UAV may
do ~10 m/s (ArduCopter's WPNAV_SPEED default) and the looks do not say yet; a 1 m/s prior around 0
would claim "nearly stationary" and keep pulling the estimate there (issue #20 item 4)."""
CONFIRM_CHI2_2DOF = chi2_gate(0.99, 2)
"""99 % (9.21): how far two first fixes may differ (Mahalanobis^2, 2 dof) and still start the EKF."""


def fixes_agree(d_ne_m, S_ne_m2) -> bool:
    """Two first fixes ``d_ne_m`` apart (NE, m) with the covariance ``S_ne_m2`` of their difference
    agree (chi-square, 2 dof, 99 %): the EKF never starts from one fix alone (a wrong detection or
    recognition would start it wrong)."""
    return not float(d_ne_m @ np.linalg.solve(S_ne_m2, d_ne_m)) > CONFIRM_CHI2_2DOF


class LocalFrame:
    """Local NED (m) around ``origin`` (:class:`shared.geometry.geodesy.GeodeticOrigin`), set at the
    first position handed in and logged."""

    def __init__(self) -> None:
        self.origin: GeodeticOrigin | None = None

    def ensure_origin(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        if self.origin is None:
            self.origin = GeodeticOrigin(lat_deg, lon_deg, alt_m)
            log.info("local NED origin at %.7f, %.7f, %.1f m", lat_deg, lon_deg, alt_m)

    def ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        self.ensure_origin(lat_deg, lon_deg, alt_m)
        return ned_from_geodetic(lat_deg, lon_deg, alt_m, self.origin)


class UavTrack:
    """The UAV's EKF (``ekf``) and its fix bookkeeping."""

    def __init__(self, ekf: PlanarInsEkf) -> None:
        self.ekf = ekf
        self.last_fix_t_s: float | None = None
        """Companion time of the last fix fused into the UAV EKF (measured or propagated)."""
        self.last_measured_fix_t_s: float | None = None
        """... of the last *measured* one (a look, an aerial sign): the age the health rule uses."""
        self.last_source: str | None = None
        """:data:`OTHER_VEHICLE` (Eq. 16-18) or :data:`AERIAL_SIGNS` (Eq. 10): the source of the last
        fused UAV fix."""
        self.state_t_s: float | None = None
        """Companion time the EKF's state is at: the start's fix, then the receive time of the newest IMU
        sample predicted into it (:class:`companion.imu_chain.ImuChain`); None when not known. A look
        fused later is that much older than the state (:meth:`fix_age_s`)."""

    def start(self, pos_ne_m, yaw_rad: float, sigma_horizontal_m: float, t_s: float | None = None) -> None:
        """Start the EKF at two agreeing fixes' position (NE, m) with the autopilot's yaw: 1-sigma at
        least 1 m, heading 5 deg, velocity unknown (:data:`UNKNOWN_SPEED_SIGMA_MPS`); ``t_s``: the
        companion time of that position (None: not known)."""
        self.ekf.initialise(pos_ne_m, yaw_rad, max(sigma_horizontal_m, 1.0), math.radians(5.0),
                            sigma_vel_mps=UNKNOWN_SPEED_SIGMA_MPS)
        self.state_t_s = t_s

    def fix_age_s(self, t_s: float) -> float:
        """How much older a fix of companion time ``t_s`` is than the EKF's state (s; negative: newer,
        the IMU a little behind), at most :data:`shared.estimation.ins_ekf.MAX_FIX_AGE_S`. 0 when the
        state's time is not known, or when it is more than :data:`IMU_SILENT_S` older than the fix: the IMU
        has stopped moving the state on, which then holds still (fused as current, as without an IMU)."""
        if self.state_t_s is None:
            return 0.0
        age = self.state_t_s - t_s
        if age < -IMU_SILENT_S:
            return 0.0
        return min(age, MAX_FIX_AGE_S)

    def fixed(self, now_s: float, source: str, measured: bool = True) -> None:
        """A fix from ``source`` was fused at ``now_s``; ``measured`` False: an Eq. 18 propagation,
        which does not make the measured age younger."""
        self.last_fix_t_s = now_s
        if measured:
            self.last_measured_fix_t_s = now_s
        self.last_source = source
