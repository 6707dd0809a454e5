"""Camera sources for the ground process: a simulator scenario folder behind the camera port, the
reconnecting wrapper every source runs in, and the factory that opens what the config names.

- :class:`ScenarioCamera`: ``frames/ground/color_*.jpg`` + ``depth_*.png`` (mm) + ``index.csv``
  and ``imu_ground.csv`` (200 Hz, FRD of the camera head) of a ``scenefix-sitl scenario`` folder,
  delivered on the process clock (simulated or wall), with the IMU samples since the previous
  frame, like :class:`~ground.camera.RealSenseCamera`. ``faults`` inject what the hardware does
  wrong (unplugged windows, all-invalid depth, NaN IMU samples, a timestamp jump) for tests.
- :class:`FolderCamera`: a folder of photos (``scenefix-ground --frames DIR``: a survey walk with a
  phone) played in name order, at the times of ``timestamps.csv`` (``image,t_s``), else of the
  photos' EXIF DateTimeOriginal, else at a fixed rate; no depth (every pixel invalid) and no IMU.
  Bad input (no photos, a bad timestamps row) is a :class:`FramesError` naming the file and line;
  a photo that cannot be decoded is skipped with a log line (``skipped``).
- :class:`ReconnectingCamera`: a device error closes the camera and reopens it with exponential
  back-off; a stall (no frame for ``stall_timeout_s``) is logged once. Never raises from ``read``.
"""

from __future__ import annotations

import csv
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ground.camera import CameraUnavailable, FinalCameraError, Frame, ImuSample
from shared.geometry.camera import CameraIntrinsics

log = logging.getLogger(__name__)

DEPTH_SCALE_M = 0.001  # scenario depth PNGs are millimetres


@dataclass(frozen=True)
class ScenarioFaults:
    """Hardware faults to inject, as scenario-time windows ``(t0_s, t1_s)``: the camera unplugged
    (reads and reopens fail, frames and IMU samples in the window are lost), all-invalid depth
    (every depth pixel 0), NaN IMU samples (every ``nan_imu_every``-th sample inside the window
    becomes NaN), and a camera timestamp jump of ``clock_jump_s`` from ``clock_jump_at_s`` on."""

    unplugged_s: tuple = ()
    invalid_depth_s: tuple = ()
    nan_imu_s: tuple = ()
    nan_imu_every: int = 3
    clock_jump_at_s: float | None = None
    clock_jump_s: float = 0.0

    @staticmethod
    def _inside(t_s: float, windows) -> bool:
        return any(a <= t_s < b for a, b in windows)


