"""The planar INS EKF against a simulated drive: convergence, coasting through a 10 s gap,
consistency (NEES), outlier gating and heading wrap."""

import math

import numpy as np
import pytest

from shared.estimation.ins_ekf import InsNoise, PlanarInsEkf, level_specific_force
from shared.geometry.rotations import R_ned_from_body_euler

IMU_HZ = 200.0


def drive(duration_s=60.0, seed=0):
    """Truth at IMU rate: speed 0 -> 5 m/s -> stop, turns both ways. Returns dict of arrays."""
    dt = 1.0 / IMU_HZ
    t = np.arange(0.0, duration_s, dt)
    speed = np.clip(0.5 * t, 0, 5.0) * np.where(t > duration_s - 8, np.clip((duration_s - t) / 8, 0, 1), 1.0)
    yaw_rate = 0.15 * np.sin(2 * np.pi * t / 25.0)
    acc_fwd = np.gradient(speed, dt)
    yaw = np.cumsum(yaw_rate) * dt + 0.3
    vn, ve = speed * np.cos(yaw), speed * np.sin(yaw)
    pn, pe = np.cumsum(vn) * dt, np.cumsum(ve) * dt
    return dict(t=t, dt=dt, speed=speed, yaw=yaw, yaw_rate=yaw_rate, acc_fwd=acc_fwd, acc_right=speed * yaw_rate,
                p=np.stack([pn, pe], 1), v=np.stack([vn, ve], 1))


def run_filter(truth, seed=0, fix_hz=2.0, fix_sigma_m=0.5, gap=None, outlier_at_s=None):
    rng = np.random.default_rng(seed)
    bias_a = np.array([0.05, -0.03])
    bias_g = 0.002
    ekf = PlanarInsEkf(InsNoise())
    ekf.initialise(truth["p"][0] + rng.normal(0, 0.5, 2), truth["yaw"][0] + rng.normal(0, 0.05), 0.7, 0.1)
    fix_every = int(IMU_HZ / fix_hz)
    log = []
    for k in range(1, len(truth["t"])):
        acc_true = np.array([truth["acc_fwd"][k], truth["acc_right"][k]])
        acc = acc_true + bias_a + rng.normal(0, 0.05 * math.sqrt(IMU_HZ), 2)
        gyro = truth["yaw_rate"][k] + bias_g + rng.normal(0, 1e-3 * math.sqrt(IMU_HZ))
        assert ekf.predict(acc, gyro, truth["dt"])
        t = truth["t"][k]
        in_gap = gap is not None and gap[0] <= t < gap[1]
        if k % fix_every == 0 and not in_gap:
            z = truth["p"][k] + rng.normal(0, fix_sigma_m, 2)
            res = ekf.update_position(z, np.eye(2) * fix_sigma_m ** 2)
            if k % (fix_every * 4) == 0:
                ekf.update_heading(truth["yaw"][k] + rng.normal(0, math.radians(2)), math.radians(2))
            if outlier_at_s is not None and abs(t - outlier_at_s) < 0.5 / fix_hz:
                bad = ekf.update_position(truth["p"][k] + [30.0, -20.0], np.eye(2) * fix_sigma_m ** 2)
                log.append(("outlier", t, bad))
            err = ekf.position_ne_m - truth["p"][k]
            log.append(("fix", t, res, err, ekf.cov_position_ne_m2))
        if k % 20 == 0:
            log.append(("out", t, ekf.position_ne_m - truth["p"][k], ekf.cov_position_ne_m2,
                        math.remainder(ekf.yaw_rad - truth["yaw"][k], 2 * math.pi)))
    return ekf, log


def test_converges_and_tracks():
    truth = drive()
    ekf, log = run_filter(truth)
    outs = [r for r in log if r[0] == "out" and r[1] > 15.0]
    err = np.array([np.hypot(*r[2]) for r in outs])
    yaw_err = np.array([abs(r[4]) for r in outs])
    assert np.median(err) < 0.4 and np.percentile(err, 95) < 0.8
    assert np.degrees(np.median(yaw_err)) < 2.0
    assert ekf.n_rejected == 0
    # the gyro bias (0.002 rad/s) is learnt
    assert ekf.x[7] == pytest.approx(0.002, abs=0.001)


def test_coasts_through_a_10_s_gap_with_growing_covariance():
    truth = drive()
    ekf, log = run_filter(truth, gap=(30.0, 40.0))
    outs = {round(r[1], 1): r for r in log if r[0] == "out"}
    before, end = outs[30.0], outs[39.9]
    assert np.hypot(*end[2]) < 3.0
    assert np.trace(end[3]) > 4 * np.trace(before[3])
    # the filter knows how uncertain it is: the error stays within 3 sigma of its covariance
    d2 = float(end[2] @ np.linalg.solve(end[3], end[2]))
    assert d2 < 11.8  # chi2(2) 99.7 %


