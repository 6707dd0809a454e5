"""The gimbal client's negotiation, driven by the real ArduPilot 4.7 SITL answers from the recorded
flight, and by refusals / silence."""

import math
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.gimbal_client import GimbalClient, GimbalMode
from shared.mavlink.link import SimClock

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mavlink"
GIMBAL_TLOG = DATA / "ardupilot_sitl_copter_gimbal_flight.tlog"
AP = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)


def parse(msg):
    return mavlink2.MAVLink(None).parse_char(msg.pack(AP))


def make_client(clock):
    sent = []
    client = GimbalClient(lambda name, fields: sent.append((name, fields)), clock.monotonic_s, 245, 191)
    return client, sent


@pytest.mark.skipif(not GIMBAL_TLOG.exists(), reason=f"real recording not present: {GIMBAL_TLOG}")
def test_negotiation_with_the_recorded_autopilot_answers():
    from pymavlink import mavutil

    clock = SimClock()
    client, sent = make_client(clock)
    client.start()
    assert sent[0][1]["command"] == 512 and sent[0][1]["param1"] == 280.0
    log = mavutil.mavlink_connection(str(GIMBAL_TLOG), dialect="ardupilotmega")
    while (msg := log.recv_match(type=["GIMBAL_MANAGER_INFORMATION", "COMMAND_ACK", "GIMBAL_MANAGER_STATUS"])):
        if msg.get_srcSystem() != 1:
            continue
        client.handle(msg)
        if client.mode is GimbalMode.MANAGER:
            break
    assert client.mode is GimbalMode.MANAGER, client.events
    assert client.gimbal_device_id == 1
    assert client.limits.pitch_max_rad == pytest.approx(math.radians(20), abs=1e-6)  # from the manager's info
    assert sent[1][1]["command"] == 1001 and sent[1][1]["param1"] == 245.0 and sent[1][1]["param7"] == 1.0
    assert client.command_rates(0.2, -0.1)
    name, fields = sent[-1]
    assert name == "GIMBAL_MANAGER_SET_ATTITUDE" and fields["angular_velocity_z"] == pytest.approx(0.2)
    assert fields["gimbal_device_id"] == 1 and fields["flags"] == 28


def test_configure_denied_falls_back_to_mount_control():
    clock = SimClock()
    client, sent = make_client(clock)
    client.start()
    client.handle(parse(AP.gimbal_manager_information_encode(1000, 0, 1, -0.5, 0.5, -1.5, 0.3, -3.1, 3.1)))
    assert client.mode is GimbalMode.CONFIGURING
    client.handle(parse(AP.command_ack_encode(1001, 2, 0, 0, 245, 191)))
    assert client.mode is GimbalMode.MOUNT_FALLBACK and "DENIED" in client.events[-1]
    for _ in range(10):
        clock.advance(0.1)
        assert client.command_rates(0.0, -0.2)
    name, fields = sent[-1]
    assert name == "COMMAND_LONG" and fields["command"] == 205 and fields["param7"] == 2
    assert fields["param1"] == pytest.approx(-45.0 - math.degrees(0.2 * 0.9), abs=0.5)  # degrees, integrated


def test_silence_falls_back_after_retries():
    clock = SimClock()
    client, sent = make_client(clock)
    client.start()
    for _ in range(10):
        clock.advance(1.0)
        client.tick()
    assert client.mode is GimbalMode.MOUNT_FALLBACK
    assert sum(1 for _, f in sent if f.get("command") == 512) == 3
    assert "no GIMBAL_MANAGER_INFORMATION after 3 tries" in client.events[-1]


def test_messages_from_other_systems_are_ignored():
    clock = SimClock()
    client, _ = make_client(clock)
    client.start()
    other = mavlink2.MAVLink(None, srcSystem=42, srcComponent=1)
    msg = mavlink2.MAVLink(None).parse_char(
        other.gimbal_manager_information_encode(1000, 0, 1, -0.5, 0.5, -1.5, 0.3, -3.1, 3.1).pack(other))
    client.handle(msg)
    assert client.mode is GimbalMode.DISCOVERING


def test_stop_sends_a_zero_rate_then_releases_primary_control():
    clock = SimClock()
    client, sent = make_client(clock)
    client.start()
    client.handle(parse(AP.gimbal_manager_information_encode(1000, 0, 1, -0.5, 0.5, -1.5, 0.3, -3.1, 3.1)))
    client.handle(parse(AP.command_ack_encode(1001, 0, 0, 0, 245, 191)))
    assert client.mode is GimbalMode.MANAGER
    n = len(sent)
    client.stop()
    (rate_name, rate), (cmd_name, release) = sent[n:]
    assert rate_name == "GIMBAL_MANAGER_SET_ATTITUDE" and rate["angular_velocity_y"] == rate["angular_velocity_z"] == 0
    assert cmd_name == "COMMAND_LONG" and release["command"] == 1001
    assert (release["param1"], release["param2"], release["param7"]) == (-3.0, -3.0, 1.0)
    assert client.mode is GimbalMode.DISCOVERING
    client.stop()  # twice: nothing more
    assert len(sent) == n + 2


