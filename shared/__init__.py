"""scenefix.shared: what both processes use.

Pure math (geometry, geodesy, estimation, scoring) lives here and imports no I/O library.
Angles are radians and lengths metres inside; MAVLink's degE7, mm, cdeg and degrees are
converted once, at the link boundary (:mod:`shared.units`).
"""

__all__ = ["__version__"]
__version__ = "0.1.0"
