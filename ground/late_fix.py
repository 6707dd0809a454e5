"""A scene fix made on an older frame (in real time the scene stages run beside the IMU) brought to
the EKF state's time by what the INS says the vehicle did meanwhile. One job, no filter update:
:func:`motion_snapshot` when the frame is handed to the scene stages, :func:`bring_forward` when its
fix comes back, :func:`bring_heading_forward` when only a heading does.

The state's yaw is the camera's (the D435i's IMU), and the camera head sweeps at the stops: a photo's
heading fused as if current is off by all the head turned while the scene stages ran. In a pair run
(2026-12-22, the rover standing 50 s, the head sweeping) one such heading, fused at 6 deg against a prior
of 14.6 deg, left the heading 18 deg off the truth at a claimed 5.6 deg; the rover drove off 18-20 deg off
its course: 22 m off after 75 m, claiming 6.6 m."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np


def motion_snapshot(ekf, starts: int):
    """Where ``ekf``'s state is now (a frame's time, its IMU fused), and after how many starts
    (``starts``); None while it is not running."""
    if not ekf.initialised:
        return None
    return (starts, np.array(ekf.position_ne_m, float), float(ekf.yaw_rad), np.array(ekf.P[0:2, 0:2], float),
            float(ekf.sigma_yaw_rad) ** 2)


def _linked(snapshot, ekf, starts: int) -> bool:
    """The snapshot's time and the state's are linked by the INS: it ran then and has not restarted since."""
    return snapshot is not None and ekf.initialised and snapshot[0] == starts


def _turned(heading_rad: float, sigma_rad: float, snapshot, ekf) -> tuple[float, float]:
    """A heading of the snapshot's time at the state's: plus the turn the INS says since, its sigma grown
    by what the heading's variance grew meanwhile (the gyro's share of that turn)."""
    yaw0, var0 = snapshot[2], snapshot[4]
    turn = math.remainder(ekf.yaw_rad - yaw0, 2 * math.pi)
    grown = max(float(ekf.sigma_yaw_rad) ** 2 - var0, 0.0)
    return float(heading_rad + turn), float(math.sqrt(sigma_rad ** 2 + grown))


def bring_heading_forward(heading, snapshot, ekf, starts: int, counts):
    """``heading`` = (rad, 1-sigma rad) of a reference photo seen in an older frame, at the state's time
    (:func:`_turned`); None when the two times are not linked (the filter not running then, or restarted
    since): a heading of unknown age against a sweeping head is no measurement."""
    if not _linked(snapshot, ekf, starts):
        counts["heading_not_brought_forward"] += 1
        return None
    counts["heading_brought_forward"] += 1
    return _turned(heading[0], heading[1], snapshot, ekf)


def bring_forward(fix, snapshot, ekf, starts: int, counts):
    """``fix`` (a :class:`ground.scene_fix.SceneFix`) moved to the state's time by the INS's
    displacement and heading change since ``snapshot``, its covariance grown by what the position
    covariance grew meanwhile. Unchanged when the filter was not running then or restarted since
    (nothing links the two times). ``counts``: counts brought forward or not."""
    if not _linked(snapshot, ekf, starts):
        counts["scene_fix_not_brought_forward"] += 1
        return fix
    _, pos0, yaw0, P0, _ = snapshot
    d = np.array(ekf.position_ne_m, float) - pos0
    growth = np.diag(np.maximum(np.diag(np.array(ekf.P[0:2, 0:2], float) - P0), 0.0))
    heading, sigma_heading = fix.heading_rad, fix.sigma_heading_rad
    if heading is not None:
        heading, sigma_heading = _turned(heading, sigma_heading if sigma_heading is not None else 0.0, snapshot, ekf)
    counts["scene_fix_brought_forward"] += 1
    landmark = getattr(fix, "landmark", None)
    if landmark is not None:
        # L = p_then + R(yaw_then) m = p_now - d + R(yaw_now) R(-dyaw) m: the landmark moves with
        # the displacement, the offset turns back by the heading change
        L, m, c0 = landmark
        dpsi = math.remainder(ekf.yaw_rad - yaw0, 2 * math.pi)
        cd, sd = math.cos(dpsi), math.sin(dpsi)
        m2 = np.array([cd * m[0] + sd * m[1], -sd * m[0] + cd * m[1]])
        landmark = (np.asarray(L, float) + d, m2, np.asarray(c0, float) + growth)
    return replace(fix, pos_ne_m=np.asarray(fix.pos_ne_m, float) + d,
                   cov_ne_m2=np.asarray(fix.cov_ne_m2, float) + growth, heading_rad=heading,
                   sigma_heading_rad=sigma_heading if fix.sigma_heading_rad is not None else None, landmark=landmark)
