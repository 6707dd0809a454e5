"""Issue #25's cuts on the companion's telemetry path keep every bit: the kept rotations
(``R_ned_from_body_euler``, ``companion.tracking_task.gimbal_rotation``) are the products they
replace and cannot be changed through what they return; the white-acceleration block filled in
place is the ``np.block`` form it replaced."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from companion.tracking_task import gimbal_rotation
from shared.geometry.motion_models import white_acceleration_q
from shared.geometry.rotations import R_ned_from_body_euler, rot_x, rot_y, rot_z
from shared.mavlink.gimbal_models import GimbalAttitudeModel, R_ned_from_gimbal


def _block_form(dt_s: float, psd: float, n_axes: int) -> np.ndarray:
    eye = np.eye(n_axes)
    pos = eye * psd * dt_s ** 3 / 3.0
    cross = eye * psd * dt_s ** 2 / 2.0
    return np.block([[pos, cross], [cross, eye * psd * dt_s]])


def test_white_acceleration_q_is_the_block_form_to_the_bit():
    rng = np.random.default_rng(25)
    for _ in range(2000):
        dt, psd, n = float(rng.uniform(1e-4, 2.0)), float(rng.uniform(1e-6, 3.0)), int(rng.integers(1, 4))
        assert white_acceleration_q(dt, psd, n).tobytes() == _block_form(dt, psd, n).tobytes()


def test_a_kept_attitude_matrix_is_the_product_and_a_copy():
    rng = np.random.default_rng(7)
    for _ in range(200):
        r, p, y = (float(v) for v in rng.uniform(-3.0, 3.0, 3))
        direct = rot_z(y) @ rot_y(p) @ rot_x(r)
        first = R_ned_from_body_euler(r, p, y)  # computed and kept
        first[:] = 0.0
        hit = R_ned_from_body_euler(np.float64(r), p, y)  # the kept one (numpy's float is the same key)
        assert hit.tobytes() == direct.tobytes()
        hit[:] = 0.0  # a caller writing into what a hit gave does not change the kept matrix
        assert R_ned_from_body_euler(r, p, y).tobytes() == direct.tobytes()


def test_signed_zeros_and_nonfinite_angles_are_not_taken_from_the_kept_ones():
    for zero in (0.0, -0.0):
        assert R_ned_from_body_euler(0.1, zero, 0.3).tobytes() == (rot_z(0.3) @ rot_y(zero) @ rot_x(0.1)).tobytes()
    with pytest.raises(ValueError, match="pitch_rad"):
        R_ned_from_body_euler(0.1, math.nan, 0.3)
    with pytest.raises(ValueError, match="yaw_rad"):
        R_ned_from_body_euler(0.1, 0.2, math.inf)


class _Sample:
    def __init__(self, **kw):
        self.__dict__.update(kw)


@pytest.mark.parametrize("model", list(GimbalAttitudeModel))
def test_a_kept_gimbal_rotation_is_the_product_and_a_copy(model):
    g = _Sample(q_wxyz=(0.9, 0.1, -0.3, 0.1), flags=0)
    att = _Sample(roll_rad=0.05, pitch_rad=-0.1, yaw_rad=1.2)
    direct = R_ned_from_gimbal(model, g.q_wxyz, g.flags, att.roll_rad, att.pitch_rad, att.yaw_rad)
    gimbal_rotation(model, g, att)[:] = 0.0  # computed and kept
    hit = gimbal_rotation(model, g, att)
    assert hit.tobytes() == direct.tobytes()
    hit[:] = 0.0  # writing into what a hit gave does not change the kept rotation
    assert gimbal_rotation(model, g, att).tobytes() == direct.tobytes()


def _quats(rng: np.random.Generator) -> list:
    """Random quaternions of every scale, and the edge cases: gimbal lock (pitch +/-90 deg and a
    hair off it), negative w, signed and exact zeros, axis-aligned, a norm near the 1e-9 floor and
    one whose squared norm overflows."""
    qs = [rng.standard_normal(4) * 10.0 ** rng.uniform(-8, 8) for _ in range(20000)]
    qs += [rng.uniform(-1.0, 1.0, 4) for _ in range(5000)]
    h = math.sqrt(0.5)
    for sign in (1.0, -1.0):
        for eps in (0.0, 1e-13, 1e-9, 3e-7, 5e-7, 1e-6, 2e-6, 1e-4):
            for yaw in (0.0, 0.3, -2.0, math.pi):
                # pitch +/-90 deg (+eps) with a yaw: R[2,1], R[2,2] ~ 0 (the lock branch)
                a = math.pi / 4 + eps
                qs.append(np.array([math.cos(a) * math.cos(yaw / 2), -math.sin(a) * math.sin(yaw / 2),
                                    sign * math.sin(a) * math.cos(yaw / 2), math.cos(a) * math.sin(yaw / 2)]))
                qs.append(np.array([h, sign * eps, sign * h, -eps]))
    qs += [np.array(v) for v in ([1.0, 0.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [-0.0, 1.0, -0.0, 0.0],
                                 [0.0, -0.0, 0.0, 1.0], [-0.0, -0.0, -0.0, 1.0], [0.0, 0.0, -1.0, 0.0],
                                 [-0.5, 0.5, -0.5, 0.5], [1e-9, 0.0, 0.0, 0.0], [2e-9, -1e-9, 0.0, 0.0],
                                 [1e200, 1e200, -1e200, 1e200], [1e160, -1e160, 0.0, 0.0])]
    return qs


@pytest.mark.filterwarnings("ignore:overflow encountered in dot:RuntimeWarning")  # 1e200: both paths overflow alike
def test_euler_from_quat_is_the_matrix_path_to_the_bit():
    """``euler_from_quat`` on floats is ``euler_from_R(R_from_quat(q))``, bit for bit (signed zeros
    included), on random and edge-case quaternions, given as arrays, lists and float32."""
    import struct

    from shared.geometry.rotations import R_from_quat, euler_from_quat, euler_from_R

    rng = np.random.default_rng(2025)
    locked = 0
    for q in _quats(rng):
        with np.errstate(over="ignore"):  # 1e200 as float32 is inf: refused by both
            args = (q, q.tolist(), q.astype(np.float32))
        for arg in args:
            try:
                old = euler_from_R(R_from_quat(arg))
            except ValueError as exc:  # a float32 norm under the floor: both refuse it, alike
                with pytest.raises(ValueError, match=re.escape(str(exc))):
                    euler_from_quat(arg)
                continue
            new = euler_from_quat(arg)
            assert all(type(v) is float for v in new)
            assert struct.pack("<3d", *new) == struct.pack("<3d", *old), (q.tolist(), old, new)
            locked += old[0] == 0.0 and abs(old[1]) > 1.5
    assert locked > 20  # the gimbal-lock branch was taken


@pytest.mark.parametrize("bad", [[math.nan, 0.0, 0.0, 1.0], [1.0, math.inf, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0],
                                 [1e-10, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [[1.0, 0.0, 0.0, 0.0]] * 2, "abcd"])
def test_euler_from_quat_refuses_what_the_matrix_path_refuses(bad):
    from shared.geometry.rotations import R_from_quat, euler_from_quat, euler_from_R

    with pytest.raises(ValueError) as old:
        euler_from_R(R_from_quat(bad))
    with pytest.raises(ValueError) as new:
        euler_from_quat(bad)
    assert str(new.value) == str(old.value)
    if not isinstance(bad, str) and np.asarray(bad).shape == (4,):
        assert "q_wxyz" in str(new.value)


def test_require_finite_refuses_exactly_what_numpy_refuses():
    """The small-array test of ``require_finite`` (each element on Python floats) refuses exactly
    the arrays ``np.isfinite(arr).all()`` refuses, with the same message, at every size, shape
    and position of a NaN / +inf / -inf; bigger arrays are numpy's own test."""
    from shared.geometry.validation import require_finite

    rng = np.random.default_rng(11)
    shapes = [(), (0,), (1,), (2,), (3,), (4,), (3, 3), (2, 8), (16,), (4, 4), (17,), (5, 5), (2, 2, 2)]
    for shape in shapes:
        for trial in range(60):
            arr = rng.standard_normal(shape) * 10.0 ** rng.uniform(-300, 300)
            if arr.size and trial % 3:
                flat = arr.reshape(-1)
                for _ in range(int(rng.integers(1, 3))):
                    flat[rng.integers(arr.size)] = rng.choice([math.nan, math.inf, -math.inf])
            with np.errstate(over="ignore"):  # 1e300 as float32 is inf: refused by both
                values = (arr, arr.tolist(), arr.astype(np.float32), arr.T)
            for value in values:
                bad = not np.isfinite(np.asarray(value, dtype=float)).all()
                if bad:
                    with pytest.raises(ValueError, match=re.escape(f"v must be finite, got {value!r}")):
                        require_finite(v=value)
                else:
                    require_finite(v=value)
    with pytest.raises(ValueError, match="w must be numeric"):
        require_finite(w=["a", 1.0])
