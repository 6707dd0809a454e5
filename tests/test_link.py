"""The MAVLink link over real UDP sockets on loopback: heartbeats, messages, corrupt bytes,
reboot detection, and the simulated clock."""

import socket
import time

import pytest

from shared.mavlink.link import MavLink, SimClock
from sitl.net import free_udp_port


def poll_until(link, predicate, timeout_s=3.0):
    got = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got += link.poll()
        if predicate(got):
            return got
        time.sleep(0.01)
    return got


@pytest.fixture
def pair():
    port = free_udp_port()
    clock = SimClock()
    server = MavLink(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1, clock=clock)
    client = MavLink(f"udpout:127.0.0.1:{port}", source_system=245, source_component=191, clock=clock)
    yield server, client, clock, port
    client.close()
    server.close()


def test_heartbeat_and_messages_cross_real_udp(pair):
    server, client, clock, _ = pair
    client.send_heartbeat()
    client.send("GIMBAL_MANAGER_SET_ATTITUDE", target_system=1, target_component=1, flags=12, gimbal_device_id=0,
                q=[float("nan")] * 4, angular_velocity_x=0.0, angular_velocity_y=-0.1, angular_velocity_z=0.2)
    got = poll_until(server, lambda g: len(g) >= 2)
    kinds = [m.get_type() for m in got]
    assert "HEARTBEAT" in kinds and "GIMBAL_MANAGER_SET_ATTITUDE" in kinds  # id 282: MAVLink 2 on the wire
    hb = next(m for m in got if m.get_type() == "HEARTBEAT")
    assert hb.type == 18 and hb.get_srcSystem() == 245 and hb.get_srcComponent() == 191
    clock.advance(1.5)
    assert server.heartbeat_age_s(245, 191) == pytest.approx(1.5)
    assert client.sent["HEARTBEAT"] == 1


def test_corrupt_bytes_are_counted_not_raised(pair):
    server, client, _, port = pair
    client.send_heartbeat()
    poll_until(server, lambda g: len(g) >= 1)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        good = client.mav.heartbeat_encode(18, 8, 0, 0, 4).pack(client.mav)
        flipped = bytearray(good)
        flipped[8] ^= 0xFF  # corrupt the payload: CRC fails
        for payload in (b"\xfd\x09garbage-garbage", bytes(flipped), good[:5]):
            raw.sendto(payload, ("127.0.0.1", port))
        before = server.received["HEARTBEAT"]
        for _ in range(5):  # the stream goes on (new sequence numbers, new CRCs): the parser resyncs
            client.send_heartbeat()
        got = poll_until(server, lambda g: server.received["HEARTBEAT"] > before)
    finally:
        raw.close()
    assert any(m.get_type() == "HEARTBEAT" for m in got)  # later good messages still arrive
    assert server.received["BAD_DATA"] >= 1


def test_reboot_detected_from_boot_time(pair):
    server, client, _, _ = pair
    for t_ms in (50_000, 50_100, 200):
        client.send("SYSTEM_TIME", time_unix_usec=0, time_boot_ms=t_ms)
    poll_until(server, lambda g: len(g) >= 3)
    assert server.peers[(245, 191)].reboots == 1
    assert any("rebooted" in e for e in server.events)


def test_sim_clock_and_bad_ids():
    c = SimClock(t0_unix_s=1000.0)
    c.advance(2.5)
    assert c.unix_s() == 1002.5 and c.monotonic_s() == 2.5
    with pytest.raises(ValueError):
        c.advance(-1)
    with pytest.raises(ValueError):
        MavLink("udpout:127.0.0.1:9", source_system=0)
