"""The simulator's fake ArduPilot gimbal answers like the real one: the companion messages of the
ArduCopter 4.7 SITL gimbal recording (every COMMAND_LONG / COMMAND_INT, the SET_PITCHYAW and
SET_ATTITUDE streams) are replayed at their boot times over UDP against the fake, and its answers
are compared with the recording's: ACK results (including FAILED for GIMBAL_DEVICE_INFORMATION and
for centidegree DO_MOUNT_CONTROL angles, with the status text), GIMBAL_DEVICE_ATTITUDE_STATUS
flags 44 / 60 / 46 / 45 over time, NaN angular velocities and the stream rates."""

from __future__ import annotations

import math
import os
import socket
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from sitl.fake_autopilot import INVALID_ANGLE_TEXT, FakeAutopilot  # noqa: E402
from sitl.telemetry import BOOT_OFFSET_S  # noqa: E402
from sitl.tlog_source import read_tlog_timeline  # noqa: E402
from sitl.trajectory import simulate_truth  # noqa: E402
from sitl.world import generate_world  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mavlink"
GIMBAL = DATA / "ardupilot_sitl_copter_gimbal_flight.tlog"
COMPANION = (245, 191)
SENT_KINDS = {"HEARTBEAT", "COMMAND_LONG", "COMMAND_INT", "GIMBAL_MANAGER_SET_PITCHYAW", "GIMBAL_MANAGER_SET_ATTITUDE"}
DECODE_IDS = {77, 253, 285}  # COMMAND_ACK, STATUSTEXT, GIMBAL_DEVICE_ATTITUDE_STATUS
RATE_KINDS = {"ATTITUDE": 30, "GLOBAL_POSITION_INT": 33, "SCALED_IMU": 26, "HIGHRES_IMU": 105,
              "GIMBAL_DEVICE_ATTITUDE_STATUS": 285, "GIMBAL_MANAGER_STATUS": 281, "SYSTEM_TIME": 2,
              "GPS_RAW_INT": 24, "ATTITUDE_QUATERNION": 31, "VFR_HUD": 74,
              "SIM_STATE": 108, "AUTOPILOT_STATE_FOR_GIMBAL_DEVICE": 286, "EKF_STATUS_REPORT": 193,
              "HOME_POSITION": 242, "SYS_STATUS": 1}
"""Requested streams the fake builds (LOCAL_POSITION_NED is left out: ArduPilot sends it at 10 Hz
with gaps, 9.4 Hz measured, an EKF detail the fake does not model)."""
T_END_BOOT_S = 184.0  # after the last command of the recording (RTL at 182.3 s); the landing adds nothing

pytestmark = pytest.mark.skipif(not GIMBAL.exists(), reason=f"real recording not present: {GIMBAL}")


def _msgid(datagram: bytes) -> int | None:
    if len(datagram) >= 10 and datagram[0] == 0xFD:
        return datagram[7] | datagram[8] << 8 | datagram[9] << 16
    return None


@pytest.fixture(scope="module")
def both():
    tl = read_tlog_timeline(GIMBAL)
    rec = [m for m in tl.messages]
    t0 = rec[0].t_boot_s
    sent = [m for m in rec if (m.msg.get_srcSystem(), m.msg.get_srcComponent()) == COMPANION
            and m.msg.get_type() in SENT_KINDS]
    world = generate_world(8, "street")
    truth = simulate_truth(world, 10.0, 40.0, 8)  # the flight does not matter here; it holds its last state
    ap = FakeAutopilot(truth, world.origin, gimbal_rate_timeout_s=None, gimbal_report="servo_joints")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    dest = ("127.0.0.1", ap.port)
    got: list[tuple[float, object]] = []
    ids: list[tuple[float, int]] = []
    parser = mavlink.MAVLink(None)

    def drain(t_boot):
        while True:
            try:
                data = sock.recv(65535)
            except BlockingIOError:
                return
            mid = _msgid(data)
            ids.append((t_boot, mid))
            if mid in DECODE_IDS:
                for m in parser.parse_buffer(data) or []:
                    got.append((t_boot, m))

    i, dt = 0, 0.02
    t_end = T_END_BOOT_S
    sock.sendto(bytes(sent[0].msg.get_msgbuf()), dest)  # the companion's first heartbeat: we are a peer
    t = t0
    try:
        while t <= t_end:
            while i < len(sent) and sent[i].t_boot_s <= t + 1e-9:
                sock.sendto(bytes(sent[i].msg.get_msgbuf()), dest)
                i += 1
            ap.step(t - t0)
            drain(t)
            t = round(t + dt, 6)
    finally:
        ap.close()
        sock.close()
    fake_t = lambda m: m.time_boot_ms * 1e-3 - BOOT_OFFSET_S + t0  # noqa: E731 - fake boot time -> recording's
    return rec, got, ids, fake_t