class ScenarioCamera:
    """A scenario folder's ground camera on ``clock`` (``monotonic_s()``): the frame captured at
    scenario time t is available once ``clock.monotonic_s() - t0 >= t``. ``t0`` is the clock at
    construction unless given (a SimClock from 0: pass 0). ``realtime``: ``read`` waits up to its
    timeout for the next frame (a wall-clock run); otherwise it never waits."""

    def __init__(self, scenario_dir: str | Path, clock, t0_s: float | None = None, realtime: bool = False,
                 faults: ScenarioFaults = ScenarioFaults(), start_s: float = 0.0) -> None:
        root = Path(scenario_dir)
        index = root / "frames" / "ground" / "index.csv"
        if not index.is_file():
            raise CameraUnavailable(f"not a scenario folder (no {index})")
        self.root = root
        self.clock = clock
        self.t0_s = clock.monotonic_s() if t0_s is None else t0_s
        self.realtime = realtime
        self.faults = faults
        with index.open(newline="") as fh:
            self.frames = [(r["frame"], float(r["t_s"])) for r in csv.DictReader(fh) if float(r["t_s"]) >= start_s]
        imu = np.loadtxt(root / "imu_ground.csv", delimiter=",", skiprows=1, ndmin=2)
        self.imu_t_s = imu[:, 0]
        self.imu_gyro = imu[:, 2:5]
        self.imu_accel = imu[:, 5:8]
        import json

        sensors = json.loads((root / "world.json").read_text())["sensors"]["ground_camera"]
        self.intrinsics = CameraIntrinsics(float(sensors["fx_px"]), float(sensors["fy_px"]), float(sensors["cx_px"]),
                                           float(sensors["cy_px"]), int(sensors["width_px"]),
                                           int(sensors["height_px"]))
        self.next_frame = 0
        self.next_imu = int(np.searchsorted(self.imu_t_s, start_s - 1e-9))
        self.frames_dropped = 0
        self.frames_delivered = 0
        self.closed = False

    # --- the fault model ---------------------------------------------------------------------
    def _t_now(self) -> float:
        return self.clock.monotonic_s() - self.t0_s

    def unplugged(self) -> bool:
        return ScenarioFaults._inside(self._t_now(), self.faults.unplugged_s)

    def reopen(self) -> ScenarioCamera:
        """What a reconnect does: fails while unplugged; afterwards delivers from now on."""
        if self.unplugged():
            raise CameraUnavailable("no RealSense device (unplugged)")
        self.closed = False
        return self

    @property
    def duration_s(self) -> float:
        return self.frames[-1][1] if self.frames else 0.0

    def finished(self) -> bool:
        return self.next_frame >= len(self.frames)

    # --- the port ------------------------------------------------------------------------------
    def _imu_until(self, t_s: float) -> tuple:
        k1 = int(np.searchsorted(self.imu_t_s, t_s + 1e-9))
        out = []
        f = self.faults
        for k in range(self.next_imu, k1):
            t = float(self.imu_t_s[k])
            if ScenarioFaults._inside(t, f.unplugged_s):
                continue
            gyro, accel = self.imu_gyro[k], self.imu_accel[k]
            if ScenarioFaults._inside(t, f.nan_imu_s) and k % f.nan_imu_every == 0:
                gyro = np.array([np.nan, gyro[1], gyro[2]])
            t_cam = t + (f.clock_jump_s if f.clock_jump_at_s is not None and t >= f.clock_jump_at_s else 0.0)
            out.append(ImuSample(t_cam, "accel", tuple(float(v) for v in accel)))
            out.append(ImuSample(t_cam, "gyro", tuple(float(v) for v in gyro)))
        self.next_imu = max(self.next_imu, k1)
        return tuple(out)

    def read(self, timeout_s: float) -> Frame | None:
        if self.closed:
            raise CameraUnavailable("camera closed")
        if self.unplugged():
            self.closed = True
            raise CameraUnavailable("RealSense device disconnected")
        if self.finished():
            return None
        now = self._t_now()
        due_t = self.frames[self.next_frame][1]
        if due_t > now + 1e-9:
            if not self.realtime or due_t - now > timeout_s:
                return None
            import time

            time.sleep(due_t - now)
            now = self._t_now()
        # the latest frame already captured; older ones are dropped (as a RealSense queue of 1)
        k = self.next_frame
        while k + 1 < len(self.frames) and self.frames[k + 1][1] <= now + 1e-9:
            k += 1
        self.frames_dropped += k - self.next_frame
        name, t_s = self.frames[k]
        self.next_frame = k + 1
        if ScenarioFaults._inside(t_s, self.faults.unplugged_s):
            return None
        color = cv2.imread(str(self.root / "frames" / "ground" / f"color_{name}.jpg"), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(self.root / "frames" / "ground" / f"depth_{name}.png"), cv2.IMREAD_UNCHANGED)
        if color is None or depth is None:
            log.warning("scenario frame %s unreadable: skipped", name)
            return None
        if ScenarioFaults._inside(t_s, self.faults.invalid_depth_s):
            depth = np.zeros_like(depth)
        f = self.faults
        t_cam = t_s + (f.clock_jump_s if f.clock_jump_at_s is not None and t_s >= f.clock_jump_at_s else 0.0)
        self.frames_delivered += 1
        return Frame(t_cam, color, depth.astype(np.uint16), DEPTH_SCALE_M, self.intrinsics, self._imu_until(t_s))

    def close(self) -> None:
        self.closed = True


IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
TIMESTAMPS_FILE = "timestamps.csv"


class FramesError(ValueError):
    """A photo folder or timestamps file that cannot be played; the message names the file (and line)."""


def list_photos(folder: str | Path) -> list[Path]:
    """The photos (jpg/jpeg/png, any case) directly in ``folder``, in name order."""
    root = Path(folder)
    if not root.is_dir():
        raise FramesError(f"{root}: not a folder")
    photos = sorted(p for p in root.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not photos:
        raise FramesError(f"{root}: no photos (*.jpg, *.jpeg, *.png) in it")
    return photos


def read_timestamps(path: str | Path, photos: list[Path]) -> list[float]:
    """``t_s`` per photo (in ``photos``' order) from a CSV with ``image`` and ``t_s`` columns: every
    photo needs a row, every row a photo; times finite and increasing in name order."""
    path = Path(path)
    names = {p.name: i for i, p in enumerate(photos)}
    times: list[float | None] = [None] * len(photos)
    try:
        with path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            cols = [c.strip() for c in reader.fieldnames or []]
            if "image" not in cols or "t_s" not in cols:
                raise FramesError(f"{path} line 1: needs the columns image,t_s (got {','.join(cols) or 'nothing'})")
            for row in reader:
                where = f"{path} line {reader.line_num}"
                row = {k.strip(): (v or "").strip() for k, v in row.items() if k is not None}
                name, t_txt = Path(row["image"]).name, row["t_s"]
                if name not in names:
                    raise FramesError(f"{where}: image {row['image']!r} is not a photo in {photos[0].parent}")
                try:
                    t_s = float(t_txt)
                except ValueError:
                    raise FramesError(f"{where}: t_s {t_txt!r} is not a number") from None
                if not math.isfinite(t_s):
                    raise FramesError(f"{where}: t_s {t_txt!r} is not finite")
                if times[names[name]] is not None:
                    raise FramesError(f"{where}: {name} is listed twice")
                times[names[name]] = t_s
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise FramesError(f"{path}: cannot read ({exc})") from None
    missing = [p.name for p, t in zip(photos, times, strict=True) if t is None]
    if missing:
        raise FramesError(f"{path}: no t_s for {', '.join(missing[:5])}" + (" ..." if len(missing) > 5 else ""))
    for k in range(1, len(photos)):
        if not times[k] > times[k - 1]:
            raise FramesError(f"{path}: t_s must increase in name order: {photos[k].name} ({times[k]}) is not after "
                              f"{photos[k - 1].name} ({times[k - 1]})")
    return times  # type: ignore[return-value]


def exif_time_s(path: Path) -> float | None:
    """EXIF DateTimeOriginal (+ SubSecTimeOriginal) as seconds on the camera's own clock, or None."""
    from datetime import datetime

    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            ifd = im.getexif().get_ifd(0x8769)  # the Exif sub-IFD
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError):
        return None
    text, sub = ifd.get(36867), ifd.get(37521)  # DateTimeOriginal, SubSecTimeOriginal
    try:
        t = datetime.strptime(str(text).strip(), "%Y:%m:%d %H:%M:%S").timestamp()
        frac = float(f"0.{str(sub).strip()}") if sub is not None and str(sub).strip().isdigit() else 0.0
    except ValueError:
        return None
    return t + frac


