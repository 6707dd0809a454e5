"""The replay's stand-in autopilot decodes only what it answers (issue #25): every datagram the
process sends is still counted in ``LogAutopilot.received`` under the name pymavlink's robust
parser gives it (BAD_DATA for a corrupt one), and the kinds it answers are still answered."""

from __future__ import annotations

import os
import random
import socket
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from sitl.replay import load_log  # noqa: E402
from sitl.replay_autopilot import LogAutopilot, frame_kind  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SIM_LOG = ROOT / "tests" / "data" / "sim_uav_12s.tlog"


def _sent_by_a_process() -> list[bytes]:
    """Frames of the kinds a companion / ground process sends, as its encoder packs them."""
    enc = mavlink.MAVLink(None, 245, 191)
    msgs = [
        mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3),
        mavlink.MAVLink_gimbal_manager_set_attitude_message(1, 1, 12, 0, [0.9, 0.1, -0.3, 0.2], 0.0, 0.1, -0.2),
        mavlink.MAVLink_gimbal_manager_set_pitchyaw_message(1, 1, 12, 0, -0.5, 1.0, float("nan"), 0.0),
        mavlink.MAVLink_named_value_float_message(1234, b"sf_err", 0.25),
        mavlink.MAVLink_camera_fov_status_message(1234, 0, 0, 0, 0, 0, 0, [1.0, 0.0, 0.0, 0.0], 70.0, 40.0, 0),
        mavlink.MAVLink_command_long_message(1, 1, 511, 0, 33, 200000, 0, 0, 0, 0, 0),
        mavlink.MAVLink_command_int_message(1, 1, 0, 195, 0, 0, 0, 0, 0, 0, 1, 2, 3.0),
        mavlink.MAVLink_param_request_read_message(1, 1, b"MNT1_TYPE", -1),
        mavlink.MAVLink_timesync_message(5, 123456789),  # tc1 != 0: a reply, not answered
        mavlink.MAVLink_statustext_message(4, b"scenefix: hello"),
        mavlink.MAVLink_gps_input_message(1, 0, 0, 0, 0, 3, 0, 0, 584.0, 1.0, 1.0, 0, 0, 0, 0.1, 0.5, 0.5, 10),
    ]
    return [bytes(m.pack(enc)) for m in msgs]


def _mutations(frames: list[bytes], rng: random.Random, n: int) -> list[bytes]:
    out = []
    for _ in range(n):
        f = bytearray(rng.choice(frames))
        how = rng.randrange(7)
        if how == 0:  # one byte anywhere flipped (header, payload or CRC)
            i = rng.randrange(len(f))
            f[i] ^= 1 << rng.randrange(8)
        elif how == 1:  # cut short
            f = f[:rng.randrange(1, len(f))]
        elif how == 2:  # trailing garbage
            f += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 6)))
        elif how == 3:  # two frames in one datagram
            f += rng.choice(frames)
        elif how == 4:  # a message id the dialect does not know
            f[7:10] = bytes((0xF0, 0xFF, 0x0F))
        elif how == 5:  # the signed flag (no signature block) or another incompat flag
            f[2] = rng.choice((1, 2, 0x80))
        else:  # the length byte
            f[1] = rng.randrange(256)
        out.append(bytes(f))
    return out


def _pymavlink_names(data: bytes) -> list[str]:
    p = mavlink.MAVLink(None)
    p.robust_parsing = True
    return [m.get_type() for m in (p.parse_buffer(data) or [])]


def test_frame_kind_names_what_pymavlink_decodes_or_nothing():
    frames = _sent_by_a_process() + [it.buf for it in load_log(SIM_LOG).items]
    rng = random.Random(25)
    for data in frames:
        assert frame_kind(data) == _pymavlink_names(data)[0], data.hex()
    declined = 0
    for data in _mutations(frames, rng, 20000):
        kind = frame_kind(data)
        if kind is None:
            declined += 1
        else:
            assert [kind] == _pymavlink_names(data), data.hex()
    assert declined > 15000  # nearly every mutation is declined (a flip in the CRC's blind spot is not)
    assert frame_kind(b"") is None and frame_kind(bytes(12)) is None


def _replies(ap: LogAutopilot, datagrams: list[bytes]) -> list[bytes]:
    """Send the datagrams, poll, return what the autopilot answered (in order)."""
    got = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.bind(("127.0.0.1", 0))
        tx.settimeout(0.2)
        for d in datagrams:
            tx.sendto(d, ("127.0.0.1", ap.port))
        ap.poll(expect_total=len(datagrams))
        ap.fence()
        try:
            while True:
                got.append(tx.recv(65535))
        except TimeoutError:
            pass
    return got


def _recording(message, steered: list[bytes]):
    def recorded(m, t_s):
        steered.append(bytes(m.get_msgbuf()))
        return message(m, t_s)
    return recorded


def test_the_counts_and_answers_are_those_of_decoding_everything(monkeypatch):
    """The same datagrams (good, corrupt, several frames, half a frame then its rest) into the
    stand-in autopilot as it is and with every datagram through pymavlink's parser (the replay
    before issue #25's cut): the same ``received`` counts, the same answers, byte for byte, the
    same setpoints to the simulated gimbal; with and without it."""
    import sitl.replay_autopilot as ra

    frames = _sent_by_a_process()
    rng = random.Random(7)
    datagrams = frames * 3 + _mutations(frames, rng, 400)
    half = frames[1]
    datagrams += [half[:20], half[20:]] + frames  # a frame split over two datagrams, then whole ones
    rlog = load_log(SIM_LOG)
    for sim_gimbal in (False, True):
        runs = []
        for kinds in (ra.frame_kind, lambda data: None):
            monkeypatch.setattr(ra, "frame_kind", kinds)
            ap = LogAutopilot(rlog, sim_gimbal=sim_gimbal)
            steered: list[bytes] = []
            ap.manager.message = _recording(ap.manager.message, steered)
            try:
                replies = _replies(ap, datagrams)
                runs.append((ap.received, ap.answered, replies, steered))
            finally:
                ap.close()
        (received, answered, replies, steered), old = runs
        assert (received, answered, replies, steered) == old
        assert received["BAD_DATA"] > 0 and received["GIMBAL_MANAGER_SET_ATTITUDE"] >= 4
        assert answered[(511, mavlink.MAV_RESULT_ACCEPTED)] >= 3 and len(replies) >= 10
        assert len(steered) >= 8 if sim_gimbal else steered == []


def test_a_timesync_request_is_answered_as_ardupilot_does():
    """TIMESYNC with tc1 = 0 is a request: the answer carries the autopilot's boot time in ns as tc1 and
    the request's ts1 (pymavlink 2.4's TIMESYNC has only these two fields: the reply used to pass four
    and raised TypeError, unseen because no recorded process sends one)."""
    enc = mavlink.MAVLink(None, 245, 191)
    request = bytes(mavlink.MAVLink_timesync_message(0, 123456789).pack(enc))
    ap = LogAutopilot(load_log(SIM_LOG))
    try:
        replies = _replies(ap, [request])
        boot_ns = int(round(ap.t_boot_s * 1e9))
    finally:
        ap.close()
    parser = mavlink.MAVLink(None)
    answers = [m for r in replies for m in (parser.parse_buffer(r) or []) if m.get_type() == "TIMESYNC"]
    assert len(answers) == 1 and answers[0].ts1 == 123456789 and answers[0].tc1 == boot_ns > 0
