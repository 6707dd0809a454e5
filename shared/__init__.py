"""scenefix.shared: what both processes use (the ground unit's and the UAV companion's).

Cut by concern: :mod:`shared.geometry` (pure math), :mod:`shared.estimation` (the filters),
:mod:`shared.mavlink` (the MAVLink boundary: decoders, the autopilot feed, gimbal commands, the one
pymavlink link), :mod:`shared.process` (config, CLI conventions, health, logging helpers, ports),
:mod:`shared.scenedb` (the scene database) and :mod:`shared.detector` (the sign detector); each
sub-package says what it may import, ``docs/ARCHITECTURE.md`` draws the house. Angles are radians and lengths metres
inside; MAVLink's degE7, mm, cdeg and degrees are converted once, at the link boundary
(:mod:`shared.geometry.units`).

May import: the standard library and third-party libraries only, never ``ground``, ``companion``,
``sitl``, ``benchmarks`` or ``tests`` (``tests/test_architecture.py``). The pure math imports no I/O
library: pymavlink only in :mod:`shared.mavlink.link`, torch only in the detector's training modules.
"""

__all__ = ["__version__"]
__version__ = "0.1.0"
