"""The fake ArduPilot + gimbal manager over real UDP, on a simulated clock: commands move the gimbal
and the rendered UAV frame (closed loop), ACKs and errors as ArduPilot, inputs recorded."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from shared.geometry.camera import yaw_pitch_from_ned  # noqa: E402
from shared.geometry.geodesy import geodetic_from_enu, ned_from_enu  # noqa: E402
from shared.geometry.rotations import euler_from_quat, quat_from_euler  # noqa: E402
from sitl.assets import VEHICLE_ID0, WorldAssets  # noqa: E402
from sitl.fake_autopilot import INVALID_ANGLE_TEXT, FakeAutopilot  # noqa: E402
from sitl.render import uav_intrinsics  # noqa: E402
from sitl.trajectory import simulate_truth  # noqa: E402
from sitl.world import generate_world  # noqa: E402

ACCEPTED, FAILED, UNSUPPORTED = 0, 4, 3
NAN = float("nan")


@pytest.fixture(scope="module")
def sim():
    world = generate_world(8, "street")
    truth = simulate_truth(world, 40.0, 50.0, 8)
    return world, truth, WorldAssets(world)


@pytest.fixture
def link(sim):
    world, truth, assets = sim
    ap = FakeAutopilot(truth, world.origin, assets=assets, uav_intrinsics=uav_intrinsics(320, 180),
                       gps_denied_windows_s=[(5.0, 8.0)])
    client = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ap.port}", source_system=245, source_component=191)
    client.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                              0, 0, 0)
    yield ap, client
    ap.close()
    client.close()


def run(ap, client, duration_s: float, dt: float = 0.01) -> list:
    """Advance the fake autopilot's simulated clock, collecting what the client receives."""
    got = []
    t_end = ap.t_s + duration_s
    while ap.t_s < t_end - 1e-9:
        ap.step(min(ap.t_s + dt, t_end))
        while True:
            m = client.recv_match(blocking=False)
            if m is None:
                break
            got.append(m)
    return got


def of(msgs, mtype):
    return [m for m in msgs if m.get_type() == mtype]


def command(client, cmd, *params, target_component=1):
    p = list(params) + [0.0] * (7 - len(params))
    client.mav.command_long_send(1, target_component, cmd, 0, *p)


def ack_of(msgs, cmd):
    acks = [m for m in of(msgs, "COMMAND_ACK") if m.command == cmd]
    assert acks, f"no COMMAND_ACK for {cmd}"
    return acks[-1]


def vehicle_pixels(ap):
    res = ap.render_uav_frame()
    ys, xs = np.nonzero((res.ids >= VEHICLE_ID0) & (res.ids < VEHICLE_ID0 + 5))
    return res, xs, ys


def aim_at_vehicle(ap):
    k = ap.index(ap.t_s)
    tgt = ap.truth.ground_pos_enu[k] + np.array([0.0, 0.0, 1.5])
    return yaw_pitch_from_ned(ned_from_enu(tgt - ap.truth.uav_pos_enu[k]))


