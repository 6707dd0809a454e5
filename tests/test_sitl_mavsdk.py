"""An independent MAVLink client checks the fake autopilot: the ``mavsdk`` package (v4, the native
C++ MAVSDK through ctypes) reads Telemetry positions equal to the simulated ones, and its Gimbal
plugin (Gimbal Protocol v2) discovers the gimbal, takes control and moves it. Real time, bounded."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from shared.geometry.geodesy import enu_from_geodetic
from sitl.fake_autopilot import FakeAutopilot
from sitl.net import free_udp_port
from sitl.trajectory import simulate_truth
from sitl.world import generate_world

mavsdk = pytest.importorskip("mavsdk", reason="the mavsdk package is not installed")


def _wait(pred, timeout_s: float, what: str, period_s: float = 0.1):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(period_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def test_mavsdk_telemetry_and_gimbal_against_the_fake_autopilot():
    try:
        from mavsdk import ComponentType, Configuration, Mavsdk
        from mavsdk.plugins.gimbal import ControlMode, Gimbal, GimbalMode, SendMode
        from mavsdk.plugins.telemetry import Telemetry
    except (ImportError, OSError) as exc:  # e.g. libcmavsdk.so cannot load on this platform
        pytest.skip(f"mavsdk native library unavailable: {exc}")
    world = generate_world(0, "street")
    truth = simulate_truth(world, 60.0, 50.0, 0)
    port = free_udp_port()
    ap = FakeAutopilot(truth, world.origin, peers=[("127.0.0.1", port)])
    ap.start()
    drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        drone.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = drone.first_autopilot(60.0)  # time-outs on a loaded machine here, not measurements
        assert system is not None, "mavsdk did not discover the fake autopilot"
        tel = Telemetry(system)
        pos = _wait(lambda: (lambda p: p if math.isfinite(p.latitude_deg) else None)(tel.position()), 60.0,
                    "a Telemetry position")
        enu = enu_from_geodetic(pos.latitude_deg, pos.longitude_deg, pos.absolute_altitude_m, world.origin)
        # on the trajectory flown so far (how late a sample arrives is the machine's load, not the decoding's)
        d = np.linalg.norm(truth.uav_pos_enu[:truth.index(ap.t_s) + 1] - enu, axis=1)
        k = int(np.argmin(d))
        assert d[k] < 0.05, f"mavsdk position is {d[k]:.3f} m from the simulated trajectory"
        assert pos.relative_altitude_m == pytest.approx(truth.uav_pos_enu[k, 2], abs=1.5)

        gimbal = Gimbal(system)
        glist = _wait(lambda: gimbal.gimbal_list().gimbals, 60.0, "mavsdk's gimbal list")
        gid = glist[0].gimbal_id
        gimbal.take_control(gid, ControlMode.PRIMARY)
        assert ap.primary_control[0] == 245  # mavsdk's ground-station sysid
        gimbal.set_angles(gid, 0.0, -30.0, 20.0, GimbalMode.YAW_FOLLOW, SendMode.ONCE)
        _wait(lambda: abs(math.degrees(ap.gimbal.pitch_rad) + 30.0) < 0.2
              and abs(math.degrees(ap.gimbal.yaw_body_rad) - 20.0) < 0.2, 30.0, "the gimbal to reach -30 / 20 deg")
        att = _wait(lambda: (lambda a: a if abs(a.euler_angle_forward.pitch_deg + 30.0) < 0.5 else None)(
            gimbal.get_attitude(gid)), 30.0, "mavsdk to report the new gimbal attitude")
        assert att.euler_angle_forward.yaw_deg == pytest.approx(20.0, abs=0.5)
    finally:
        ap.close()
        destroy = getattr(drone, "destroy", None)
        if destroy:
            destroy()
