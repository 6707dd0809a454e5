"""A scene fix made on an older frame (in real time the scene stages run beside the IMU) brought to
the EKF state's time by what the INS says the vehicle did meanwhile. One job, no filter update:
:func:`motion_snapshot` when the frame is handed to the scene stages, :func:`bring_forward` when its
fix comes back."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np


def motion_snapshot(ekf, starts: int):
    """Where ``ekf``'s state is now (a frame's time, its IMU fused), and after how many starts
    (``starts``); None while it is not running."""
    if not ekf.initialised:
        return None
    return (starts, np.array(ekf.position_ne_m, float), float(ekf.yaw_rad), np.array(ekf.P[0:2, 0:2], float))


def bring_forward(fix, snapshot, ekf, starts: int, counts):
    """``fix`` (a :class:`ground.scene_fix.SceneFix`) moved to the state's time by the INS's
    displacement and heading change since ``snapshot``, its covariance grown by what the position
    covariance grew meanwhile. Unchanged when the filter was not running then or restarted since
    (nothing links the two times). ``counts``: counts brought forward or not."""
    if snapshot is None or not ekf.initialised or snapshot[0] != starts:
        counts["scene_fix_not_brought_forward"] += 1
        return fix
    _, pos0, yaw0, P0 = snapshot
    d = np.array(ekf.position_ne_m, float) - pos0
    growth = np.diag(np.maximum(np.diag(np.array(ekf.P[0:2, 0:2], float) - P0), 0.0))
    heading = None if fix.heading_rad is None else \
        float(fix.heading_rad + math.remainder(ekf.yaw_rad - yaw0, 2 * math.pi))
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
                   cov_ne_m2=np.asarray(fix.cov_ne_m2, float) + growth, heading_rad=heading, landmark=landmark)
