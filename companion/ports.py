"""The companion's ports: the small interfaces its tasks talk through, so that a real camera, a
simulated one (``sitl``) or a test fake plug in without the tasks knowing which.

- the camera: :class:`shared.process.ports.CameraPort` of :class:`Frame` (``read(timeout_s) -> Frame | None``,
  the one definition both processes share); frames carry their capture time on the companion's
  clock (freshness is data).
- :class:`TargetDetector`: ``detect(image) -> list[(u_px, v_px)]``.
- :class:`MessageLink`: what :class:`shared.mavlink.link.MavLink` offers (send, poll, heartbeat).
- :func:`put_newest`: the bounded hand-over between threads (the newest kept, the oldest dropped).
"""

from __future__ import annotations

import queue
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


def put_newest(q: queue.Queue, item) -> bool | None:
    """Put ``item`` into the bounded ``q`` without blocking; when it is full, the oldest item goes
    first (a slow consumer gets the newest, never stale ones). None: there was room; True: the
    oldest was dropped; False: it was full but emptied meanwhile (nothing dropped)."""
    try:
        q.put_nowait(item)
        return None
    except queue.Full:
        try:
            q.get_nowait()
            dropped = True
        except queue.Empty:
            dropped = False
        q.put_nowait(item)
        return dropped