def test_discovery_streams_and_telemetry_match_truth(link, sim):
    ap, client = link
    world, truth, _ = sim
    command(client, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 280)
    msgs = run(ap, client, 1.0)
    assert ack_of(msgs, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE).result == ACCEPTED
    info = of(msgs, "GIMBAL_MANAGER_INFORMATION")
    assert info and info[0].gimbal_device_id == 1 and info[0].pitch_min == pytest.approx(-math.pi / 2)
    for t in ("HEARTBEAT", "SYSTEM_TIME", "ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "GPS_RAW_INT",
              "SCALED_IMU", "HIGHRES_IMU", "DISTANCE_SENSOR", "GIMBAL_DEVICE_ATTITUDE_STATUS", "GIMBAL_MANAGER_STATUS"):
        assert of(msgs, t), t
    hb = of(msgs, "HEARTBEAT")[0]
    assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.get_srcComponent() == 1
    gda = of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS")[-1]
    assert gda.flags == 44 and math.isnan(gda.angular_velocity_z)
    gp = of(msgs, "GLOBAL_POSITION_INT")[-1]
    k = truth.index(gp.time_boot_ms / 1000.0 - 60.0)
    lat, lon, alt = geodetic_from_enu(truth.uav_pos_enu[k], world.origin)
    assert abs(gp.lat - lat * 1e7) <= 0.51 and abs(gp.lon - lon * 1e7) <= 0.51 and abs(gp.alt - alt * 1000) <= 0.6
    ds = of(msgs, "DISTANCE_SENSOR")[-1]
    assert ds.current_distance == pytest.approx(truth.uav_pos_enu[k, 2] * 100, abs=2)
    # the receiver is GPS2 (GPS1 takes GPS_INPUT): 3-D fix, then fix_type 0 in the GPS-denied window
    assert {m.fix_type for m in of(msgs, "GPS2_RAW")} == {3}
    assert {m.fix_type for m in of(msgs, "GPS_RAW_INT")} == {1}  # no GPS_INPUT yet: NO_FIX, as ArduPilot 4.7
    msgs = run(ap, client, 5.5)
    fixes = {m.fix_type for m in of(msgs, "GPS2_RAW") if 5.0 <= m.time_usec * 1e-6 - 60.0 < 8.0}
    assert fixes == {0}


def test_gimbal_commands_move_the_gimbal_and_the_rendered_frame(link):
    ap, client = link
    run(ap, client, 0.2)
    command(client, mavutil.mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, 245, 191, -1, -1, 0, 0, 1)
    msgs = run(ap, client, 0.5)
    assert ack_of(msgs, mavutil.mavlink.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE).result == ACCEPTED
    st = of(msgs, "GIMBAL_MANAGER_STATUS")[-1]
    assert (st.primary_control_sysid, st.primary_control_compid) == (245, 191)

    # 1) look away (near the horizon, yaw 150 deg from the vehicle, degrees, earth frame): the ground
    #    vehicle is not in view
    yaw, pitch = aim_at_vehicle(ap)
    command(client, mavutil.mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -10.0,
            math.degrees(yaw) + 150 - 360, NAN, NAN, 16, 0, 1)
    msgs = run(ap, client, 2.0)
    assert ack_of(msgs, mavutil.mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW).result == ACCEPTED
    _, xs, _ = vehicle_pixels(ap)
    assert xs.size == 0
    assert of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS")[-1].flags == 60

    # 2) GIMBAL_MANAGER_SET_ATTITUDE (radians, earth frame, flags 28) at the vehicle: it is centred
    yaw, pitch = aim_at_vehicle(ap)
    client.mav.gimbal_manager_set_attitude_send(1, 1, 28, 1, [float(v) for v in quat_from_euler(0.0, pitch, yaw)],
                                                NAN, NAN, NAN)
    msgs = run(ap, client, 2.0)
    res, xs, ys = vehicle_pixels(ap)
    assert xs.size > 50
    assert abs(xs.mean() - 160) < 20 and abs(ys.mean() - 90) < 20
    gda = of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS")[-1]
    _, p_rep, yaw_body = euler_from_quat(gda.q)
    k = ap.index(ap.t_s)
    assert p_rep == pytest.approx(pitch, abs=math.radians(1.0))
    assert math.remainder(yaw_body + ap.truth.uav_yaw_rad[k] - yaw, 2 * math.pi) == pytest.approx(0, abs=0.03)

    # 3) GIMBAL_MANAGER_SET_PITCHYAW rates (rad/s): tilting up moves the vehicle down the frame,
    #    and the rate target times out after 3 s (ArduPilot's sources)
    y_before = ys.mean()
    client.mav.gimbal_manager_set_pitchyaw_send(1, 1, 16, 1, NAN, NAN, math.radians(8.0), 0.0)
    run(ap, client, 0.5)
    _, _, ys2 = vehicle_pixels(ap)
    assert ys2.size > 0 and ys2.mean() > y_before + 8
    p0 = ap.gimbal.pitch_rad
    run(ap, client, 4.0)
    assert math.degrees(ap.gimbal.pitch_rad - p0) == pytest.approx(8.0 * 2.5, abs=1.5)

    # 4) SET_PITCHYAW angles (rad, vehicle frame)
    client.mav.gimbal_manager_set_pitchyaw_send(1, 1, 0, 1, -0.5, 0.25, NAN, NAN)
    run(ap, client, 1.5)
    assert ap.gimbal.pitch_rad == pytest.approx(-0.5, abs=1e-3)
    assert ap.gimbal.yaw_body_rad == pytest.approx(0.25, abs=1e-3)


