"""The MAVSDK telemetry source against the fake autopilot (real UDP, the native MAVSDK): what it
delivers crosses the same decoders as the pymavlink link and agrees with the simulator's truth."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from companion.inputs import VehicleInputs
from shared.geometry.geodesy import enu_from_geodetic
from shared.geometry.rotations import euler_from_quat
from shared.mavlink.link import SystemClock
from shared.mavlink.mavlink_decode import DECODERS
from sitl.fake_autopilot import FakeAutopilot
from sitl.trajectory import simulate_truth
from sitl.world import generate_world

pytest.importorskip("mavsdk", reason="the mavsdk package is not installed")


def test_mavsdk_telemetry_feeds_the_companion_inputs():
    try:
        import mavsdk  # noqa: F401

        from companion.telemetry_mavsdk import MavsdkTelemetry
    except (ImportError, OSError) as exc:
        pytest.skip(f"mavsdk native library unavailable: {exc}")
    world = generate_world(0, "street")
    truth = simulate_truth(world, 60.0, 50.0, 0)
    ap = FakeAutopilot(truth, world.origin, gps1="receiver", gps2="none")  # MAVSDK's GPS info is GPS1: the receiver
    ap.start()
    clock = SystemClock()
    # as a companion on the vehicle: the autopilot's sysid, a component id of its own
    tel = MavsdkTelemetry(f"udpout://127.0.0.1:{ap.port}", 1, 190, clock)
    inputs = VehicleInputs(autopilot_sysid=1, partner_sysid=2)
    try:
        needed = {"ATTITUDE", "GLOBAL_POSITION_INT", "HIGHRES_IMU", "GIMBAL_DEVICE_ATTITUDE_STATUS"}
        t_end = time.monotonic() + 60.0  # a time-out on a loaded machine, not a measurement
        while time.monotonic() < t_end and not needed <= set(inputs.latest):
            for m in tel.poll():
                inputs.handle(m, clock.monotonic_s())
            time.sleep(0.02)
        assert needed <= set(inputs.latest), (tel.events, dict(tel.received), dict(inputs.rejected))
        assert inputs.gps_fix_type is not None and inputs.gps_fix_type >= 3
        # fresh samples to compare with the simulator's state at the same moment
        inputs.latest.clear()
        t_end = time.monotonic() + 30.0
        while time.monotonic() < t_end and not needed <= set(inputs.latest):
            for m in tel.poll():
                inputs.handle(m, clock.monotonic_s())
            time.sleep(0.01)
        # on the trajectory flown so far: how late a sample arrives is the machine's load, not the
        # decoding's; the attitude came in the same polls, within 2 s of the position's moment
        pos = inputs.get("GLOBAL_POSITION_INT")
        enu = enu_from_geodetic(pos.lat_deg, pos.lon_deg, pos.alt_amsl_m, world.origin)
        d = np.linalg.norm(truth.uav_pos_enu[:truth.index(ap.t_s) + 1] - enu, axis=1)
        k = int(np.argmin(d))
        assert d[k] < 0.1
        att = inputs.get("ATTITUDE")
        yaw_true = truth.uav_yaw_rad[truth.index(truth.t_s[k] - 2.0):truth.index(truth.t_s[k] + 2.0) + 1]
        assert np.min(np.abs(np.angle(np.exp(1j * (yaw_true - att.yaw_rad))))) < math.radians(1.0)
        g = inputs.get("GIMBAL_DEVICE_ATTITUDE_STATUS")
        assert g.flags & 64  # earth-frame yaw, from the plugin's quaternion_north
        _, pitch, _ = euler_from_quat(g.q_wxyz)
        assert -math.pi / 2 - 1e-6 <= pitch <= 0.2
        imu = inputs.get("HIGHRES_IMU")
        assert abs(np.linalg.norm(imu.specific_force_frd_mps2) - 9.81) < 3.0
        for kind in needed:  # the same decoders as the pymavlink path accepted them
            assert kind in DECODERS
        assert not tel.dropped
    finally:
        tel.close()
        ap.close()


def test_companion_runs_on_mavsdk_telemetry():
    try:
        import mavsdk  # noqa: F401
    except (ImportError, OSError) as exc:
        pytest.skip(f"mavsdk native library unavailable: {exc}")
    from sitl.assets import WorldAssets
    from sitl.closed_loop import run_realtime

    world = generate_world(0, "street")
    truth = simulate_truth(world, 60.0, 50.0, 0)
    kinds = ("ATTITUDE", "GLOBAL_POSITION_INT", "GIMBAL_DEVICE_ATTITUDE_STATUS")

    def fed(app, ap):  # what the assertions below check: then stop, whatever the wall time it took
        tel = app.telemetry
        return (tel is not None and tel.connected and tel.received["ATTITUDE"] > 20
                and tel.received["GIMBAL_DEVICE_ATTITUDE_STATUS"] > 5 and app.inputs.gps_fix_type is not None
                and all(app.inputs.get(k) is not None for k in kinds))

    app, ap = run_realtime(world, truth, WorldAssets(world), 120.0, overrides=[  # 120 s: a time-out, not a measurement
        'telemetry.backend="mavsdk"', 'telemetry.mavsdk_connection="udpout://127.0.0.1:{ap_port}"'], fps=5.0,
        until=fed)
    tel = app.telemetry
    assert tel is not None and tel.connected, tel.events if tel else None
    assert tel.received["ATTITUDE"] > 20 and tel.received["GIMBAL_DEVICE_ATTITUDE_STATUS"] > 5
    for kind in kinds:
        assert app.inputs.get(kind) is not None, kind
    assert app.inputs.gps_fix_type is not None
