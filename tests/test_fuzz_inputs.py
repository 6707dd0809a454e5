"""Fuzzing the input boundary (hypothesis): random field values through real pymavlink encoding
into the decoders, and corrupted byte streams into the real UDP link.

Properties: a decoder either returns a sample whose numbers are finite and physically plausible,
or raises :class:`Rejected` with a kind; the link never raises on any byte sequence, and after
garbage it still delivers the next good message.
"""

from __future__ import annotations

import math
import os
import socket
import time

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from shared.mavlink.link import MavLink  # noqa: E402
from shared.mavlink.mavlink_decode import ALT_AMSL_RANGE_M, DECODERS, MAX_RATE_RAD_S, Rejected  # noqa: E402
from sitl.net import free_udp_port

INT_RANGES = {"int8_t": (-2**7, 2**7 - 1), "uint8_t": (0, 2**8 - 1), "int16_t": (-2**15, 2**15 - 1),
              "uint16_t": (0, 2**16 - 1), "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1),
              "int64_t": (-2**63, 2**63 - 1), "uint64_t": (0, 2**64 - 1)}
# Floats: mostly ordinary values, plus the ones that break math.
FLOATS = st.one_of(st.floats(-10, 10), st.floats(width=32, allow_nan=True, allow_infinity=True),
                   st.sampled_from([0.0, -0.0, float("nan"), float("inf"), -float("inf"), 1e30, -1e30]))


def _value(ftype: str, length: int):
    if ftype in ("float", "double"):
        one = FLOATS
    elif ftype == "char":
        return st.binary(max_size=max(length, 1))
    else:
        lo, hi = INT_RANGES[ftype]
        # plausible values (near zero, around degE7 of real places) and the extremes
        one = st.one_of(st.integers(lo, hi), st.sampled_from([lo, hi, 0, 1]),
                        st.integers(max(lo, -1_800_000_000), min(hi, 1_800_000_000)))
    return st.lists(one, min_size=length, max_size=length) if length else one


def _message(name: str):
    cls = mavlink.mavlink_map[getattr(mavlink, f"MAVLINK_MSG_ID_{name}")]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # array_lengths: wire order
    fields = {f: _value(t, lengths[f]) for f, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)}
    return st.fixed_dictionaries(fields).map(lambda kw: cls(**kw))


def _roundtrip(msg):
    """Through the wire: pack with pymavlink, parse back (what a process actually sees)."""
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rx = mavlink.MAVLink(None)
    out = rx.parse_buffer(msg.pack(tx))
    assert out and len(out) == 1
    return out[0]


def _numbers(sample):
    for v in vars(sample).values():
        if isinstance(v, tuple):
            yield from (float(x) for x in v)
        elif isinstance(v, (int, float)) and v is not None:
            yield float(v)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), name=st.sampled_from(sorted(DECODERS)))
def test_decoders_return_plausible_samples_or_reject(data, name):
    msg = _roundtrip(data.draw(_message(name)))
    try:
        sample = DECODERS[name](msg)
    except Rejected as exc:
        assert exc.kind.startswith(name) and exc.reason
        return
    assert all(math.isfinite(x) for x in _numbers(sample)), sample
    if hasattr(sample, "lat_deg"):
        assert -90 <= sample.lat_deg <= 90 and -180 <= sample.lon_deg <= 180
    if hasattr(sample, "alt_amsl_m"):
        assert ALT_AMSL_RANGE_M[0] <= sample.alt_amsl_m <= ALT_AMSL_RANGE_M[1]
    if name == "ATTITUDE":
        assert max(abs(r) for r in sample.rates_frd_rad_s) <= MAX_RATE_RAD_S
    if name == "GIMBAL_DEVICE_ATTITUDE_STATUS":
        assert abs(np.linalg.norm(sample.q_wxyz) - 1) < 1e-9


