"""Finding the ground vehicle in the UAV's frames: an ArUco marker on its roof (cv2.aruco).

Returns the marker's centre in pixels (the intersection of its diagonals, which is the
projection of the physical centre under perspective) and its side length in pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

DICTIONARIES = {
    "4x4_50": cv2.aruco.DICT_4X4_50,
    "5x5_100": cv2.aruco.DICT_5X5_100,
    "6x6_250": cv2.aruco.DICT_6X6_250,
}


@dataclass(frozen=True)
class MarkerDetection:
    """One marker: its ``marker_id``, centre (u, v) in px, the four corners (4, 2) in px
    (OpenCV order: top-left, top-right, bottom-right, bottom-left of the marker) and the mean
    side length in px."""

    marker_id: int
    centre_px: tuple
    corners_px: np.ndarray
    side_px: float


def _diagonal_intersection(c: np.ndarray) -> tuple[float, float]:
    p, r = c[0], c[2] - c[0]
    q, s = c[1], c[3] - c[1]
    denom = r[0] * s[1] - r[1] * s[0]
    if abs(denom) < 1e-9:
        m = c.mean(axis=0)
        return float(m[0]), float(m[1])
    t = ((q - p)[0] * s[1] - (q - p)[1] * s[0]) / denom
    x = p + t * r
    return float(x[0]), float(x[1])


class MarkerDetector:
    """Detects the configured marker id (or any, with ``marker_id=None``) in BGR or grey frames."""

    def __init__(self, dictionary: str = "4x4_50", marker_id: int | None = 7) -> None:
        if dictionary not in DICTIONARIES:
            raise ValueError(f"unknown ArUco dictionary {dictionary!r}; one of {', '.join(DICTIONARIES)}")
        self.dictionary = cv2.aruco.getPredefinedDictionary(DICTIONARIES[dictionary])
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._detector = cv2.aruco.ArucoDetector(self.dictionary, params)
        self.marker_id = marker_id

    def detect(self, image: np.ndarray) -> list[MarkerDetection]:
        if image is None or image.size == 0:
            raise ValueError("empty image")
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        if grey.dtype != np.uint8:
            raise ValueError(f"expected an 8-bit image, got {grey.dtype}")
        corners, ids, _ = self._detector.detectMarkers(grey)
        out = []
        if ids is None:
            return out
        for c, i in zip(corners, ids.ravel(), strict=True):
            if self.marker_id is not None and int(i) != self.marker_id:
                continue
            c = c.reshape(4, 2).astype(float)
            side = float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
            out.append(MarkerDetection(int(i), _diagonal_intersection(c), c, side))
        return out

    def render(self, side_px: int, marker_id: int | None = None, border_bits: int = 1) -> np.ndarray:
        """The marker image (uint8), e.g. to print it or to put it on a simulated roof."""
        mid = self.marker_id if marker_id is None else marker_id
        return cv2.aruco.generateImageMarker(self.dictionary, int(mid), int(side_px), borderBits=border_bits)
