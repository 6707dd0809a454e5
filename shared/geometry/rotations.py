"""Rotations: Eq. 11 (ZYX body -> world), quaternions (w, x, y, z), Eq. 12 (Euler rates).

Frames: the world frame is NED (x North, y East, z Down); the body frame is FRD (x forward,
y right, z down). Euler angles are the aerospace ZYX sequence: yaw psi about z (clockwise from
North seen from above), then pitch theta about the new y (positive nose up), then roll phi about
the new x (positive right wing down). ``R_ned_from_body`` maps a body vector into NED:
``v_ned = R_ned_from_body @ v_body``.

Quaternions are Hamilton, scalar first ``(w, x, y, z)``, the same convention as MAVLink's
ATTITUDE_QUATERNION and GIMBAL_DEVICE_ATTITUDE_STATUS ``q`` fields, and represent the same
body -> NED rotation as the matrix.
"""

from __future__ import annotations

import math

import numpy as np

from shared.geometry.validation import as_vector, require_finite

GIMBAL_LOCK_COS_EPS = 1e-6
"""|cos(pitch)| below this is treated as gimbal lock by Eq. 12."""


def rot_x(angle_rad: float) -> np.ndarray:
    """Rotation about x by ``angle_rad`` (Eq. 11's R(theta_r))."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    """Rotation about y by ``angle_rad`` (Eq. 11's R(theta_p))."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    """Rotation about z by ``angle_rad`` (Eq. 11's R(theta_y))."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def R_ned_from_body_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Eq. 11: body (FRD) -> world (NED) rotation, ``R_z(yaw) @ R_y(pitch) @ R_x(roll)``.

    Args:
        roll_rad: roll phi about body x, rad, positive right side down.
        pitch_rad: pitch theta about body y, rad, positive nose up.
        yaw_rad: yaw psi about NED z (down), rad, clockwise from North.

    The same function serves a gimbal whose angles are given in the earth frame (yaw from
    North, pitch from the horizon, negative looking down): then it is ``R_ned_from_gimbal``.

    One ATTITUDE's matrix is asked for several times (the IMU chain, the gimbal rotation, the FOV
    status, the height): the last :data:`_R_EULER_KEEP` are kept and a copy returned (the same
    bits: the same product). Angles that are 0 (signed zeros compare equal) are not kept.
    """
    try:
        key = (roll_rad, pitch_rad, yaw_rad) if roll_rad and pitch_rad and yaw_rad else None
        kept = None if key is None else _R_EULER.get(key)
    except (TypeError, ValueError):  # an array argument: computed (or refused) below, never kept
        key = kept = None
    if kept is not None:
        return kept.copy()
    require_finite(roll_rad=roll_rad, pitch_rad=pitch_rad, yaw_rad=yaw_rad)
    R = rot_z(yaw_rad) @ rot_y(pitch_rad) @ rot_x(roll_rad)
    if key is not None:
        if len(_R_EULER) >= _R_EULER_KEEP:
            _R_EULER.clear()
        _R_EULER[key] = R.copy()
    return R


_R_EULER: dict = {}
_R_EULER_KEEP = 16


def euler_from_R(R_ned_from_body) -> tuple[float, float, float]:
    """Inverse of Eq. 11: ``(roll_rad, pitch_rad, yaw_rad)`` from a body -> NED matrix.

    Yaw is returned in (-pi, pi]. At pitch = +/-90 deg (gimbal lock) roll and yaw are not
    separable; roll is then returned as 0 and the whole rotation about the vertical as yaw.
    """
    R = np.asarray(R_ned_from_body, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"R_ned_from_body must be 3x3, got shape {R.shape}")
    require_finite(R_ned_from_body=R)
    s_pitch = min(max(float(-R[2, 0]), -1.0), 1.0)  # np.clip's value, without its cost on a scalar
    pitch = math.asin(s_pitch)
    if math.sqrt(R[2, 1] ** 2 + R[2, 2] ** 2) < GIMBAL_LOCK_COS_EPS:
        roll = 0.0
        yaw = math.atan2(-R[0, 1], R[1, 1])
    else:
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def quat_normalize(q_wxyz) -> np.ndarray:
    """Unit quaternion (w >= 0) from ``q_wxyz``; a zero-norm quaternion raises ``ValueError``."""
    return _unit(as_vector("q_wxyz", q_wxyz, 4))


def _unit(q: np.ndarray) -> np.ndarray:
    """:func:`quat_normalize` of an already checked (finite, last dimension 4) array."""
    norm = math.sqrt(q.dot(q))  # np.linalg.norm's own arithmetic for a vector, without its overhead
    if norm < 1e-9:
        raise ValueError(f"q_wxyz has norm {norm:.3g}: not a rotation")
    q = q / norm
    return -q if q[0] < 0 else q


def R_from_quat(q_wxyz) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = quat_normalize(q_wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_from_R(R) -> np.ndarray:
    """(w, x, y, z) quaternion, w >= 0, of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"R must be 3x3, got shape {R.shape}")
    require_finite(R=R)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    return quat_normalize(q)


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """(w, x, y, z) of the Eq. 11 ZYX rotation (as MAVLink's ``mavlink_euler_to_quaternion``)."""
    require_finite(roll_rad=roll_rad, pitch_rad=pitch_rad, yaw_rad=yaw_rad)
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    q = np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])
    return -q if q[0] < 0 else q


