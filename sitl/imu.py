"""Simulated IMUs: the ground camera head's D435i-like IMU (accelerometer + gyro at 200 Hz) and
the UAV autopilot's IMU, from the analytic truth (:mod:`sitl.trajectory`).

Model per axis: ``measured = true + bias + white noise``; biases are constant over a scenario,
drawn from the seed and written to ``world.json`` (``sensors.imu_ground``), so the expected
dead-reckoning drift is known: with the biases removed, the position error of integrating the
accelerometer from a known initial state grows as ``sigma_a * sqrt(dt) * T^1.5 / sqrt(3)``
(white acceleration noise), with an uncorrected accelerometer bias as ``b T^2 / 2``.

Axes: FRD body of the sensor (x forward along the ground camera's boresight, y right, z down);
at rest level the accelerometer reads (0, 0, -9.80665) m/s^2 (specific force).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.geometry.units import GRAVITY_MPS2


@dataclass(frozen=True)
class ImuNoise:
    """White-noise standard deviations per sample and bias 1-sigma (SI units)."""

    accel_sigma_mps2: float = 0.02
    gyro_sigma_rad_s: float = 0.002
    accel_bias_sigma_mps2: float = 0.03
    gyro_bias_sigma_rad_s: float = 0.002


@dataclass
class ImuSamples:
    """``t_s`` (N,), ``gyro_rad_s`` (N, 3), ``accel_mps2`` (N, 3), and the biases used."""

    t_s: np.ndarray
    gyro_rad_s: np.ndarray
    accel_mps2: np.ndarray
    accel_bias_mps2: np.ndarray
    gyro_bias_rad_s: np.ndarray
    noise: ImuNoise


def simulate_imu(t_s, omega_body_rad_s, f_body_mps2, rng: np.random.Generator,
                 noise: ImuNoise = ImuNoise()) -> ImuSamples:
    """Noisy IMU samples from true body rates and specific force (both (N, 3), FRD)."""
    omega = np.asarray(omega_body_rad_s, float)
    f = np.asarray(f_body_mps2, float)
    ab = rng.normal(0.0, noise.accel_bias_sigma_mps2, 3)
    gb = rng.normal(0.0, noise.gyro_bias_sigma_rad_s, 3)
    gyro = omega + gb + rng.normal(0.0, noise.gyro_sigma_rad_s, omega.shape)
    acc = f + ab + rng.normal(0.0, noise.accel_sigma_mps2, f.shape)
    return ImuSamples(np.asarray(t_s, float), gyro, acc, ab, gb, noise)


def expected_position_drift_m(noise: ImuNoise, dt_s: float, duration_s: float) -> float:
    """1-sigma horizontal position drift per axis (m) after ``duration_s`` of strapdown integration
    with the biases removed: white accelerometer noise (``sigma_a sqrt(dt) T^1.5 / sqrt(3)``) and
    the gyro's tilt random walk times gravity (``g sigma_g sqrt(dt) T^2.5 / sqrt(20)``), combined."""
    T = float(duration_s)
    acc = noise.accel_sigma_mps2 * np.sqrt(dt_s) * T ** 1.5 / np.sqrt(3.0)
    tilt = GRAVITY_MPS2 * noise.gyro_sigma_rad_s * np.sqrt(dt_s) * T ** 2.5 / np.sqrt(20.0)
    return float(np.hypot(acc, tilt))