def photo_times_s(photos: list[Path], timestamps: str | Path | None, rate_hz: float) -> tuple[list[float], str]:
    """Per photo its time (s, from 0 at the first) and where it came from: the timestamps file
    (``timestamps`` or the folder's ``timestamps.csv``), else the EXIF times when every photo has
    one and they increase, else ``1 / rate_hz`` apart."""
    path = Path(timestamps) if timestamps else photos[0].parent / TIMESTAMPS_FILE
    if timestamps and not path.is_file():
        raise FramesError(f"{path}: timestamps file not found")
    if path.is_file():
        times, source = read_timestamps(path, photos), str(path)
    else:
        exif = [exif_time_s(p) for p in photos]
        if all(t is not None for t in exif) and all(b > a for a, b in zip(exif, exif[1:], strict=False)):
            times, source = exif, "EXIF DateTimeOriginal"
        else:
            if any(t is not None for t in exif):
                log.warning("%s: EXIF times missing or not increasing in name order: photos played %.3g s apart",
                            photos[0].parent, 1.0 / rate_hz)
            times, source = [k / rate_hz for k in range(len(photos))], f"{rate_hz:g} Hz (no timestamps)"
    return [float(t - times[0]) for t in times], source


class FolderCamera:
    """A folder of photos as the camera (a phone walk): every photo in name order (none dropped:
    a replay), the photo at time t delivered once ``clock.monotonic_s() - t0_s >= t``; colour only
    (depth all invalid, no IMU samples), intrinsics from the image size and ``hfov_deg``.
    ``realtime``: ``read`` waits up to its timeout for the next photo. ``last_image`` names the
    photo of the last frame; ``skipped`` lists (name, t_s, why) of photos that could not be read."""

    def __init__(self, folder: str | Path, clock, rate_hz: float = 1.0, timestamps: str | Path | None = None,
                 hfov_deg: float = 65.0, t0_s: float | None = None, realtime: bool = False) -> None:
        self.photos = list_photos(folder)
        self.times_s, self.time_source = photo_times_s(self.photos, timestamps, rate_hz)
        log.info("%s: %d photos over %.1f s (times: %s)", folder, len(self.photos), self.times_s[-1],
                 self.time_source)
        self.clock = clock
        self.t0_s = clock.monotonic_s() if t0_s is None else t0_s
        self.realtime = realtime
        self.tan_half_hfov = math.tan(math.radians(hfov_deg) / 2.0)
        self.next_index = 0
        self.last_image: str | None = None
        self.skipped: list[tuple[str, float, str]] = []
        self.frames_delivered = 0

    def finished(self) -> bool:
        return self.next_index >= len(self.photos)

    def reopen(self) -> FolderCamera:
        return self

    def intrinsics(self, width_px: int, height_px: int) -> CameraIntrinsics:
        f_px = 0.5 * width_px / self.tan_half_hfov
        return CameraIntrinsics(f_px, f_px, 0.5 * width_px, 0.5 * height_px, width_px, height_px)

    def read(self, timeout_s: float) -> Frame | None:
        if self.finished():
            return None
        t_s = self.times_s[self.next_index]
        wait_s = t_s - (self.clock.monotonic_s() - self.t0_s)
        if wait_s > 1e-9:
            if not self.realtime or wait_s > timeout_s:
                return None
            import time

            time.sleep(wait_s)
        path = self.photos[self.next_index]
        self.next_index += 1
        color = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if color is None or color.size == 0:
            log.warning("photo %s cannot be decoded: skipped", path)
            self.skipped.append((path.name, t_s, "unreadable"))
            return None
        h, w = color.shape[:2]
        self.last_image = path.name
        self.frames_delivered += 1
        return Frame(t_s, color, np.zeros((h, w), np.uint16), DEPTH_SCALE_M, self.intrinsics(w, h), ())

    def close(self) -> None:
        pass