def test_stop_before_the_configure_ack_still_releases_primary_control():
    """SIGTERM right after DO_GIMBAL_MANAGER_CONFIGURE went out: the autopilot may already have
    given the companion primary control (its ACK unread), so stop releases it and says so."""
    clock = SimClock()
    client, sent = make_client(clock)
    client.start()
    client.handle(parse(AP.gimbal_manager_information_encode(1000, 0, 1, -0.5, 0.5, -1.5, 0.3, -3.1, 3.1)))
    assert client.mode is GimbalMode.CONFIGURING and sent[-1][1]["param1"] == 245.0
    n = len(sent)
    client.stop()
    ((cmd_name, release),) = sent[n:]  # no rate setpoint: none was ever sent
    assert cmd_name == "COMMAND_LONG" and release["command"] == 1001
    assert (release["param1"], release["param2"], release["param7"]) == (-3.0, -3.0, 1.0)
    assert client.mode is GimbalMode.DISCOVERING
    assert "gimbal control released" in client.events[-1] and "ACK not read yet" in client.events[-1]
    client.stop()
    assert len(sent) == n + 1


def test_stop_after_the_configure_ack_never_came_releases_primary_control():
    clock = SimClock()
    client, sent = make_client(clock)
    client.start()
    client.handle(parse(AP.gimbal_manager_information_encode(1000, 0, 1, -0.5, 0.5, -1.5, 0.3, -3.1, 3.1)))
    for _ in range(10):
        clock.advance(1.0)
        client.tick()
    assert client.mode is GimbalMode.MOUNT_FALLBACK and "no ACK to CONFIGURE" in client.events[-1]
    n = len(sent)
    client.stop()
    ((cmd_name, release),) = sent[n:]
    assert cmd_name == "COMMAND_LONG" and (release["command"], release["param1"]) == (1001, -3.0)
    assert "gimbal control released" in client.events[-1]


@pytest.mark.parametrize("refused", [False, True])
def test_stop_with_nothing_taken_sends_nothing_and_says_so(refused):
    clock = SimClock()
    client, sent = make_client(clock)
    client.start()
    if refused:
        client.handle(parse(AP.gimbal_manager_information_encode(1000, 0, 1, -0.5, 0.5, -1.5, 0.3, -3.1, 3.1)))
        client.handle(parse(AP.command_ack_encode(1001, 2, 0, 0, 245, 191)))
    n = len(sent)
    client.stop()
    assert len(sent) == n
    assert "gimbal control never taken, nothing to release" in client.events[-1]
    client.stop()
    assert len(sent) == n and sum("nothing to release" in e for e in client.events) == 1


def test_a_refusal_of_another_request_on_the_link_does_not_end_the_discovery():
    """ArduCopter 4.7 SITL with its servo mount, REQUEST_MESSAGE(GIMBAL_MANAGER_INFORMATION) and
    REQUEST_MESSAGE(GIMBAL_DEVICE_INFORMATION) sent back to back on serial 1 (as the companion does
    with gimbal.model = "auto"): ACK(280) ACCEPTED at 2.5 ms, ACK(283) FAILED at 3.3 ms,
    GIMBAL_MANAGER_INFORMATION at 5.0 ms. The FAILED ACK names no message: taken as the answer to
    ours it sent the companion to DO_MOUNT_CONTROL on the real firmware (664 of them in the first
    SITL copter run). A refusal with no information in the answer time still falls back."""
    clock = SimClock()
    client, sent = make_client(clock)
    client.start()
    client.handle(parse(AP.command_ack_encode(512, 0, 0, 0, 245, 191)))  # ours: ACCEPTED
    clock.advance(0.0008)
    client.handle(parse(AP.command_ack_encode(512, 4, 0, 0, 245, 191)))  # the GIMBAL_DEVICE_INFORMATION one
    client.tick()
    assert client.mode is GimbalMode.DISCOVERING
    clock.advance(0.0017)
    client.handle(parse(AP.gimbal_manager_information_encode(1000, 0, 1, -1.57, 0.35, -3.14, 3.14, -3.14, 3.14)))
    assert client.mode is GimbalMode.CONFIGURING
    client.handle(parse(AP.command_ack_encode(1001, 0, 0, 0, 245, 191)))
    assert client.mode is GimbalMode.MANAGER, client.events
    # an autopilot with no gimbal manager: refused, nothing else: mount control after the answer time
    client, sent = make_client(clock)
    client.start()
    client.handle(parse(AP.command_ack_encode(512, 4, 0, 0, 245, 191)))
    clock.advance(1.0)
    client.tick()
    assert client.mode is GimbalMode.DISCOVERING
    clock.advance(0.6)
    client.tick()
    assert client.mode is GimbalMode.MOUNT_FALLBACK and "FAILED" in client.events[-1]
    assert sum(1 for _, f in sent if f.get("command") == 512) == 1  # no retry after a refusal
