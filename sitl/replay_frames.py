"""Cameras for a replay: :class:`FramesCamera` plays a frames folder (``index.csv`` + images, as
``scenefix-sitl scenario`` writes ``frames/uav/``) on the log's boot time, matched to the replay
timeline by :meth:`sitl.replay_log.ReplayLog.replay_time_of_boot`; :class:`NoCamera` never delivers a
frame (a telemetry-only replay). Used by :mod:`sitl.replay`.
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path

from sitl.replay_log import ReplayError, ReplayLog

log = logging.getLogger(__name__)


class FramesMismatch(ReplayError):
    """The frames folder has no frame inside the log's time: the telemetry is replayed without it."""



class FramesCamera:
    """A camera port that plays a frames folder (``index.csv`` with ``frame`` and ``time_usec`` =
    autopilot boot time, plus the images, as ``scenefix-sitl scenario`` writes ``frames/uav/``):
    each frame is delivered once the replay clock reaches its boot time."""

    def __init__(self, folder: str | Path, clock, replay_log: ReplayLog, image_glob: str = "uav_{frame:06d}.jpg"):
        d = Path(folder)
        for cand in (d, d / "frames" / "uav", d / "uav"):
            if (cand / "index.csv").is_file():
                d = cand
                break
        else:
            raise ReplayError(f"--frames {folder}: no index.csv there (nor in frames/uav/): not a frames folder")
        self.folder = d
        self.clock = clock
        self.frames: list[tuple[float, Path]] = []
        self.outside = self.missing = 0
        with open(d / "index.csv", newline="") as fh:
            reader = csv.DictReader(fh)
            cols = set(reader.fieldnames or ())
            if not {"frame", "time_usec"} <= cols:
                raise ReplayError(f"--frames {d}: index.csv needs columns frame, time_usec (has {sorted(cols)})")
            for row in reader:
                try:
                    k, t_boot = int(row["frame"]), int(row["time_usec"]) * 1e-6
                except (TypeError, ValueError):
                    self.missing += 1
                    continue
                img = d / image_glob.format(frame=k)
                if not img.is_file():
                    self.missing += 1
                    continue
                t = replay_log.replay_time_of_boot(t_boot)
                if t is None:
                    self.outside += 1
                    continue
                self.frames.append((t, img))
        self.frames.sort(key=lambda f: f[0])
        self._i = 0
        self.delivered = 0
        self.unreadable = 0
        if not self.frames:
            raise FramesMismatch(f"--frames {d}: none of its frames falls inside the log's boot time "
                                 f"({self.outside} outside, {self.missing} missing or unreadable rows): the folder "
                                 "does not match this log")
        if self.outside or self.missing:
            log.warning("replay: --frames %s: %d frame(s) outside the log's boot time, %d missing; %d will be played",
                        d, self.outside, self.missing, len(self.frames))

    def image_size(self) -> tuple[int, int] | None:
        import cv2

        img = cv2.imread(str(self.frames[0][1]))
        return None if img is None else (img.shape[1], img.shape[0])

    def read(self, timeout_s: float):
        from companion.ports import Frame

        now = self.clock.monotonic_s()
        if self._i >= len(self.frames) or self.frames[self._i][0] > now + 1e-9:
            return None
        # the latest frame due (a camera delivers the newest; older ones are skipped)
        while self._i + 1 < len(self.frames) and self.frames[self._i + 1][0] <= now + 1e-9:
            self._i += 1
        t, path = self.frames[self._i]
        self._i += 1
        import cv2

        img = cv2.imread(str(path))
        if img is None:
            self.unreadable += 1
            return None
        self.delivered += 1
        return Frame(t, img)

    def close(self) -> None:
        pass


class NoCamera:
    """A camera port that never delivers a frame (a telemetry-only replay of the ground process)."""

    connected = True

    def read(self, timeout_s: float):
        return None

    def close(self) -> None:
        pass