def test_consistency_nees():
    truth = drive(40.0)
    nees = []
    for seed in range(6):
        _, log = run_filter(truth, seed=seed)
        for r in log:
            if r[0] == "out" and r[1] > 10.0:
                nees.append(float(r[2] @ np.linalg.solve(r[3], r[2])))
    mean = float(np.mean(nees))
    # 2 degrees of freedom: ideal 2 (measured 1.62). The band was 0.5-4, which passed a filter
    # 1.4x overconfident in sigma; now it fails one 1.25x overconfident or 1.4x underconfident (issue #20)
    assert 1.0 < mean < 3.0, mean


def test_outlier_is_gated():
    truth = drive(30.0)
    ekf, log = run_filter(truth, outlier_at_s=20.0)
    bad = [r[2] for r in log if r[0] == "outlier"]
    assert bad and not bad[0].accepted and "gate" in bad[0].reason
    assert ekf.n_rejected == 1
    errs = [np.hypot(*r[2]) for r in log if r[0] == "out" and r[1] > 20.0]
    assert max(errs) < 1.0


def test_heading_wrap_and_bad_imu():
    ekf = PlanarInsEkf()
    ekf.initialise([0, 0], math.radians(359.0), 1.0, math.radians(5))
    res = ekf.update_heading(math.radians(1.0), math.radians(1.0))
    assert res.accepted
    assert math.degrees(math.remainder(ekf.yaw_rad, 2 * math.pi)) == pytest.approx(0.9, abs=0.3)
    assert not ekf.predict([float("nan"), 0.0], 0.0, 0.005)
    assert not ekf.predict([0.0, 0.0], 0.0, -0.005)
    assert ekf.n_dropped_imu == 2
    with pytest.raises(RuntimeError):
        PlanarInsEkf().predict([0, 0], 0, 0.01)


def test_level_specific_force():
    R = R_ned_from_body_euler(0.1, -0.2, 0.0)
    a_true_level = np.array([0.4, -0.3, 0.0])
    f_body = R.T @ (a_true_level - [0, 0, 9.80665])
    np.testing.assert_allclose(level_specific_force(f_body, 0.1, -0.2), a_true_level[:2], atol=1e-12)


def _eq8_trials(landmark: bool, n_trials: int = 400) -> np.ndarray:
    """A standing camera (yaw 0.3 rad) fixes itself 10 times on one landmark 15 m ahead, 3 m right
    (offset noise 0.2 m per axis), its EKF started 0.5 m / 5 deg off (drawn from its own sigmas).
    ``landmark``: Eq. 8 fused by ``update_landmark``; else as the product did before issue #20:
    the fix computed with the filter's heading, fused as a position whose covariance holds the
    heading's share. Returns per trial (position NEES, heading NEES) against the truth."""
    out = []
    p, yaw, m_true, sm, sy = np.array([3.0, -2.0]), 0.3, np.array([15.0, 3.0]), 0.2, math.radians(5.0)

    def rot(a, m):
        return np.array([m[0] * math.cos(a) - m[1] * math.sin(a), m[0] * math.sin(a) + m[1] * math.cos(a)])

    L = p + rot(yaw, m_true)
    for seed in range(n_trials):
        rng = np.random.default_rng(seed)
        ekf = PlanarInsEkf()
        ekf.initialise(p + rng.normal(0.0, 0.5, 2), yaw + rng.normal(0.0, sy), 0.5, sy)
        for _ in range(10):
            m = m_true + rng.normal(0.0, sm, 2)
            if landmark:
                ekf.update_landmark(L, m, np.eye(2) * sm ** 2)  # a few of 4000 beyond the 99.9 % gate
            else:
                ye = ekf.yaw_rad
                J = np.array([-m[0] * math.sin(ye) - m[1] * math.cos(ye), m[0] * math.cos(ye) - m[1] * math.sin(ye)])
                ekf.update_position(L - rot(ye, m), np.eye(2) * sm ** 2 + np.outer(J, J) * ekf.sigma_yaw_rad ** 2)
        e = ekf.position_ne_m - p
        ey = math.remainder(ekf.yaw_rad - yaw, 2 * math.pi)
        out.append((float(e @ np.linalg.solve(ekf.cov_position_ne_m2, e)), ey ** 2 / ekf.sigma_yaw_rad ** 2))
    return np.array(out)


