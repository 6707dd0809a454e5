"""The D435i's IMU as the ground EKF needs it: one job, the samples' timing and levelling, no filter.

- :class:`CameraClock`: camera time -> process time, with jump detection.
- :class:`ImuChain`: the samples that come with each frame (accel and gyro may arrive separately, at
  different rates). NaN / infinite samples are dropped and counted; each gyro sample becomes one
  :class:`GyroStep` (its time, rate and the time since the previous one), with the latest
  accelerometer sample levelled by the camera head's roll / pitch (calibrated from the first
  ``tilt_calibration_s`` of accelerometer samples, the vehicle standing at start). It also keeps the
  batches' arrival times on the process clock: how late the IMU is (:meth:`ImuChain.gap_s`).

What the steps do to the state (predict, coast over a gap, the no-sideslip constraint) is
:class:`ground.ins_driver.InsDriver`'s job.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from shared.estimation.ins_ekf import level_specific_force

log = logging.getLogger(__name__)


class CameraClock:
    """camera time -> process time: offset = min over recent frames of (arrival - capture),
    re-anchored (and counted) when it moves by more than ``jump_s`` (a camera clock jump)."""

    def __init__(self, jump_s: float = 1.0) -> None:
        self.offset_s: float | None = None
        self.jump_s = jump_s
        self.jumps = 0

    def observe(self, t_cam_s: float, t_now_s: float) -> bool:
        """Feed a frame; True when the camera clock jumped (the IMU chain must restart)."""
        off = t_now_s - t_cam_s
        if self.offset_s is None:
            self.offset_s = off
            return False
        if abs(off - self.offset_s) > self.jump_s:
            self.jumps += 1
            log.warning("camera clock jumped by %.3f s: re-anchored", self.offset_s - off)
            self.offset_s = off
            return True
        self.offset_s = min(self.offset_s, off) if off > self.offset_s - 0.05 else off
        return False

    def to_process(self, t_cam_s: float) -> float:
        return t_cam_s + (self.offset_s or 0.0)

    def to_camera(self, t_now_s: float) -> float:
        return t_now_s - (self.offset_s or 0.0)


@dataclass(frozen=True)
class GyroStep:
    """One gyro sample of the chain: camera time ``t_s``, rate ``gyro_frd_rad_s``, and ``dt_s`` since
    the previous one (None: the first sample of a chain, nothing to integrate yet)."""

    t_s: float
    gyro_frd_rad_s: np.ndarray
    dt_s: float | None


class ImuChain:
    """See the module notes. ``counts``: the owner's counter (``imu_chain_restarts``,
    ``imu_backwards`` ...); ``once(key, text)``: the owner's log-once-and-count."""

    def __init__(self, tilt_calibration_s: float, counts, once: Callable[[str, str], None]) -> None:
        self.tilt_calibration_s = tilt_calibration_s
        self.counts = counts
        self._once = once
        self.clock = CameraClock()
        self.last_rx_s: float | None = None  # process time of the last IMU batch
        self.batch_interval_s = 0.0  # IMU batches come with frames: their usual spacing
        self.last_gyro_t_s: float | None = None  # camera time of the chain's last gyro sample
        self.accel_frd_mps2: np.ndarray | None = None
        self.gyro_frd_rad_s: np.ndarray = np.zeros(3)
        self.accel_level_mps2: np.ndarray = np.zeros(2)
        """The latest accelerometer sample levelled by the head's tilt (set at each integrable step)."""
        self.roll_rad = 0.0
        self.pitch_rad = 0.0
        self.tilt_ready = False
        self._tilt_samples: list = []

    def restart(self, why: str) -> None:
        """The next gyro sample starts a new chain (a camera clock jump)."""
        self.last_gyro_t_s = None
        self.counts["imu_chain_restarts"] += 1
        log.warning("IMU chain restarted: %s", why)

    def begin_batch(self, now_s: float) -> float | None:
        """A frame's first IMU samples arrived at process time ``now_s``: the time since the previous
        batch (None for the first), which also updates the usual batch spacing."""
        gap_s = None
        if self.last_rx_s is not None:
            gap_s = now_s - self.last_rx_s
            if 0.0 < gap_s < 2.0:
                self.batch_interval_s += 0.1 * (gap_s - self.batch_interval_s)
        self.last_rx_s = now_s
        return gap_s

    def steps(self, samples, max_gap_s: float) -> Iterator[GyroStep]:
        """The gyro steps of ``samples`` (camera time, FRD; accel samples update the levelling);
        a step whose ``dt_s`` is at most ``max_gap_s`` also levels the latest accel sample into
        :attr:`accel_level_mps2` (when there is one). Repeated or backwards times are dropped."""
        for s in samples:
            v = np.asarray(s.value_frd, dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)) or not math.isfinite(s.t_s):
                self._once("imu_nonfinite", f"IMU {s.kind} sample with NaN/inf dropped: {s.value_frd}")
                continue
            if s.kind == "accel":
                self.accel_frd_mps2 = v
                if not self.tilt_ready:
                    self._tilt_samples.append((s.t_s, v))
                    self._calibrate_tilt()
                continue
            if s.kind != "gyro":
                continue
            self.gyro_frd_rad_s = v
            if self.last_gyro_t_s is None:
                self.last_gyro_t_s = s.t_s
                yield GyroStep(s.t_s, v, None)
                continue
            dt = s.t_s - self.last_gyro_t_s
            if dt <= 0:
                self._once("imu_backwards", f"IMU time went backwards or repeated ({dt * 1e3:.2f} ms): sample dropped")
                continue
            self.last_gyro_t_s = s.t_s
            if dt <= max_gap_s and self.accel_frd_mps2 is not None:
                self.accel_level_mps2 = level_specific_force(self.accel_frd_mps2, self.roll_rad, self.pitch_rad)
            yield GyroStep(s.t_s, v, dt)

    def _calibrate_tilt(self) -> None:
        t0 = self._tilt_samples[0][0]
        if self._tilt_samples[-1][0] - t0 < self.tilt_calibration_s:
            return
        f = np.mean([v for _, v in self._tilt_samples], axis=0)
        self.roll_rad = math.atan2(-f[1], -f[2])
        self.pitch_rad = math.atan2(f[0], math.hypot(f[1], f[2]))
        self.tilt_ready = True
        self._tilt_samples.clear()
        log.info("camera head tilt: roll %.2f deg, pitch %.2f deg", math.degrees(self.roll_rad),
                 math.degrees(self.pitch_rad))

    def gap_s(self, now_s: float) -> float:
        """How late the IMU is: time since the last batch beyond the usual batch spacing."""
        if self.last_rx_s is None:
            return math.inf
        return max(now_s - self.last_rx_s - 1.5 * self.batch_interval_s, 0.0)