def euler_from_quat(q_wxyz) -> tuple[float, float, float]:
    """(roll_rad, pitch_rad, yaw_rad), ZYX, of a (w, x, y, z) quaternion.

    ``euler_from_R(R_from_quat(q_wxyz))`` with the five matrix elements it reads computed on
    Python floats (the same IEEE operations in the same order, so the same bits; the matrix of a
    normalised finite quaternion is finite, so ``euler_from_R``'s check cannot fail), without the
    matrix (issue #25: one per GIMBAL_DEVICE_ATTITUDE_STATUS). Squares inside ``euler_from_R`` are
    numpy scalar powers (libm ``pow``, not always ``x * x``) and stay so."""
    q = as_vector("q_wxyz", q_wxyz, 4)
    if q.shape != (4,):
        return euler_from_R(R_from_quat(q))  # what it did (and raised) for any other shape
    w, x, y, z = _unit(q).tolist()
    r20 = 2 * (x * z - w * y)
    s_pitch = min(max(-r20, -1.0), 1.0)
    pitch = math.asin(s_pitch)
    r21, r22 = 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    if math.sqrt(np.float64(r21) ** 2 + np.float64(r22) ** 2) < GIMBAL_LOCK_COS_EPS:
        return 0.0, pitch, math.atan2(-(2 * (x * y - w * z)), 1 - 2 * (x * x + z * z))
    return math.atan2(r21, r22), pitch, math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def quat_multiply(q1_wxyz, q2_wxyz) -> np.ndarray:
    """Hamilton product ``q1 * q2`` (apply q2 first, then q1, as matrices R1 @ R2)."""
    w1, x1, y1, z1 = as_vector("q1_wxyz", q1_wxyz, 4)
    w2, x2, y2, z2 = as_vector("q2_wxyz", q2_wxyz, 4)
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def euler_rates_from_body_rates(roll_rad: float, pitch_rad: float, body_rates_rad_s) -> np.ndarray:
    """Eq. 12: ZYX Euler angle rates (roll_dot, pitch_dot, yaw_dot) in rad/s from body rates.

    Args:
        roll_rad, pitch_rad: current roll phi and pitch theta, rad.
        body_rates_rad_s: (p, q, r) = gyro rates about body x, y, z (FRD), rad/s.

    [phi_dot, theta_dot, psi_dot] = [[1, s_phi t_theta, c_phi t_theta],
                                     [0, c_phi, -s_phi],
                                     [0, s_phi / c_theta, c_phi / c_theta]] @ [p, q, r]

    The matrix is singular at pitch = +/-90 deg (|cos theta| < ``GIMBAL_LOCK_COS_EPS``): there
    the Euler rates are undefined and ``ValueError`` is raised; integrate attitude with
    :func:`integrate_quat_body_rates` instead, which has no singularity. (The paper's printed
    matrix has ``cos(theta_r) / sin(theta_p)`` in the last entry; the correct entry is
    ``cos(phi) / cos(theta)``, as tested against finite differences of Eq. 11.)
    """
    require_finite(roll_rad=roll_rad, pitch_rad=pitch_rad)
    pqr = as_vector("body_rates_rad_s", body_rates_rad_s, 3)
    c_th = math.cos(pitch_rad)
    if abs(c_th) < GIMBAL_LOCK_COS_EPS:
        raise ValueError(
            f"pitch_rad={pitch_rad:.6f} is at +/-90 deg: Euler rates are singular (gimbal lock); "
            "integrate a quaternion instead")
    s_ph, c_ph = math.sin(roll_rad), math.cos(roll_rad)
    t_th = math.tan(pitch_rad)
    E = np.array([
        [1.0, s_ph * t_th, c_ph * t_th],
        [0.0, c_ph, -s_ph],
        [0.0, s_ph / c_th, c_ph / c_th],
    ])
    return E @ pqr


def integrate_euler_body_rates(euler_rad, body_rates_rad_s, dt_s: float) -> np.ndarray:
    """Eq. 12 integrated over ``dt_s`` (one forward-Euler step): new (roll, pitch, yaw) in rad.

    Yaw is wrapped to [-pi, pi). Raises ``ValueError`` at gimbal lock (see
    :func:`euler_rates_from_body_rates`).
    """
    e = as_vector("euler_rad", euler_rad, 3)
    require_finite(dt_s=dt_s)
    out = e + euler_rates_from_body_rates(e[0], e[1], body_rates_rad_s) * dt_s
    out[2] = (out[2] + math.pi) % (2 * math.pi) - math.pi
    return out


def integrate_quat_body_rates(q_wxyz, body_rates_rad_s, dt_s: float) -> np.ndarray:
    """Attitude propagation without the Eq. 12 singularity: q <- q * exp(0.5 * omega * dt).

    ``body_rates_rad_s`` are FRD gyro rates held constant over ``dt_s`` (exact for constant
    rates). Returns a unit (w, x, y, z) quaternion.
    """
    q = quat_normalize(q_wxyz)
    w = as_vector("body_rates_rad_s", body_rates_rad_s, 3)
    require_finite(dt_s=dt_s)
    angle = float(np.linalg.norm(w)) * dt_s
    if angle < 1e-12:
        return q
    axis = w / np.linalg.norm(w)
    dq = np.concatenate([[math.cos(angle / 2)], axis * math.sin(angle / 2)])
    return quat_normalize(quat_multiply(q, dq))
