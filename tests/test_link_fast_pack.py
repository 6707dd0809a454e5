"""The link's own packing of unsigned MAVLink 2 frames (``shared.mavlink.link.fast_packer``, issue
#25) is pymavlink's ``_pack`` byte for byte: every message of the dialect with random fields
(zeros at the end to trim, all-zero payloads, NaN / signed zeros, strings of every length, every
sequence number and identity), the same ``_payload``, ``_header``, ``_msgbuf`` and ``_crc`` left
on the message; through a ``MavLink`` the same datagrams as pymavlink's own send; a signed link
keeps pymavlink's packing."""

from __future__ import annotations

import os
import random
import socket
import struct
from functools import partial

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from shared.mavlink.link import MavLink, SimClock, fast_packer  # noqa: E402

INT_RANGES = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
              "int32_t": (-2 ** 31, 2 ** 31 - 1), "uint32_t": (0, 2 ** 32 - 1), "int64_t": (-2 ** 63, 2 ** 63 - 1),
              "uint64_t": (0, 2 ** 64 - 1), "uint8_t_mavlink_version": (0, 255)}
FLOATS = [0.0, -0.0, 1.0, -1.5, float("nan"), float("inf"), -float("inf"), 1e-40, 3.4e38, 123.456]


def _value(rng: random.Random, ftype: str, length: int, zero: bool):
    if ftype == "char":
        n = 0 if zero else rng.randrange(0, max(length, 1) + 1)
        return bytes(rng.randrange(1, 256) for _ in range(n))

    def one():
        if zero:
            return 0.0 if ftype in ("float", "double") else 0
        if ftype in ("float", "double"):
            v = rng.choice(FLOATS) if rng.random() < 0.3 else rng.uniform(-1e6, 1e6)
            return struct.unpack("<f", struct.pack("<f", v))[0] if ftype == "float" and abs(v) < 3e38 else v
        lo, hi = INT_RANGES[ftype]
        return rng.choice((lo, hi, 0, 1)) if rng.random() < 0.2 else rng.randint(lo, hi)

    return [one() for _ in range(length)] if length else one()


def _message(cls, rng: random.Random, zeros: float):
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    types = zip(cls.fieldnames, cls.fieldtypes, strict=True)
    args = [_value(rng, t, lengths[n], rng.random() < zeros) for n, t in types]
    return cls(*args), args


def _state(msg) -> tuple:
    return bytes(msg._payload), vars(msg._header), bytes(msg._msgbuf), msg._crc


def test_every_message_packs_to_pymavlinks_bytes():
    fast = fast_packer(mavlink)
    assert fast is not None
    rng = random.Random(25)
    n = 0
    for cls in mavlink.mavlink_map.values():
        for trial in range(12):
            zeros = (0.0, 0.5, 1.0, 0.9)[trial % 4]  # all-zero payloads and zeros at the end to trim
            mine, args = _message(cls, rng, zeros)
            theirs = cls(*args)
            src, comp, seq = rng.randrange(1, 256), rng.randrange(256), rng.randrange(256)
            mav_a, mav_b = mavlink.MAVLink(None, src, comp), mavlink.MAVLink(None, src, comp)
            mav_a.seq = mav_b.seq = seq
            expected = theirs.pack(mav_a)
            mine._pack = partial(fast, mine)
            got = mine.pack(mav_b)
            assert type(got) is type(expected) and got == expected, (cls.msgname, args)
            assert _state(mine) == _state(theirs), cls.msgname
            n += 1
    assert n == 12 * len(mavlink.mavlink_map)


def test_mavlink1_and_signed_frames_are_pymavlinks_own():
    fast = fast_packer(mavlink)
    msg = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)
    mav = mavlink.MAVLink(None, 245, 191)
    assert fast(msg, mav, msg.crc_extra, b"\x00" * 9, force_mavlink1=True) == \
        mavlink.MAVLink_message._pack(mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), mav, msg.crc_extra,
                                      b"\x00" * 9, force_mavlink1=True)
    signed_a, signed_b = mavlink.MAVLink(None, 245, 191), mavlink.MAVLink(None, 245, 191)
    for m in (signed_a, signed_b):
        m.signing.secret_key, m.signing.sign_outgoing, m.signing.timestamp = bytes(range(32)), True, 1000
    a = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)
    b = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)
    b._pack = partial(fast, b)
    assert b.pack(signed_b) == a.pack(signed_a) and b.get_msgbuf()[2] & 1


def _datagrams(link_factory, sends) -> list[bytes]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(1.0)
    link = link_factory(rx.getsockname()[1])
    try:
        got = []
        for name, fields in sends:
            link.send(name, **fields)
            got.append(rx.recv(65535))
        return got
    finally:
        link.close()
        rx.close()


def test_a_link_sends_the_datagrams_pymavlink_sends():
    """The companion's own sends (setpoints, health, FOV status, heartbeats, commands) through a
    MavLink with and without its fast packing; and a signed link, which does not use it."""
    nan = float("nan")
    sends = [("HEARTBEAT", dict(type=18, autopilot=8, base_mode=0, custom_mode=0, system_status=4)),
             ("GIMBAL_MANAGER_SET_ATTITUDE", dict(target_system=1, target_component=1, flags=12, gimbal_device_id=0,
                                                  q=[nan] * 4, angular_velocity_x=nan, angular_velocity_y=0.1,
                                                  angular_velocity_z=-0.0)),
             ("NAMED_VALUE_FLOAT", dict(time_boot_ms=1234, name=b"sf_src", value=0.0)),
             ("CAMERA_FOV_STATUS", dict(time_boot_ms=5, lat_camera=-353632621, lon_camera=1491652374, alt_camera=0,
                                        lat_image=0, lon_image=0, alt_image=0, q=[1.0, 0.0, 0.0, 0.0], hfov=70.0,
                                        vfov=0.0)),
             ("COMMAND_LONG", dict(target_system=1, target_component=1, command=511, confirmation=0, param1=33,
                                   param2=200000, param3=0, param4=0, param5=0, param6=0, param7=0)),
             ("STATUSTEXT", dict(severity=6, text=b"scenefix: ok"))] * 140  # the sequence number wraps

    def plain(port):
        link = MavLink(f"udpout:127.0.0.1:{port}", 245, 191, SimClock())
        link._fast_pack = None
        return link

    def fast(port):
        link = MavLink(f"udpout:127.0.0.1:{port}", 245, 191, SimClock())
        assert link._fast_pack is not None
        return link

    assert _datagrams(fast, sends) == _datagrams(plain, sends)
    key = bytes(range(32))
    signed = [_datagrams(lambda p: MavLink(f"udpout:127.0.0.1:{p}", 245, 191, SimClock(), signing_key=key), sends[:12])
              for _ in range(2)]
    assert signed[0] == signed[1] and all(d[2] & 1 for d in signed[0])
