"""Rotations (Eq. 11, 12, quaternions) against scipy's Rotation and finite differences."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from shared.geometry.rotations import (
    R_from_quat,
    R_ned_from_body_euler,
    euler_from_quat,
    euler_from_R,
    euler_rates_from_body_rates,
    integrate_euler_body_rates,
    integrate_quat_body_rates,
    quat_from_euler,
    quat_from_R,
    quat_multiply,
    quat_normalize,
)

angle = st.floats(-math.pi, math.pi, allow_nan=False)
pitch_ok = st.floats(-1.5, 1.5, allow_nan=False)


def test_sign_convention_table():
    north = np.array([1.0, 0.0, 0.0])
    # yaw +90 deg turns body-forward from North to East
    np.testing.assert_allclose(R_ned_from_body_euler(0, 0, math.radians(90)) @ north, [0, 1, 0], atol=1e-12)
    # pitch +90 deg (nose up) turns forward to up (NED -z)
    np.testing.assert_allclose(R_ned_from_body_euler(0, math.radians(90), 0) @ north, [0, 0, -1], atol=1e-12)
    # pitch -90 deg looks straight down
    np.testing.assert_allclose(R_ned_from_body_euler(0, math.radians(-90), 0) @ north, [0, 0, 1], atol=1e-12)
    # roll +90 deg (right side down) turns the right wing (body y) to down
    np.testing.assert_allclose(R_ned_from_body_euler(math.radians(90), 0, 0) @ [0, 1, 0], [0, 0, 1],
                               atol=1e-12)


@given(angle, pitch_ok, angle)
@settings(max_examples=200, deadline=None)
def test_eq11_matches_scipy(roll, pitch, yaw):
    ref = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    np.testing.assert_allclose(R_ned_from_body_euler(roll, pitch, yaw), ref, atol=1e-12)


@given(angle, pitch_ok, angle)
@settings(max_examples=200, deadline=None)
def test_euler_round_trip(roll, pitch, yaw):
    r2, p2, y2 = euler_from_R(R_ned_from_body_euler(roll, pitch, yaw))
    np.testing.assert_allclose(R_ned_from_body_euler(r2, p2, y2), R_ned_from_body_euler(roll, pitch, yaw),
                               atol=1e-9)
    assert abs(p2 - pitch) < 1e-9


@given(angle, pitch_ok, angle)
@settings(max_examples=200, deadline=None)
def test_quaternion_matches_scipy_and_round_trips(roll, pitch, yaw):
    q = quat_from_euler(roll, pitch, yaw)
    x, y, z, w = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat()
    ref = np.array([w, x, y, z])
    ref = -ref if ref[0] < 0 else ref
    np.testing.assert_allclose(q, ref, atol=1e-12)
    np.testing.assert_allclose(R_from_quat(q), R_ned_from_body_euler(roll, pitch, yaw), atol=1e-12)
    q2 = quat_from_R(R_from_quat(q))
    np.testing.assert_allclose(q2, q, atol=1e-9)
    np.testing.assert_allclose(R_from_quat(q2), R_from_quat(q), atol=1e-9)


@given(st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4))
@settings(max_examples=200, deadline=None)
def test_quat_from_matrix_all_branches(v):
    if np.linalg.norm(v) < 1e-3:
        return
    R = Rotation.from_quat([v[1], v[2], v[3], v[0]]).as_matrix()
    np.testing.assert_allclose(R_from_quat(quat_from_R(R)), R, atol=1e-9)


def test_quat_multiply_composes_like_matrices():
    q1 = quat_from_euler(0.1, -0.4, 2.0)
    q2 = quat_from_euler(-0.7, 0.2, -1.1)
    np.testing.assert_allclose(R_from_quat(quat_multiply(q1, q2)), R_from_quat(q1) @ R_from_quat(q2),
                               atol=1e-12)


def test_gimbal_lock_euler_from_R():
    R = R_ned_from_body_euler(0.3, math.pi / 2, 1.0)
    roll, pitch, yaw = euler_from_R(R)
    assert roll == 0.0 and abs(pitch - math.pi / 2) < 1e-9
    np.testing.assert_allclose(R_ned_from_body_euler(roll, pitch, yaw), R, atol=1e-9)
    r, p, y = euler_from_quat(quat_from_euler(0.0, -math.pi / 2, 0.5))
    assert abs(p + math.pi / 2) < 1e-9


def test_zero_and_nan_quaternion_rejected():
    with pytest.raises(ValueError, match="norm"):
        quat_normalize([0, 0, 0, 0])
    with pytest.raises(ValueError, match="q_wxyz"):
        R_from_quat([1, float("nan"), 0, 0])


@given(angle, st.floats(-1.4, 1.4), angle,
       st.lists(st.floats(-2, 2, allow_nan=False), min_size=3, max_size=3))
@settings(max_examples=150, deadline=None)
def test_eq12_against_finite_difference(roll, pitch, yaw, pqr):
    """Euler rates from Eq. 12 reproduce dR/dt = R [w]x of a body-rate rotation."""
    pqr = np.array(pqr)
    R0 = R_ned_from_body_euler(roll, pitch, yaw)
    dt = 1e-6
    R1 = R0 @ Rotation.from_rotvec(pqr * dt).as_matrix()
    rates = euler_rates_from_body_rates(roll, pitch, pqr)
    # Compare matrices instead of angles (avoids wrap-around): R(euler + rates*dt) ~ R1.
    Rp = R_ned_from_body_euler(roll + rates[0] * dt, pitch + rates[1] * dt, yaw + rates[2] * dt)
    assert np.max(np.abs(Rp - R1)) < 1e-9


def test_eq12_singular_at_pitch_90():
    with pytest.raises(ValueError, match="gimbal lock"):
        euler_rates_from_body_rates(0.0, math.pi / 2, [0.1, 0.1, 0.1])


def test_integration_euler_vs_quaternion_constant_rate():
    q = quat_from_euler(0.0, 0.0, 0.0)
    e = np.zeros(3)
    w = np.array([0.0, 0.0, 0.5])  # pure yaw rate
    for _ in range(1000):
        q = integrate_quat_body_rates(q, w, 0.002)
        e = integrate_euler_body_rates(e, w, 0.002)
    assert abs(euler_from_quat(q)[2] - 1.0) < 1e-9
    assert abs(e[2] - 1.0) < 1e-9
    # Quaternion integration is exact for a general constant rate
    w = np.array([0.3, -0.2, 0.4])
    q = quat_from_euler(0, 0, 0)
    for _ in range(100):
        q = integrate_quat_body_rates(q, w, 0.01)
    np.testing.assert_allclose(R_from_quat(q), Rotation.from_rotvec(w * 1.0).as_matrix(), atol=1e-9)
