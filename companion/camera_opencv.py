"""The real camera adapter: OpenCV ``VideoCapture`` (a device index, a file, an RTSP URL or a
GStreamer pipeline string), stamping each frame with the companion clock at capture. Blocking
reads are fine here: the vision thread owns this object, never the control loop."""

from __future__ import annotations

import logging

import cv2

from companion.ports import Frame

log = logging.getLogger(__name__)


class OpenCvCamera:
    def __init__(self, source: str, width_px: int, height_px: int, clock) -> None:
        src = int(source) if source.isdigit() else source
        self._cap = cv2.VideoCapture(src)
        if not self._cap.isOpened():
            raise ConnectionError(f"cannot open camera {source!r}")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width_px)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height_px)
        self.size = (width_px, height_px)
        self.clock = clock

    def read(self, timeout_s: float) -> Frame | None:
        ok, image = self._cap.read()
        t = self.clock.monotonic_s()
        if not ok or image is None:
            return None
        if (image.shape[1], image.shape[0]) != self.size:
            image = cv2.resize(image, self.size)
        return Frame(t, image)

    def close(self) -> None:
        self._cap.release()
