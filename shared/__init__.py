"""scenefix.shared: what both processes use (the ground unit's and the UAV companion's).

Pure math (geometry, geodesy, estimation, scoring), the scene database (:mod:`shared.scenedb`), the
sign detector (:mod:`shared.detector`), the MAVLink boundary (decoders, the autopilot feed, gimbal
commands, the one pymavlink link) and process plumbing (config, health, logging helpers, ports);
``docs/ARCHITECTURE.md`` groups the modules by concern. Angles are radians and lengths metres
inside; MAVLink's degE7, mm, cdeg and degrees are converted once, at the link boundary
(:mod:`shared.units`).

May import: the standard library and third-party libraries only, never ``ground``, ``companion``,
``sitl``, ``benchmarks`` or ``tests`` (``tests/test_architecture.py``). The pure math imports no I/O
library: pymavlink only in :mod:`shared.link`, torch only in the detector's training modules.
"""

__all__ = ["__version__"]
__version__ = "0.1.0"
