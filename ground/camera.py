"""The ground unit's camera frames and the adapters of its camera port
(:class:`shared.process.ports.CameraPort` of :class:`Frame`): a live Intel RealSense D435i, a RealSense
``.bag`` recording, and frames handed over by a simulator scenario.

pyrealsense2 is optional (``pip install scenefix[realsense]``, plus Debian's ``libusb-1.0-0``) and
imported only inside :class:`RealSenseCamera`. Frames carry colour (BGR, uint8), the raw 16-bit
depth aligned to colour with its ``depth_scale_m`` (metres = raw * scale, 0 = invalid), the colour
intrinsics, and the IMU samples that arrived since the previous frame, converted from the
RealSense optical frame (x right, y down, z forward) to FRD (x forward, y right, z down).
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.geometry.camera import CameraIntrinsics

log = logging.getLogger(__name__)


class CameraUnavailable(RuntimeError):
    """The camera cannot be opened (library missing, no device, unreadable recording)."""


class FinalCameraError(CameraUnavailable):
    """A camera that reopening will not bring back (a recording that is not there): the process
    stops with this message instead of retrying."""


class EndOfRecording(FinalCameraError):
    """A recording (``camera.source = "bag"``) has no more frames: the process says so and stops."""


@dataclass(frozen=True)
class ImuSample:
    """One IMU reading on the camera's clock: ``t_s``; specific force (m/s^2) or rate (rad/s)
    in FRD; ``kind`` is "accel" or "gyro" (the D435i streams them separately)."""

    t_s: float
    kind: str
    value_frd: tuple


@dataclass(frozen=True)
class Frame:
    """A colour + depth frame: ``t_s`` on the camera's clock, ``color_bgr`` (H, W, 3) uint8,
    ``depth_raw`` (H, W) uint16 aligned to colour, ``depth_scale_m`` (m per raw unit),
    ``intrinsics`` of the colour image, ``imu`` samples since the previous frame."""

    t_s: float
    color_bgr: np.ndarray
    depth_raw: np.ndarray
    depth_scale_m: float
    intrinsics: CameraIntrinsics
    imu: tuple = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if self.color_bgr.ndim != 3 or self.color_bgr.shape[2] != 3 or self.color_bgr.dtype != np.uint8:
            raise ValueError(f"color_bgr must be (H, W, 3) uint8, got {self.color_bgr.shape} {self.color_bgr.dtype}")
        if self.depth_raw.shape != self.color_bgr.shape[:2] or self.depth_raw.dtype != np.uint16:
            raise ValueError(f"depth_raw must be {self.color_bgr.shape[:2]} uint16 (aligned to colour), got "
                             f"{self.depth_raw.shape} {self.depth_raw.dtype}")
        if not self.depth_scale_m > 0:
            raise ValueError(f"depth_scale_m must be > 0, got {self.depth_scale_m}")


def optical_to_frd(xyz) -> tuple:
    """RealSense optical axes (x right, y down, z forward) -> FRD (forward, right, down)."""
    return (float(xyz[2]), float(xyz[0]), float(xyz[1]))


class NumpyCamera:
    """Frames from memory (a simulator scenario or a test): the same port as the hardware."""

    def __init__(self, frames: Iterable[Frame]) -> None:
        self._it: Iterator[Frame] = iter(frames)
        self.closed = False

    def read(self, timeout_s: float) -> Frame | None:  # noqa: ARG002 - frames are already here
        if self.closed:
            raise CameraUnavailable("camera closed")
        return next(self._it, None)

    def close(self) -> None:
        self.closed = True


def _intrinsics_from_rs(intr) -> CameraIntrinsics:
    return CameraIntrinsics(float(intr.fx), float(intr.fy), float(intr.ppx), float(intr.ppy), int(intr.width),
                            int(intr.height))


class RealSenseCamera:
    """A D435/D435i, live or from a ``.bag`` recording, through pyrealsense2.

    ``bag``: path of a recording (played as fast as it is read, not in real time), or None for
    the live device (optionally by ``serial``). ``align``: reproject depth into the colour image
    (what the scene pipeline expects). ``imu``: stream accel + gyro from a live D435i.
    """

    def __init__(self, bag: str | Path | None = None, serial: str | None = None, width_px: int = 640,
                 height_px: int = 480, fps: int = 30, align: bool = True, imu: bool = True,
                 imu_buffer: int = 4000) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError as exc:  # the optional extra
            raise CameraUnavailable("pyrealsense2 is not installed: pip install 'scenefix[realsense]' "
                                    "(and Debian's libusb-1.0-0)") from exc
        self._rs = rs
        self._pipe = rs.pipeline()
        cfg = rs.config()
        if bag is not None:
            path = Path(bag)
            if not path.is_file():
                raise FinalCameraError(f"RealSense recording not found: {path}")
            cfg.enable_device_from_file(str(path), repeat_playback=False)
        else:
            if serial:
                cfg.enable_device(serial)
            cfg.enable_stream(rs.stream.color, width_px, height_px, rs.format.bgr8, fps)
            cfg.enable_stream(rs.stream.depth, width_px, height_px, rs.format.z16, fps)
        try:
            profile = self._pipe.start(cfg)
        except RuntimeError as exc:
            raise CameraUnavailable(f"cannot start RealSense pipeline: {exc}") from exc
        device = profile.get_device()
        self._playback = None
        self._bag = bag
        if bag is not None:
            self._playback = device.as_playback()
            self._playback.set_real_time(False)
        self.depth_scale_m = float(device.first_depth_sensor().get_depth_scale())
        self._align = rs.align(rs.stream.color) if align else None
        self._imu: collections.deque = collections.deque(maxlen=imu_buffer)
        self._imu_lock = threading.Lock()
        self._imu_pipe = None
        if imu and bag is None:
            self._start_imu(serial)

    def _start_imu(self, serial: str | None) -> None:
        rs = self._rs
        cfg = rs.config()
        if serial:
            cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.accel)
        cfg.enable_stream(rs.stream.gyro)
        pipe = rs.pipeline()

        def on_motion(frame) -> None:
            motion = frame.as_motion_frame()
            kind = "accel" if motion.get_profile().stream_type() == rs.stream.accel else "gyro"
            d = motion.get_motion_data()
            sample = ImuSample(motion.get_timestamp() * 1e-3, kind, optical_to_frd((d.x, d.y, d.z)))
            with self._imu_lock:
                self._imu.append(sample)

        try:
            pipe.start(cfg, on_motion)
        except RuntimeError as exc:
            log.warning("no IMU stream (a D435 without IMU?): %s", exc)
            return
        self._imu_pipe = pipe

    def read(self, timeout_s: float) -> Frame | None:
        rs = self._rs
        try:
            ok, frames = self._pipe.try_wait_for_frames(int(timeout_s * 1000))
        except RuntimeError as exc:
            raise CameraUnavailable(f"RealSense stream failed: {exc}") from exc
        if not ok:
            if self._playback is not None and self._playback.current_status() == rs.playback_status.stopped:
                raise EndOfRecording(f"end of recording {self._bag}")
            return None
        if self._align is not None:
            frames = self._align.process(frames)
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not color or not depth:
            log.warning("frameset without %s: skipped", "colour" if not color else "depth")
            return None
        color_np = np.asanyarray(color.get_data())
        if color.get_profile().format() == rs.format.rgb8:
            color_np = color_np[:, :, ::-1]
        intr = color.get_profile().as_video_stream_profile().get_intrinsics()
        if self._align is None:
            intr = depth.get_profile().as_video_stream_profile().get_intrinsics()
        with self._imu_lock:
            imu = tuple(self._imu)
            self._imu.clear()
        depth_np = np.asanyarray(depth.get_data()).copy()
        color_np = np.ascontiguousarray(color_np)
        if color_np.shape[:2] != depth_np.shape:  # unaligned: resample colour onto the depth grid
            import cv2

            color_np = cv2.resize(color_np, depth_np.shape[::-1], interpolation=cv2.INTER_AREA)
        return Frame(frames.get_timestamp() * 1e-3, color_np, depth_np, self.depth_scale_m, _intrinsics_from_rs(intr),
                     imu)

    def close(self) -> None:
        for pipe in (self._pipe, self._imu_pipe):
            if pipe is not None:
                try:
                    pipe.stop()
                except RuntimeError:
                    pass
