"""scenefix benchmarks: measurements and evaluation protocols (``python -m benchmarks.<name>``).

May import everything of the project (:mod:`shared`, :mod:`ground`, :mod:`companion`, :mod:`sitl`);
nothing but the tests imports ``benchmarks``.
"""
