"""The companion's ports: the small interfaces its tasks talk through, so that a real camera, a
simulated one (``sitl``) or a test fake plug in without the tasks knowing which.

- the camera: :class:`shared.process.ports.CameraPort` of :class:`Frame` (``read(timeout_s) -> Frame | None``,
  the one definition both processes share); frames carry their capture time on the companion's
  clock (freshness is data).
- :class:`TargetDetector`: ``detect(image) -> list[(u_px, v_px)]``.
- :class:`MessageLink`: what :class:`shared.mavlink.link.MavLink` offers (send, poll, heartbeat).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One camera frame: BGR ``image`` and its capture time ``t_s`` (companion clock, s)."""

    t_s: float
    image: np.ndarray


class TargetDetector(Protocol):
    def detect(self, image: np.ndarray) -> list[tuple[float, float]]:
        """Centres (u, v) in px of the target in ``image``, best first."""


class MessageLink(Protocol):
    def send(self, msg_name: str, **fields) -> None: ...

    def send_heartbeat(self) -> None: ...

    def poll(self, max_messages: int = 200) -> list: ...

    def close(self) -> None: ...
