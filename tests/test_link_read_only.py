"""Decode only what is read (issue #25): ``MavLink.read_only`` skips the ids its owner never reads
in their frame header, and every id it reads still arrives intact, CRC- and signature-checked by
pymavlink. Real pymavlink encoding, real UDP on loopback."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from shared.mavlink.link import MavLink, SimClock, boot_ms_offsets  # noqa: E402
from shared.mavlink.signing import signing_timestamp  # noqa: E402
from sitl.net import free_udp_port

KEY = bytes(range(1, 33))
SIM_LOG = Path(__file__).resolve().parent / "data" / "sim_uav_12s.tlog"
GIMBAL_LOG = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mavlink" / \
    "ardupilot_sitl_copter_gimbal_flight.tlog"


def _drain(link: MavLink, wait_s: float = 0.3) -> list:
    out, t_end = [], time.monotonic() + wait_s
    while time.monotonic() < t_end:
        got = link.poll()
        out += got
        if not got:
            time.sleep(0.01)
    return out


def _encoder(sysid: int = 1, compid: int = 1, key: bytes | None = None):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 3
        mav.signing.timestamp = signing_timestamp(time.time())
    return mav


def _attitude(mav, t_ms: int = 1000, roll: float = 0.1) -> bytes:
    return mavlink.MAVLink_attitude_message(t_ms, roll, -0.2, 1.5, 0.01, -0.02, 0.03).pack(mav)


def _servo(mav) -> bytes:
    return mavlink.MAVLink_servo_output_raw_message(123456, 0, *range(1100, 1116)).pack(mav)


def _fields(msg) -> dict:
    d = msg.to_dict()
    d.pop("mavpackettype")
    return d


@pytest.fixture
def rx():
    port = free_udp_port()
    link = MavLink(f"udpin:127.0.0.1:{port}", 245, 191, SimClock())
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield link, lambda *bufs: [raw.sendto(b, ("127.0.0.1", port)) for b in bufs]
    raw.close()
    link.close()


def test_skipped_id_is_skipped_and_a_read_one_arrives_intact(rx):
    link, send = rx
    link.read_only({"ATTITUDE"})
    mav = _encoder()
    att = _attitude(mav, 1234, 0.25)
    send(_servo(mav), att, _servo(mav), mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(mav))
    got = _drain(link)
    assert [m.get_type() for m in got] == ["ATTITUDE", "HEARTBEAT"]  # HEARTBEAT is always read
    reference = mavlink.MAVLink(None).decode(bytearray(att))  # pymavlink's own decode of the same bytes
    assert _fields(got[0]) == _fields(reference) and got[0].get_msgbuf() == att
    assert (got[0].get_srcSystem(), got[0].get_srcComponent(), got[0].get_seq()) == (1, 1, reference.get_seq())
    assert link.skipped_by_name() == {"SERVO_OUTPUT_RAW": 2}
    assert "SERVO_OUTPUT_RAW" not in link.received and link.received["ATTITUDE"] == 1


def test_crc_still_checked_for_read_ids_and_garbage_parsed_as_before():
    mav = _encoder()
    bad = bytearray(_attitude(mav))
    bad[12] ^= 0xFF  # payload byte: the CRC fails
    bad_servo = bytearray(_servo(mav))
    bad_servo[12] ^= 0xFF  # a skipped id is not checked: it is skipped either way
    garbage = b"\xfd\x09garbage-garbage"  # a header saying 21 bytes in 17: it eats into the next datagram
    two = _servo(mav) + _attitude(mav, 3000)  # two frames in one datagram: pymavlink's parser
    sequence = (bytes(bad), _attitude(mav, 1000), bytes(bad_servo), garbage, _attitude(mav, 2000), two,
                _attitude(mav, 4000))
    results = []
    for only in (None, {"ATTITUDE"}):
        port = free_udp_port()
        link = MavLink(f"udpin:127.0.0.1:{port}", 245, 191, SimClock())
        link.read_only(only)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            for b in sequence:
                raw.sendto(b, ("127.0.0.1", port))
        results.append(([m.time_boot_ms for m in _drain(link) if m.get_type() == "ATTITUDE"],
                        link.received["BAD_DATA"], link.skipped_by_name()))
        link.close()
    (all_att, all_bad, _), (att, bad_data, skipped) = results
    assert att == all_att and 1000 in att and 3000 in att and 4000 in att  # the same ones arrive
    assert bad_data >= 2 and all_bad >= bad_data  # the bad CRC and the garbage; the bad servo frame is skipped
    assert skipped.get("SERVO_OUTPUT_RAW", 0) >= 1


def test_split_frame_across_datagrams_still_arrives(rx):
    link, send = rx
    link.read_only({"ATTITUDE"})
    att = _attitude(_encoder(), 4321)
    send(att[:7], att[7:])
    got = _drain(link)
    assert [m.time_boot_ms for m in got] == [4321]


def test_signed_link_checks_what_it_reads_and_skips_the_rest():
    port = free_udp_port()
    rx = MavLink(f"udpin:127.0.0.1:{port}", 1, 191, signing_key=KEY)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.read_only({"STATUSTEXT"})
        dst = ("127.0.0.1", port)
        good, stranger = _encoder(2, 191, KEY), _encoder(2, 190, bytes(32))  # another stream: no timestamp clash
        plain = _encoder(2, 191)
        for buf in (mavlink.MAVLink_statustext_message(6, b"unsigned", 0, 0).pack(plain),
                    mavlink.MAVLink_statustext_message(6, b"wrong key", 0, 0).pack(stranger),
                    _servo(plain), _servo(good),
                    mavlink.MAVLink_statustext_message(6, b"signed", 0, 0).pack(good)):
            raw.sendto(buf, dst)
        got = _drain(rx)
        assert [m.text for m in got] == ["signed"] and got[0].get_signed()
        assert rx.rejected["unsigned"] == 1 and rx.rejected["bad_signature"] == 1
        assert rx.skipped_by_name() == {"SERVO_OUTPUT_RAW": 2} and rx.received["BAD_DATA"] == 0
    finally:
        raw.close()
        rx.close()


def test_skipped_frames_keep_the_reboot_detection(rx):
    link, send = rx
    link.read_only({"SYSTEM_TIME"})  # ATTITUDE is skipped, its boot time is still seen
    mav = _encoder(7, 1)
    bad = bytearray(_attitude(mav, 100))
    bad[-1] ^= 0xFF  # a skipped frame with a bad CRC feeds nothing
    send(_attitude(mav, 50_000), bytes(bad), _attitude(mav, 50_100))
    _drain(link)
    assert link.peers[(7, 1)].reboots == 0
    send(_attitude(mav, 200))
    assert _drain(link) == [] and link.peers[(7, 1)].reboots == 1
    assert any("rebooted" in e for e in link.events)


@pytest.mark.parametrize("signed", [False, True])
def test_the_grounds_link_sees_an_autopilot_reboot_signed_or_not(signed):
    """The ground's read set (``ground.app.autopilot_reads``): on a signed link a skipped frame is
    unverified and feeds nothing, so ATTITUDE is read there; either way a reboot (the boot time going
    back from 50 s to 0.2 s) is seen from ATTITUDE alone, no SYSTEM_TIME needed. The read set of an
    unsigned link on a signed one would miss it (checked below)."""
    from ground.app import AUTOPILOT_READS, autopilot_reads

    def run(reads):
        port = free_udp_port()
        link = MavLink(f"udpin:127.0.0.1:{port}", 245, 191, SimClock(), signing_key=KEY if signed else None)
        link.read_only(reads)
        mav = _encoder(7, 1, KEY if signed else None)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            for t_ms in (50_000, 50_100):
                raw.sendto(_attitude(mav, t_ms), ("127.0.0.1", port))
            _drain(link)
            raw.sendto(_attitude(mav, 200), ("127.0.0.1", port))
            _drain(link)
        peer = link.peers.get((7, 1))
        link.close()
        return 0 if peer is None else peer.reboots

    assert ("ATTITUDE" in autopilot_reads(signed)) == signed
    assert run(autopilot_reads(signed)) == 1
    if signed:
        assert run(AUTOPILOT_READS) == 0  # what the fix is for


def test_boot_time_offsets_match_pymavlink_encoding():
    offsets = boot_ms_offsets(mavlink)
    assert offsets[mavlink.MAVLINK_MSG_ID_ATTITUDE] == (0, 39)
    st = mavlink.MAVLink_system_time_message(1_700_000_000_000_000, 0x01020304).pack(_encoder())
    off, crc_extra = offsets[mavlink.MAVLINK_MSG_ID_SYSTEM_TIME]  # after the uint64 UNIX time
    assert (off, crc_extra) == (8, mavlink.MAVLink_system_time_message.crc_extra)
    assert int.from_bytes(st[10 + off:10 + off + 4], "little") == 0x01020304
    assert mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW not in offsets  # time_usec, not time_boot_ms


def test_skip_when_and_back_to_decoding_everything(rx):
    link, send = rx
    link.read_only({"ATTITUDE", "SERVO_OUTPUT_RAW"})
    skip = {"on": True}
    link.skip_when("ATTITUDE", lambda src, now_s: skip["on"] and src == 1)
    mav = _encoder()
    send(_attitude(mav, 1), _servo(mav))
    assert [m.get_type() for m in _drain(link)] == ["SERVO_OUTPUT_RAW"]
    skip["on"] = False
    send(_attitude(mav, 2))
    assert [m.time_boot_ms for m in _drain(link)] == [2]
    link.read_only(None)
    send(_attitude(mav, 3), mavlink.MAVLink_vfr_hud_message(1.0, 2.0, 90, 50, 10.0, 0.5).pack(mav))
    assert [m.get_type() for m in _drain(link)] == ["ATTITUDE", "VFR_HUD"]
    with pytest.raises(ValueError, match="not a message"):
        link.read_only({"NO_SUCH_MESSAGE"})


@pytest.mark.parametrize("path", [SIM_LOG, GIMBAL_LOG], ids=["sim_uav", "gimbal_flight"])
def test_a_whole_log_reads_the_same_messages_with_and_without_skipping(path):
    """Every packet of a log, read once decoding all and once reading some ids only: the read
    ids arrive identical and in the same order; the others are exactly the skipped ones."""
    if not path.exists():
        pytest.skip(f"recording not present: {path}")
    from sitl.replay import load_log

    bufs = [it.buf for it in load_log(path).items]
    reads = {"ATTITUDE", "GLOBAL_POSITION_INT", "HIGHRES_IMU", "GIMBAL_DEVICE_ATTITUDE_STATUS", "SYSTEM_TIME",
             "GPS_RAW_INT", "COMMAND_ACK"}
    runs = []
    for only in (None, reads):
        port = free_udp_port()
        link = MavLink(f"udpin:127.0.0.1:{port}", 245, 191, SimClock())
        link.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        link.read_only(only)
        got = []
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for i in range(0, len(bufs), 100):
                for b in bufs[i:i + 100]:
                    tx.sendto(b, ("127.0.0.1", port))
                while (more := link.poll()):
                    got += more
        got += _drain(link, 0.2)
        runs.append(([(m.get_type(), m.get_msgbuf()) for m in got], link.skipped_by_name()))
        link.close()
    (everything, _), (some, skipped) = runs
    assert len(everything) == len(bufs)
    assert some == [(k, b) for k, b in everything if k in reads | {"HEARTBEAT"}]
    expected_skipped: dict[str, int] = {}
    for k, _ in everything:
        if k not in reads | {"HEARTBEAT"}:
            expected_skipped[k] = expected_skipped.get(k, 0) + 1
    assert skipped == expected_skipped


def _frames_of(paths):
    from sitl.replay import load_log

    for path in paths:
        if path.exists():
            yield from (it.buf for it in load_log(path).items)


def _same_message(a, b) -> None:
    assert type(a) is type(b) and repr(a.to_dict()) == repr(b.to_dict())  # repr: NaN fields compare equal
    assert vars(a._header) == vars(b._header)
    assert (a._msgbuf, a._payload, a._crc, a._signed) == (b._msgbuf, b._payload, b._crc, b._signed)
    assert a.get_msgbuf() == b.get_msgbuf() and a.get_seq() == b.get_seq()


def test_the_fast_decoder_gives_pymavlinks_message_for_every_frame_of_the_logs():
    """fast_decoder against pymavlink's decode on every frame of the recordings here (each message
    kind the logs hold), and on the same frames corrupted: it gives way (None) where it is unsure."""
    from shared.mavlink.link import fast_decoder

    mav = mavlink.MAVLink(None)
    decoders, n = {}, 0
    rover = GIMBAL_LOG.parent / "ardupilot_sitl_rover_drive.tlog"
    for buf in _frames_of([SIM_LOG, GIMBAL_LOG, rover]):
        frame = bytearray(buf)
        msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16) if frame[0] == 0xFD else frame[5]
        if msgid not in mavlink.mavlink_map:
            continue
        if msgid not in decoders:
            decoders[msgid] = fast_decoder(mavlink.mavlink_map[msgid], mavlink)
        fast = decoders[msgid](bytes(frame))
        _same_message(fast, mav.decode(bytearray(frame)))
        n += 1
        if n % 97 == 0:  # a flipped payload or CRC byte: pymavlink's CRC fails, the fast decoder gives way
            bad = bytearray(frame)
            bad[-1 if n % 2 else len(bad) // 2] ^= 0x5A
            assert decoders[msgid](bytes(bad)) is None
            with pytest.raises(mavlink.MAVError):
                mav.decode(bad)
    assert n >= 1000 and len(decoders) >= 10
    signed = _encoder(2, 191, KEY)
    st = mavlink.MAVLink_statustext_message(6, b"signed", 0, 0).pack(signed)
    assert fast_decoder(mavlink.MAVLink_statustext_message, mavlink)(st) is None  # signed: pymavlink's
    plain = mavlink.MAVLink_statustext_message(6, b"text", 0, 0).pack(_encoder())
    _same_message(fast_decoder(mavlink.MAVLink_statustext_message, mavlink)(plain), mav.decode(bytearray(plain)))
