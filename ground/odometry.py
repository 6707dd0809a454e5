"""The depth-camera odometer stage: forward (and sideways) speed between consecutive frames from their grey images,
the previous depth and the gyro's rotation in between (:mod:`shared.estimation.depth_odometry`), for the EKF's
forward-speed update. Keeps only the previous frame."""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import cv2
import numpy as np

from ground.camera import Frame
from shared.estimation.depth_odometry import forward_motion_photometric, rotation_from_gyro_frd


class OdometerSpeed(NamedTuple):
    """One reading: along the boresight and sideways (to the right), m/s, each with its 1-sigma: the mean
    speeds between the two frames, at camera times ``t0_s`` and ``t1_s`` (None: not known)."""

    speed_mps: float
    sigma_mps: float
    lateral_mps: float
    sigma_lateral_mps: float
    t0_s: float | None = None
    t1_s: float | None = None


class DepthOdometer:
    """``process(frame) -> OdometerSpeed | None``; ``max_speed_mps`` bounds the search; frames
    further apart than ``max_dt_s`` (drops, reconnects) restart it. The gyro's rotation between two
    frames is taken as known to ``gyro_bias_sigma_rad_s`` times the interval (its uncorrected bias) and
    ``gyro_time_sigma_s`` times its rate (the IMU's and the frame's clocks), and the image corrects it
    (:func:`shared.estimation.depth_odometry.forward_motion_photometric`'s ``sigma_rotation_rad``;
    0 and 0: the gyro trusted). ``depth_sigma_at_1m_m``: the depth's noise (times z^2) each point is
    weighted by (0: depths taken as exact)."""

    def __init__(self, max_speed_mps: float = 10.0, max_dt_s: float = 0.6, sigma_floor_mps: float = 0.05,
                 gyro_bias_sigma_rad_s: float = 0.01, gyro_time_sigma_s: float = 0.005,
                 depth_sigma_at_1m_m: float = 0.0026) -> None:
        self.max_speed_mps = max_speed_mps
        self.max_dt_s = max_dt_s
        self.sigma_floor_mps = sigma_floor_mps
        self.gyro_bias_sigma_rad_s = gyro_bias_sigma_rad_s
        self.gyro_time_sigma_s = gyro_time_sigma_s
        self.depth_sigma_at_1m_m = depth_sigma_at_1m_m
        self._prev = None
        self.last_s = 0.0
        self.results = 0
        self.refused = 0

    def process(self, frame: Frame) -> OdometerSpeed | None:
        t0 = time.perf_counter()
        gray = cv2.cvtColor(frame.color_bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
        depth = frame.depth_raw.astype(np.float32) * np.float32(frame.depth_scale_m)
        gyro = [(s.t_s, s.value_frd) for s in frame.imu if s.kind == "gyro"
                and all(math.isfinite(v) for v in s.value_frd)]
        prev, self._prev = self._prev, (frame.t_s, gray, depth)
        out = None
        if prev is not None:
            t_prev, g0, z0 = prev
            dt = frame.t_s - t_prev
            if 0.0 < dt <= self.max_dt_s and gyro:
                ts = np.array([g[0] for g in gyro])
                dts = np.diff(np.concatenate([[t_prev], ts]))
                R = rotation_from_gyro_frd(np.array([g[1] for g in gyro]), np.clip(dts, 0.0, 0.05))
                d_max = self.max_speed_mps * dt
                i = frame.intrinsics
                turned_rad = math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0)))
                sigma_rot_rad = math.hypot(self.gyro_bias_sigma_rad_s * dt, self.gyro_time_sigma_s * turned_rad / dt)
                fm = forward_motion_photometric(g0, z0, gray, i.fx_px, i.fy_px, i.cx_px, i.cy_px, R, d_max,
                                                d_min_m=-0.3 * d_max, step_m=max(0.01, d_max / 80.0),
                                                sigma_rotation_rad=sigma_rot_rad,
                                                depth_sigma_at_1m_m=self.depth_sigma_at_1m_m)
                if fm is not None:
                    self.results += 1
                    out = OdometerSpeed(fm.d_m / dt, max(fm.sigma_m / dt, self.sigma_floor_mps), fm.lateral_m / dt,
                                        max(fm.sigma_lateral_m / dt, self.sigma_floor_mps), t_prev, frame.t_s)
                else:
                    self.refused += 1
        self.last_s = time.perf_counter() - t0
        return out