def test_ack_results_match_the_recording(both):
    rec, got, _, _ = both
    recorded = [(m.msg.command, m.msg.result) for m in rec if m.msg.get_type() == "COMMAND_ACK"
                and m.msg.get_srcSystem() == 1]
    fake = [(m.command, m.result) for _, m in got if m.get_type() == "COMMAND_ACK"]
    assert len(recorded) == 47
    assert fake == recorded
    failed = [c for c, r in fake if r == mavlink.MAV_RESULT_FAILED]
    assert sorted(failed) == sorted([mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_DO_MOUNT_CONTROL])
    texts = [(t, m.text) for t, m in got if m.get_type() == "STATUSTEXT" and m.text == INVALID_ANGLE_TEXT]
    assert len(texts) == 1 and texts[0][0] == pytest.approx(117.27, abs=0.1)  # the centidegree DO_MOUNT_CONTROL


def test_gimbal_status_flags_follow_the_recording(both):
    rec, got, _, fake_t = both
    r = [(m.t_boot_s, m.msg.flags) for m in rec if m.msg.get_type() == "GIMBAL_DEVICE_ATTITUDE_STATUS"]
    f = [(fake_t(m), m.flags, m) for _, m in got if m.get_type() == "GIMBAL_DEVICE_ATTITUDE_STATUS"]
    assert {fl for _, fl in r} == {44, 45, 46, 60} == {fl for _, fl, _ in f if fl}
    ft = np.array([t for t, _, _ in f])
    ff = np.array([fl for _, fl, _ in f])
    agree = [ff[min(np.searchsorted(ft, t), len(ft) - 1)] == fl for t, fl in r if 3.0 < t < T_END_BOOT_S]
    assert np.mean(agree) > 0.98, np.mean(agree)  # the rest: one-sample offsets at the transitions
    for _, _, m in f:  # ArduPilot's servo mount: angular velocities always NaN, device 1, failure flags 0
        assert all(math.isnan(v) for v in (m.angular_velocity_x, m.angular_velocity_y, m.angular_velocity_z))
        assert m.gimbal_device_id == 1 and m.failure_flags == 0
    # servo mount in NEUTRAL / RETRACT: body-frame 0/0/0 reported as the identity quaternion (as recorded)
    assert all(np.allclose(m.q, [1, 0, 0, 0]) for _, fl, m in f if fl in (45, 46))


def test_stream_rates_follow_the_recorded_requests(both):
    rec, _, ids, _ = both
    window = (30.0, 180.0)
    span = window[1] - window[0]
    rec_counts = Counter(m.msg.get_type() for m in rec if m.msg.get_srcSystem() == 1
                         and window[0] <= m.t_boot_s < window[1])
    fake_counts = Counter(mid for t, mid in ids if window[0] <= t < window[1])
    for name, mid in RATE_KINDS.items():
        rate_rec, rate_fake = rec_counts[name] / span, fake_counts[mid] / span
        assert rate_fake == pytest.approx(rate_rec, rel=0.05, abs=0.05), name
