"""scenefix sitl: the simulator and test bench (``scenefix-sitl``).

A deterministic synthetic street world with ground truth (:mod:`sitl.world`, :mod:`sitl.render`,
:mod:`sitl.trajectory`), scenario folders (:mod:`sitl.scenario`, its survey :mod:`sitl.survey`,
:mod:`sitl.aerial_survey`), fake ArduPilot autopilots and gimbal on real UDP
(:mod:`sitl.fake_autopilot`, :mod:`sitl.fake_rover`, :mod:`sitl.ardupilot` for the real SITL),
replay of recorded MAVLink (:mod:`sitl.replay`), the closed-loop runs and the demo
(:mod:`sitl.closed_loop`, :mod:`sitl.ground_loop`, :mod:`sitl.demo_run`, :mod:`sitl.evaluate`), and
the test-data generators (:mod:`sitl.synthetic_scenes`, :mod:`sitl.synthetic_signs`). See
``sitl/README.md``.

May import: :mod:`shared`, :mod:`ground` and :mod:`companion` (it runs both processes against its
world); never ``benchmarks`` or ``tests``. Nothing in the product imports ``sitl``.
"""