def test_eq8_landmark_update_is_consistent_where_the_independent_fix_was_not():
    """Issue #20: an Eq. 8 fix made with the filter's own heading, fused as an independent position,
    counts the heading's error again at every fix (measured: position NEES 10.2 over 400 trials, 2
    expected). As a landmark measurement with the heading in its Jacobian the filter knows the fix
    moves with its heading (measured 2.21 and heading NEES 1.15)."""
    new = _eq8_trials(landmark=True)
    old = _eq8_trials(landmark=False)
    assert 1.6 < new[:, 0].mean() < 2.6 and 0.75 < new[:, 1].mean() < 1.35, new.mean(axis=0)
    assert old[:, 0].mean() > 5.0, old.mean(axis=0)


def test_eq8_landmark_update_jacobian_matches_a_numeric_derivative():
    ekf = PlanarInsEkf()
    ekf.initialise((1.0, 2.0), 1.1, 0.5, 0.1)
    x0 = ekf.x
    m = np.array([12.0, -4.0])

    def h(yaw):
        c, s = math.cos(yaw), math.sin(yaw)
        return x0[:2] + np.array([m[0] * c - m[1] * s, m[0] * s + m[1] * c])

    # a measurement exactly at h(x): no innovation, the state stays; the heading's sigma shrinks
    # only through the Jacobian's yaw column (numeric: (h(yaw + e) - h(yaw - e)) / 2e)
    num = (h(1.1 + 1e-6) - h(1.1 - 1e-6)) / 2e-6
    P0 = ekf.P
    assert ekf.update_landmark(h(1.1), m, np.eye(2) * 0.04).accepted
    np.testing.assert_allclose(ekf.x, x0, atol=1e-9)
    H = np.zeros((2, 8))
    H[0, 0] = H[1, 1] = 1.0
    H[:, 4] = num
    S = H @ P0 @ H.T + np.eye(2) * 0.04
    P_expected = P0 - P0 @ H.T @ np.linalg.solve(S, H @ P0)
    np.testing.assert_allclose(ekf.P, P_expected, atol=1e-9)


def _old_inline_q(dt, q, n):
    """The white-acceleration block as both filters wrote it inline before shared.geometry.motion_models."""
    Q = np.zeros((2 * n, 2 * n))
    Q[:n, :n] = np.eye(n) * q * dt ** 3 / 3.0
    Q[:n, n:] = Q[n:, :n] = np.eye(n) * q * dt ** 2 / 2.0
    Q[n:, n:] = np.eye(n) * q * dt
    return Q


def test_white_acceleration_q_is_the_closed_form_and_both_filters_old_blocks():
    from filterpy.common import Q_continuous_white_noise

    from shared.estimation.relative_filter import RelativeFilter
    from shared.geometry.motion_models import white_acceleration_q

    rng = np.random.default_rng(3)
    cases = [(0.005, 0.0025), (0.02, 0.25), (1.0, 1.0), (0.1, 1.25)] + \
        [(float(dt), float(q)) for dt, q in zip(rng.uniform(1e-4, 3.0, 200), rng.uniform(1e-6, 5.0, 200), strict=True)]
    for dt, q in cases:
        for n in (2, 3):
            Q = white_acceleration_q(dt, q, n)
            eye = np.eye(n)
            closed = np.block([[eye * (q * dt ** 3 / 3.0), eye * (q * dt ** 2 / 2.0)],
                               [eye * (q * dt ** 2 / 2.0), eye * (q * dt)]])
            assert np.array_equal(Q, closed)  # bit for bit
            assert np.array_equal(Q, _old_inline_q(dt, q, n))  # what PlanarInsEkf (n 2) and RelativeFilter (n 3) had
            fp = Q_continuous_white_noise(dim=2, dt=dt, spectral_density=q, block_size=n, order_by_dim=False)
            np.testing.assert_allclose(Q, fp, rtol=5e-16, atol=0.0)  # filterpy's: the same to rounding
    # in the filters: the EKF's process noise and the relative filter's covariance growth
    ekf = PlanarInsEkf()
    ekf.initialise((0.0, 0.0), 0.3, 1.0, 0.1)
    assert ekf.predict(np.array([0.4, -0.2]), 0.05, 0.005)
    qa = ekf.noise.accel_noise_mps2_rthz ** 2
    assert np.array_equal(ekf._ekf.Q[:4, :4], _old_inline_q(0.005, qa, 2))
    assert not ekf._ekf.Q[:4, 4:].any() and not ekf._ekf.Q[4:, :4].any()
    rel = RelativeFilter(accel_noise_mps2_rthz=0.5)
    rel.look(10.0, [20.0, -5.0, 30.0], np.eye(2) * 4.0)
    P0 = rel.P.copy()
    rel.predict(10.25, [0.1, 0.2, 0.0])
    F = np.eye(6)
    F[:3, 3:] = np.eye(3) * 0.25
    assert np.array_equal(rel.P, F @ P0 @ F.T + _old_inline_q(0.25, rel.q, 3))


