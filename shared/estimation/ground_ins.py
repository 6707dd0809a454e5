"""The ground vehicle's INS EKF: :class:`~shared.estimation.ins_ekf.PlanarInsEkf` (the paper's Fig. 13) plus
the two constraints a wheeled vehicle gives for free, and the two non-GPS fixes it fuses.

- Non-holonomic constraint: a wheeled vehicle does not slide sideways, so the velocity across
  the *vehicle's* axis is ~0. The state's yaw is the camera's (the IMU is the D435i's), and the
  camera may be mounted turned by ``mount_yaw_rad`` (clockwise from the vehicle's forward axis:
  ``camera.mount_yaw_deg``), so the vehicle's axis is yaw - mount_yaw. It ties the velocity
  direction to the heading and stops lateral drift between scene fixes. It does not hold while a
  camera head panned off that axis moves (the simulator's head pans only at stops, but ArduRover
  creeps back to its waypoint while it pans): then the odometer's sideways speed replaces it
  (:meth:`GroundInsEkf.update_lateral_speed`).
- Forward speed: from the depth camera itself (:mod:`shared.estimation.depth_odometry`), like a wheel
  odometer; it measures the speed along the camera's optical axis (v . boresight, at any mount);
  with the constraint above it observes the whole velocity (and the accelerometer bias). The
  odometer's own model assumes that motion is along its axis (see ``ground.config``: refused
  with a camera turned more than 30 degrees off the vehicle's axis).
- Zero-velocity update: while the vehicle is known to be stopped.
- Scene fixes (Eq. 8 / the 2-sign resection) and cross fixes from the UAV (Eq. 16) are plain
  position updates with their covariance (:meth:`PlanarInsEkf.update_position`).

State and frames as :mod:`shared.estimation.ins_ekf`: local NED, ``yaw`` clockwise from North (rad). Pure
numpy, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from shared.estimation.ins_ekf import DIM_X, IX_V, IX_YAW, PlanarInsEkf, UpdateResult
from shared.geometry.validation import require_positive


class GroundInsEkf(PlanarInsEkf):
    """:class:`PlanarInsEkf` with a non-holonomic (no side-slip) velocity constraint."""

    def _axis_speed(self, offset_rad: float, speed_mps: float, sigma_mps: float,
                    gate_sigma_mps: float | None = None) -> UpdateResult:
        """The velocity along the axis at ``offset_rad`` clockwise from the state's heading = ``speed_mps``
        (1-sigma ``sigma_mps``): h(x) = cos(psi) v_N + sin(psi) v_E with psi = yaw + offset, the
        Jacobian (d psi / d yaw = 1) at the current state, the innovation on the exact h(x);
        ``gate_sigma_mps``: the reading's own noise for the gate, where ``sigma_mps`` is widened for its
        weight (a correlated stream)."""
        require_positive(sigma_mps=sigma_mps)
        if gate_sigma_mps is not None:
            require_positive(gate_sigma_mps=gate_sigma_mps)
        if not (math.isfinite(speed_mps) and math.isfinite(offset_rad)):
            raise ValueError(f"speed_mps and the axis must be finite, got {speed_mps}, {offset_rad}")
        x = self.x
        psi = float(x[IX_YAW]) + offset_rad
        vn, ve = float(x[IX_V][0]), float(x[IX_V][1])
        c, s = math.cos(psi), math.sin(psi)
        h_x = c * vn + s * ve
        H = np.zeros((1, DIM_X))
        H[0, 2], H[0, 3] = c, s
        H[0, IX_YAW] = -s * vn + c * ve

        def residual(z, _hx):
            return np.array([[float(z[0, 0]) - h_x]])

        return self._update([float(speed_mps)], H, np.array([[sigma_mps ** 2]]), residual,
                            None if gate_sigma_mps is None else np.array([[gate_sigma_mps ** 2]]))

    def update_no_sideslip(self, sigma_mps: float, mount_yaw_rad: float = 0.0) -> UpdateResult:
        """Velocity across the vehicle's axis = 0 with 1-sigma ``sigma_mps``; the camera (whose
        heading the state's yaw is) is mounted ``mount_yaw_rad`` clockwise off that axis: the
        vehicle's right axis is yaw - mount_yaw + 90 deg, h(x) = -sin(psi) v_N + cos(psi) v_E with
        psi = yaw - mount_yaw."""
        if not math.isfinite(mount_yaw_rad):
            raise ValueError(f"mount_yaw_rad must be finite, got {mount_yaw_rad}")
        return self._axis_speed(math.pi / 2 - mount_yaw_rad, 0.0, sigma_mps)

    def update_forward_speed(self, speed_mps: float, sigma_mps: float,
                             gate_sigma_mps: float | None = None) -> UpdateResult:
        """Speed along the boresight (e.g. from the depth camera, :mod:`shared.estimation.depth_odometry`):
        h(x) = cos(yaw) v_N + sin(yaw) v_E; ``gate_sigma_mps`` as :meth:`_axis_speed`'s."""
        return self._axis_speed(0.0, speed_mps, sigma_mps, gate_sigma_mps)

    def update_lateral_speed(self, speed_mps: float, sigma_mps: float) -> UpdateResult:
        """Speed across the boresight, to the camera's right (the depth odometer's sideways
        translation, :class:`shared.estimation.depth_odometry.ForwardMotion`): h(x) = -sin(yaw) v_N +
        cos(yaw) v_E. What replaces the no-side-slip constraint while the camera moves sideways (a head
        panned off the vehicle's axis)."""
        return self._axis_speed(math.pi / 2, speed_mps, sigma_mps)

    def update_zero_velocity(self, sigma_mps: float) -> UpdateResult:
        """The vehicle is stopped: v_N = v_E = 0 with 1-sigma ``sigma_mps``."""
        require_positive(sigma_mps=sigma_mps)
        return self.update_velocity((0.0, 0.0), np.eye(2) * sigma_mps ** 2)

    def inflate_position(self, sigma_m: float) -> None:
        """Add ``sigma_m``^2 to the position variances (a blind interval with no IMU: the vehicle
        may have moved; the covariance says so instead of pretending it did not)."""
        if not (math.isfinite(sigma_m) and sigma_m >= 0):
            raise ValueError(f"sigma_m must be finite and >= 0, got {sigma_m}")
        P = self._ekf.P
        P[0, 0] += sigma_m ** 2
        P[1, 1] += sigma_m ** 2
        P[2, 2] += (sigma_m / 2.0) ** 2
        P[3, 3] += (sigma_m / 2.0) ** 2

    def inflate_heading(self, sigma_rad: float) -> None:
        """Add ``sigma_rad``^2 to the heading variance (capped at pi^2): the vehicle may have
        turned while no gyro sample arrived."""
        if not (math.isfinite(sigma_rad) and sigma_rad >= 0):
            raise ValueError(f"sigma_rad must be finite and >= 0, got {sigma_rad}")
        P = self._ekf.P
        P[IX_YAW, IX_YAW] = min(P[IX_YAW, IX_YAW] + sigma_rad ** 2, math.pi ** 2)

    def reset_heading(self, yaw_rad: float, sigma_rad: float) -> None:
        """Replace the heading by an absolute one (e.g. a moving vehicle's course) with 1-sigma
        ``sigma_rad``, forgetting its correlations: used when the heading sigma is so large that a
        linearised update around it could converge anywhere (after a blind interval)."""
        if not (math.isfinite(yaw_rad) and math.isfinite(sigma_rad) and sigma_rad > 0):
            raise ValueError(f"yaw_rad / sigma_rad must be finite (sigma > 0), got {yaw_rad}, {sigma_rad}")
        x = self._ekf.x
        x[IX_YAW, 0] = math.remainder(yaw_rad, 2.0 * math.pi)
        P = self._ekf.P
        P[IX_YAW, :] = 0.0
        P[:, IX_YAW] = 0.0
        P[IX_YAW, IX_YAW] = sigma_rad ** 2