def test_mount_control_message_interval_and_recorded_inputs(link):
    ap, client = link
    run(ap, client, 0.2)
    # centidegrees by mistake: FAILED + the ArduPilot status text
    command(client, mavutil.mavlink.MAV_CMD_DO_MOUNT_CONTROL, -4500, 0, 0, 0, 0, 0, 2)
    msgs = run(ap, client, 0.3)
    assert ack_of(msgs, mavutil.mavlink.MAV_CMD_DO_MOUNT_CONTROL).result == FAILED
    assert any(m.text == INVALID_ANGLE_TEXT for m in of(msgs, "STATUSTEXT"))
    command(client, mavutil.mavlink.MAV_CMD_DO_MOUNT_CONTROL, -45, 0, 30, 0, 0, 0, 2)
    msgs = run(ap, client, 1.5)
    assert ack_of(msgs, mavutil.mavlink.MAV_CMD_DO_MOUNT_CONTROL).result == ACCEPTED
    assert math.degrees(ap.gimbal.pitch_rad) == pytest.approx(-45, abs=0.1)
    assert math.degrees(ap.gimbal.yaw_body_rad) == pytest.approx(30, abs=0.1)
    # ATTITUDE at 100 Hz
    command(client, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 10000)
    run(ap, client, 0.1)
    msgs = run(ap, client, 1.0)
    assert len(of(msgs, "ATTITUDE")) == pytest.approx(100, abs=3)
    command(client, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1)
    run(ap, client, 0.1)
    assert not of(run(ap, client, 1.0), "ATTITUDE")
    # unknown command
    command(client, mavutil.mavlink.MAV_CMD_DO_SET_SERVO, 1, 1500)
    assert ack_of(run(ap, client, 0.2), mavutil.mavlink.MAV_CMD_DO_SET_SERVO).result == UNSUPPORTED
    # position inputs are recorded
    client.mav.gps_input_send(123, 0, 8 | 16 | 32, 0, 0, 3, 320600000, 1187960000, 10.0, 1.0, 1.0, 0, 0, 0, 0.5, 1.0,
                              1.0, 10)
    client.mav.vision_position_estimate_send(456, 1.0, 2.0, -3.0, 0.0, 0.0, 0.1)
    client.mav.odometry_send(789, 20, 12, 1.0, 2.0, 3.0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [NAN] * 21, [NAN] * 21)
    run(ap, client, 0.1)
    assert [m["time_usec"] for m in ap.received["GPS_INPUT"]] == [123]
    assert ap.received["GPS_INPUT"][0]["lat"] == 320600000
    assert ap.received["VISION_POSITION_ESTIMATE"][0]["y"] == pytest.approx(2.0)
    assert ap.received["ODOMETRY"][0]["frame_id"] == 20
    assert ap.received["GPS_INPUT"][0]["src"] == (245, 191)


def test_keep_turning_mode_matches_the_measured_sitl(sim):
    world, truth, _ = sim
    ap = FakeAutopilot(truth, world.origin, gimbal_rate_timeout_s=None)
    client = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ap.port}", source_system=245, source_component=191)
    try:
        command(client, mavutil.mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, NAN, NAN, 0.0, 10.0, 0, 0, 1)
        run(ap, client, 0.5)
        y0 = ap.gimbal.yaw_body_rad
        run(ap, client, 5.0)
        assert math.degrees(math.remainder(ap.gimbal.yaw_body_rad - y0, 2 * math.pi)) == pytest.approx(50, abs=1.5)
    finally:
        ap.close()
        client.close()


