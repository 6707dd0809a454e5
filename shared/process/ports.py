"""Ports both processes share: the small interfaces a real device, a simulated one (``sitl``) or a
test fake plug in behind. Typing only (``typing.Protocol``), no I/O.

- :class:`CameraPort`: ``read(timeout_s) -> frame | None`` and ``close()``, generic in the frame it
  hands over: ``CameraPort[ground.camera.Frame]`` (colour + aligned depth + IMU, camera clock) on
  the ground unit, ``CameraPort[companion.ports.Frame]`` (colour, companion clock) on the UAV.
"""

from __future__ import annotations

from typing import Protocol, TypeVar

FrameT = TypeVar("FrameT", covariant=True)


class CameraPort(Protocol[FrameT]):
    """What a pipeline needs from a camera: frames that carry their own capture time."""

    def read(self, timeout_s: float) -> FrameT | None:
        """The next frame, or None when none arrived within ``timeout_s`` (a stalled camera)."""

    def close(self) -> None:
        """Release the device."""
