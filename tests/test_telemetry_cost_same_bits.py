"""Issue #25's cuts on the companion's telemetry path keep every bit: the kept rotations
(``R_ned_from_body_euler``, ``companion.tracking_task.gimbal_rotation``) are the products they
replace and cannot be changed through what they return; the white-acceleration block filled in
place is the ``np.block`` form it replaced."""

from __future__ import annotations

import math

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