def test_carry_position_is_what_both_processes_wrote_inline():
    from shared.geometry.motion_models import carry_position

    rng = np.random.default_rng(4)
    for _ in range(200):
        p, v = rng.normal(0.0, 50.0, 2), rng.normal(0.0, 5.0, 2)
        A, B = rng.normal(0.0, 1.0, (2, 2)), rng.normal(0.0, 0.3, (2, 2))
        P, Pv = A @ A.T, B @ B.T
        dt = float(rng.uniform(0.0, 3.0))
        pos, cov = carry_position(p, P, v, Pv, dt)
        # the companion's late aerial fix, bit for bit
        assert np.array_equal(pos, p + v * dt) and np.array_equal(cov, P + Pv * dt ** 2)
        # the ground unit's publication multiplied by dt twice (its position the same): equal to rounding
        np.testing.assert_allclose(cov, P + Pv * dt * dt, rtol=1e-15, atol=1e-15)


def test_correlated_stream_worth_one_sample_per_averaging_time():
    from shared.estimation.ins_ekf import CorrelatedStream

    c = CorrelatedStream(1.5)
    # first sample white; 0.2 s later 7.5x the variance; the same instant again: the same error
    # (the largest factor, it was white before the review of issue #20); a pause of tau: white
    assert [c.variance_factor(t) for t in (1.0, 1.2, 1.2, 1.4, 3.0)] == pytest.approx([1.0, 7.5, 150.0, 7.5, 1.0])
    assert c.variance_factor(-100.0) == 1.0  # the clock restarted far back: a new stream
    assert CorrelatedStream(0.0).variance_factor(1.0) == CorrelatedStream(0.0).variance_factor(1.0) == 1.0
    # keys are independent sub-streams
    k = CorrelatedStream(2.0)
    assert k.variance_factor(1.0, "a") == k.variance_factor(1.1, "b") == 1.0
    # N samples at dt within one averaging time carry the information of one: the variance of their
    # information-weighted mean is tau / T of one sample's, as for an error of that averaging time
    s = CorrelatedStream(1.0)
    info = sum(1.0 / s.variance_factor(0.1 * i) for i in range(30))  # 3 s at 10 Hz
    assert info == pytest.approx(1.0 + 29 * 0.1, rel=1e-9)  # the first white, then 0.1 each: ~T / tau
    with pytest.raises(ValueError):
        CorrelatedStream(-1.0)


def test_a_fix_of_where_the_vehicle_was_equals_fusing_it_then_and_predicting_on():
    """A linear check with an independent path: with no process noise, no acceleration and biases
    known, p(t) = p(t - age) + v age exactly. So a fix of t - age fused with ``age_s`` into the state of
    t must give what fusing it into the state of t - age and predicting on to t gives (mean and
    covariance). Fused as current (the old call), it does not: the state is pulled back by v age."""
    quiet = InsNoise(1e-9, 1e-9, 1e-9, 1e-9)
    age_s, dt_s = 0.3, 0.01
    z, R = np.array([1.2, -0.4]), np.diag([0.3, 0.5])

    def started() -> PlanarInsEkf:
        ekf = PlanarInsEkf(quiet)
        ekf.initialise((0.0, 0.0), 0.7, 1.5, 0.05, vel_ne_mps=(4.0, -2.0), sigma_vel_mps=0.8,
                       sigma_accel_bias_mps2=1e-9, sigma_gyro_bias_rad_s=1e-9)
        return ekf

    then = started()
    assert then.update_position(z, R).accepted
    for _ in range(round(age_s / dt_s)):
        then.predict((0.0, 0.0), 0.0, dt_s)
    now, current = started(), started()
    for _ in range(round(age_s / dt_s)):
        now.predict((0.0, 0.0), 0.0, dt_s)
        current.predict((0.0, 0.0), 0.0, dt_s)
    assert now.update_position(z, R, age_s=age_s).accepted
    assert current.update_position(z, R).accepted
    np.testing.assert_allclose(now.position_ne_m, then.position_ne_m, atol=1e-6)
    np.testing.assert_allclose(now.velocity_ne_mps, then.velocity_ne_mps, atol=1e-6)
    np.testing.assert_allclose(now.cov_position_ne_m2, then.cov_position_ne_m2, atol=1e-6)
    assert np.hypot(*(current.position_ne_m - then.position_ne_m)) > 0.3  # v age = 1.34 m, partly taken
    with pytest.raises(ValueError, match="age_s"):
        now.update_position(z, R, age_s=float("nan"))
    with pytest.raises(ValueError, match="age_s"):
        now.update_position(z, R, age_s=5.0)