def test_gimbal_device_on_its_own_component(sim):
    world, truth, _ = sim
    ap = FakeAutopilot(truth, world.origin, gimbal_device_compid=154)
    client = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ap.port}", source_system=245, source_component=191)
    try:
        command(client, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 280)
        msgs = run(ap, client, 1.5)
        hb = [m for m in of(msgs, "HEARTBEAT") if m.get_srcComponent() == 154]
        assert hb and hb[0].type == mavutil.mavlink.MAV_TYPE_GIMBAL
        assert {m.get_srcComponent() for m in of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS")} == {154}
        assert {m.gimbal_device_id for m in of(msgs, "GIMBAL_DEVICE_ATTITUDE_STATUS")} == {0}
        assert of(msgs, "GIMBAL_MANAGER_INFORMATION")[0].gimbal_device_id == 154
        assert of(msgs, "GIMBAL_MANAGER_INFORMATION")[0].get_srcComponent() == 1
    finally:
        ap.close()
        client.close()


def _gps_input(client, lat_degE7: int, lon_degE7: int, gps_id: int = 0) -> None:
    client.mav.gps_input_send(0, gps_id, 0, 0, 0, 3, lat_degE7, lon_degE7, 612.5, 0.7, 1.1, 1.0, 2.0, 0.0, 0.3,
                              0.9, 1.5, 10, 0)


def test_gps_input_is_echoed_in_gps_raw_int_as_ardupilot_does(link):
    """ArduPilot 4.7 SITL with GPS1_TYPE = 14 reports exactly what GPS_INPUT said in GPS_RAW_INT
    (../shared/docs/MAVLINK.md); a GPS_INPUT for another instance is dropped; 4 s without one:
    NO_FIX (fix_type 1, lat 0: the rules probe, sitl/firmware_rules.py). The receiver stays in GPS2_RAW."""
    ap, client = link
    run(ap, client, 0.3)
    _gps_input(client, -353632620, 1491652370)
    msgs = run(ap, client, 0.5)
    echo = of(msgs, "GPS_RAW_INT")[-1]
    assert (echo.fix_type, echo.lat, echo.lon, echo.alt, echo.satellites_visible) == (3, -353632620, 1491652370,
                                                                                      612500, 10)
    assert (echo.eph, echo.epv, echo.h_acc, echo.v_acc, echo.vel_acc) == (70, 110, 900, 1500, 300)
    assert echo.vel == 224 and echo.cog == pytest.approx(6343, abs=1)
    assert of(msgs, "GPS2_RAW")[-1].lat != echo.lat  # the receiver is not the echo
    _gps_input(client, -353000000, 1490000000, gps_id=1)  # no type-14 GPS2: dropped
    msgs = run(ap, client, 0.5)
    assert of(msgs, "GPS_RAW_INT")[-1].lat == -353632620 and ap.gps_input_dropped == 1
    msgs = run(ap, client, 4.0)
    assert (of(msgs, "GPS_RAW_INT")[-1].fix_type, of(msgs, "GPS_RAW_INT")[-1].lat) == (1, 0)


def test_gps_wiring_without_a_mavlink_gps(sim):
    world, truth, _ = sim
    ap = FakeAutopilot(truth, world.origin, gps1="receiver", gps2="none")
    client = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ap.port}", source_system=245, source_component=191)
    try:
        client.mav.heartbeat_send(6, 8, 0, 0, 0)
        _gps_input(client, -353632620, 1491652370)
        msgs = run(ap, client, 1.0)
        assert {m.fix_type for m in of(msgs, "GPS_RAW_INT")} == {3} and not of(msgs, "GPS2_RAW")
        assert all(m.lat != -353632620 for m in of(msgs, "GPS_RAW_INT"))
    finally:
        ap.close()
        client.close()
    with pytest.raises(ValueError, match="exactly one simulated receiver"):
        FakeAutopilot(truth, world.origin, gps1="receiver", gps2="receiver")