class ReconnectingCamera:
    """Wraps a camera factory: ``read`` returns a frame or None, never raises. A
    :class:`CameraUnavailable` (or any driver error) closes the camera and schedules a reopen
    after ``min_s``, doubling up to ``max_s`` while it keeps failing. ``connected`` says whether a
    camera is open; ``disconnects`` / ``reconnects`` / ``stalls`` count events. A
    :class:`~ground.camera.FinalCameraError` (a recording missing or at its end) is not retried:
    it propagates."""

    def __init__(self, open_fn: Callable[[], object], now_s: Callable[[], float], min_s: float = 0.5,
                 max_s: float = 10.0, stall_timeout_s: float = 2.0) -> None:
        self._open_fn = open_fn
        self._now = now_s
        self.min_s, self.max_s = min_s, max_s
        self.stall_timeout_s = stall_timeout_s
        self.camera = None
        self.backoff_s = min_s
        self.next_try_s = now_s()
        self.disconnects = 0
        self.reconnects = 0
        self.failed_opens = 0
        self.stalls = 0
        self.last_frame_s: float | None = None
        self._stalled = False
        self._ever_opened = False

    @property
    def connected(self) -> bool:
        return self.camera is not None

    def _try_open(self) -> None:
        now = self._now()
        if now < self.next_try_s:
            return
        try:
            self.camera = self._open_fn()
        except FinalCameraError:
            raise
        except CameraUnavailable as exc:
            self.failed_opens += 1
            self.next_try_s = now + self.backoff_s
            log.warning("camera: cannot open (%s); retrying in %.1f s", exc, self.backoff_s)
            self.backoff_s = min(self.backoff_s * 2.0, self.max_s)
            return
        if self._ever_opened:
            self.reconnects += 1
            log.info("camera: reconnected")  # the fault was the WARNING when it went; this is its end
        else:
            log.info("camera: opened")
        self._ever_opened = True
        self.backoff_s = self.min_s
        self.last_frame_s = now

    def read(self, timeout_s: float) -> Frame | None:
        if self.camera is None:
            self._try_open()
            if self.camera is None:
                return None
        try:
            frame = self.camera.read(timeout_s)
        except FinalCameraError:
            raise
        except Exception as exc:  # noqa: BLE001 - a driver error must not stop the process
            self.disconnects += 1
            log.error("camera: lost (%s: %s); the EKF coasts, reconnecting", type(exc).__name__, exc)
            try:
                self.camera.close()
            except Exception:  # noqa: BLE001
                pass
            self.camera = None
            self.next_try_s = self._now() + self.backoff_s
            return None
        now = self._now()
        if frame is None:
            if not self._stalled and self.last_frame_s is not None and now - self.last_frame_s > self.stall_timeout_s:
                self._stalled = True
                self.stalls += 1
                log.warning("camera: no frame for %.1f s (stall)", now - self.last_frame_s)
            return None
        if self._stalled:
            log.info("camera: frames back after %.1f s", now - (self.last_frame_s or now))
            self._stalled = False
        self.last_frame_s = now
        return frame

    def close(self) -> None:
        if self.camera is not None:
            try:
                self.camera.close()
            except Exception:  # noqa: BLE001
                pass
            self.camera = None


def open_camera_factory(cfg, clock) -> Callable[[], object]:
    """A factory for the source ``cfg`` (:class:`ground.config.CameraConfig`) names."""
    if cfg.source in ("realsense", "bag"):
        from ground.camera import RealSenseCamera

        def open_rs():
            return RealSenseCamera(bag=cfg.bag_path or None if cfg.source == "bag" else None,
                                   serial=cfg.serial or None, width_px=cfg.width_px, height_px=cfg.height_px,
                                   fps=cfg.fps)

        return open_rs
    if cfg.source == "scenario":
        cam = ScenarioCamera(cfg.scenario_dir, clock, realtime=True)
        return cam.reopen
    if cfg.source == "frames":
        cam = open_folder_camera(cfg, clock, realtime=True)
        return cam.reopen
    raise ValueError("camera.source = 'external' needs a camera handed to GroundApp")


def open_folder_camera(cfg, clock, t0_s: float | None = None, realtime: bool = False) -> FolderCamera:
    """The :class:`FolderCamera` that ``cfg`` (``source = 'frames'``) names."""
    return FolderCamera(cfg.frames_dir, clock, cfg.frames_rate_hz, cfg.frames_timestamps or None, cfg.frames_hfov_deg,
                        t0_s, realtime)
