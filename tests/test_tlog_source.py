"""Recorded tlogs on the autopilot's clock: the sped-up boat log, the gimbal flight's documented
timeline, reboots and damaged files."""

import struct
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl.tlog_source import read_tlog_timeline

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mavlink"
BOAT = DATA / "ardupilot_sitl_rover_boat_autotest.tlog"
GIMBAL = DATA / "ardupilot_sitl_copter_gimbal_flight.tlog"


def _skip(p):
    if not p.exists():
        pytest.skip(f"real recording not present: {p}")


def test_sped_up_log_follows_boot_time_not_host_time():
    _skip(BOAT)
    tl = read_tlog_timeline(BOAT)
    assert tl.host_span_s < 13.0
    # the autotest restarts SITL 8.45 s after boot: two segments, the second 2.44 -> 304.18 s
    assert tl.reboots == 1
    seg1 = [m.t_boot_s for m in tl.messages if m.segment == 1]
    assert seg1[0] == pytest.approx(2.442) and seg1[-1] == pytest.approx(304.181)
    assert tl.boot_span_s == pytest.approx(301.74 + 6.01, abs=0.05)
    sched = tl.schedule_s(speed=1.0)
    assert sched == sorted(sched) and sched[-1] == pytest.approx(tl.boot_span_s, abs=0.01)
    assert tl.schedule_s(speed=10.0)[-1] == pytest.approx(tl.boot_span_s / 10, abs=0.01)
    assert tl.bad_data > 0  # this public log has damaged packets: counted, skipped


def test_companion_messages_land_where_the_recording_says():
    _skip(GIMBAL)
    tl = read_tlog_timeline(GIMBAL)
    spy = [m.t_boot_s for m in tl.messages if m.msg.get_type() == "GIMBAL_MANAGER_SET_PITCHYAW"
           and m.msg.get_srcSystem() == 245]
    # the recording's README: 400 messages 67.2-87.2 s, 40 at 92.2-94.2 s, 1 at 99.2 s (boot time)
    assert len(spy) == 441
    assert spy[0] == pytest.approx(67.2, abs=0.1) and spy[399] == pytest.approx(87.2, abs=0.1)
    assert spy[400] == pytest.approx(92.2, abs=0.1) and spy[-1] == pytest.approx(99.2, abs=0.1)
    assert tl.reboots == 0


def test_reboot_starts_a_segment_and_truncation_ends_cleanly(tmp_path):
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    path = tmp_path / "reboot.tlog"
    with open(path, "wb") as fh:
        for i, t_ms in enumerate([1000, 2000, 3000, 500, 1500]):
            buf = mav.attitude_encode(t_ms, 0, 0, 0, 0, 0, 0).pack(mav)
            fh.write(struct.pack(">Q", 1_700_000_000_000_000 + i * 1000) + buf)
        fh.write(struct.pack(">Q", 1_700_000_000_009_000) + buf[:7])  # cut mid-packet
    tl = read_tlog_timeline(path)
    assert [m.segment for m in tl.messages] == [0, 0, 0, 1, 1]
    assert tl.reboots == 1 and tl.boot_span_s == pytest.approx(3.0)
    assert tl.schedule_s() == pytest.approx([0.0, 1.0, 2.0, 2.0, 3.0])
    with pytest.raises(FileNotFoundError):
        read_tlog_timeline(tmp_path / "missing.tlog")