def test_absurd_values_named_in_the_issue_are_rejected():
    ft = mavlink.MAVLink_follow_target_message(1000, 1, 1_000_000_000, 1_187_900_000, 10.0, [0.0] * 3, [0.0] * 3,
                                               [1.0, 0.0, 0.0, 0.0], [0.0] * 3, [0.0] * 3, 0)
    try:
        DECODERS["FOLLOW_TARGET"](_roundtrip(ft))
        raise AssertionError("lat 1e9 degE7 accepted")
    except Rejected as exc:
        assert exc.kind == "FOLLOW_TARGET.range"
    g = mavlink.MAVLink_gimbal_device_attitude_status_message(1, 1, 1000, 12, [0.0] * 4, math.nan, math.nan,
                                                              math.nan, 0, 0.0, 0.0, 1)
    try:
        DECODERS["GIMBAL_DEVICE_ATTITUDE_STATUS"](_roundtrip(g))
        raise AssertionError("zero quaternion accepted")
    except Rejected as exc:
        assert exc.kind == "GIMBAL_DEVICE_ATTITUDE_STATUS.quaternion"
    for cm in (50, 4000):  # at min and at max: no reading
        d = mavlink.MAVLink_distance_sensor_message(1000, 50, 4000, cm, 0, 0, 25, 0)
        try:
            DECODERS["DISTANCE_SENSOR"](_roundtrip(d))
            raise AssertionError(f"{cm} cm accepted")
        except Rejected as exc:
            assert exc.kind == "DISTANCE_SENSOR.out_of_span"


def _good_stream(n: int) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out = b""
    for i in range(n):
        out += mavlink.MAVLink_attitude_message(i * 50, 0.1, -0.05, 1.0, 0.0, 0.0, 0.01).pack(mav)
        out += mavlink.MAVLink_heartbeat_message(2, 3, 81, 0, 4, 3).pack(mav)
    return out


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(["flip", "truncate", "garbage", "shuffle"]))
def test_corrupted_streams_never_break_the_link(seed, mode):
    rng = np.random.default_rng(seed)
    data = bytearray(_good_stream(20))
    if mode == "flip":
        for i in rng.integers(0, len(data), size=rng.integers(1, 40)):
            data[i] ^= 1 << int(rng.integers(0, 8))
    elif mode == "truncate":
        data = data[: int(rng.integers(0, len(data)))]
    elif mode == "garbage":
        at = int(rng.integers(0, len(data)))
        data[at:at] = rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
    else:
        chunks = [data[i:i + 17] for i in range(0, len(data), 17)]
        rng.shuffle(chunks)
        data = bytearray(b"".join(chunks))
    port = free_udp_port()
    rx = MavLink(f"udpin:127.0.0.1:{port}", 2, 191)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for i in range(0, len(data), 300):  # datagrams of up to 300 bytes
            s.sendto(bytes(data[i:i + 300]), ("127.0.0.1", port))
        # A corrupted length byte can make the parser wait for up to 280 bytes and swallow what
        # arrives meanwhile; once that much has arrived, good messages must come through again.
        for _ in range(25):
            s.sendto(_marker(), ("127.0.0.1", port))
        got, t_end = [], time.monotonic() + 20.0  # a time-out on a loaded machine, not a measurement
        while time.monotonic() < t_end and not any(m.get_type() == "STATUSTEXT" for m in got):
            got += rx.poll()
            time.sleep(0.005)
        assert any(m.get_type() == "STATUSTEXT" for m in got), "the good message after the garbage was lost"
        for m in got:
            if m.get_type() == "ATTITUDE":
                try:
                    DECODERS["ATTITUDE"](m)
                except Rejected:
                    pass
    finally:
        s.close()
        rx.close()


def _marker() -> bytes:
    return mavlink.MAVLink_statustext_message(6, b"after the garbage", 0, 0).pack(
        mavlink.MAVLink(None, srcSystem=1, srcComponent=1))
