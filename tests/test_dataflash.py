"""DataFlash .bin -> MAVLink on the real logs: values agree with the log's own records, the
truncated log ends cleanly, and the messages survive real MAVLink 2 encoding."""

import math
from pathlib import Path

import pytest
from pymavlink import DFReader
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from shared.mavlink.mavlink_decode import decode_attitude, decode_global_position_int, decode_highres_imu
from sitl.dataflash import DataflashToMavlink

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mavlink"
OCTA = DATA / "arducopter321_real_octaquad_2016-07-13_17-52-16.bin"
TRUNC = DATA / "arducopter462_real_pixhawk4_first80k.bin"


def _skip(path):
    if not path.exists():
        pytest.skip(f"real recording not present: {path}")


def test_octaquad_log_converts_and_agrees_with_its_records():
    _skip(OCTA)
    conv = DataflashToMavlink(OCTA)
    msgs = list(conv)
    assert conv.counts["ATTITUDE"] == 2555 and conv.counts["HIGHRES_IMU"] == 12772
    times = [t for t, _ in msgs]
    logged_s = len({t // 1_000_000 for t in times})  # seconds with records (the log pauses while disarmed)
    assert conv.counts["GLOBAL_POSITION_INT"] > 1000
    assert abs(conv.counts["HEARTBEAT"] - logged_s) <= 0.05 * logged_s  # a 1 Hz heartbeat
    assert times == sorted(times)  # boot time only moves forward
    # the first ATT / GPS / IMU records of the log, read independently
    r = DFReader.DFReader_binary(str(OCTA), zero_time_base=False)
    first = {}
    while len(first) < 3 and (m := r.recv_msg()) is not None:
        if m.get_type() in ("ATT", "GPS", "IMU") and m.get_type() not in first:
            first[m.get_type()] = m
    att = decode_attitude(next(m for _, m in msgs if m.get_type() == "ATTITUDE"))
    assert math.degrees(att.roll_rad) == pytest.approx(first["ATT"].Roll, abs=1e-4)
    assert math.degrees(att.pitch_rad) == pytest.approx(first["ATT"].Pitch, abs=1e-4)
    assert math.degrees(att.yaw_rad) % 360 == pytest.approx(first["ATT"].Yaw, abs=1e-3)
    gp = decode_global_position_int(next(m for _, m in msgs if m.get_type() == "GLOBAL_POSITION_INT"))
    assert gp.lat_deg == pytest.approx(first["GPS"].Lat, abs=2e-7) and gp.alt_amsl_m == pytest.approx(803.26, abs=0.01)
    imu = decode_highres_imu(next(m for _, m in msgs if m.get_type() == "HIGHRES_IMU"))
    assert imu.specific_force_frd_mps2[2] == pytest.approx(first["IMU"].AccZ, abs=1e-5)
    # a converted message is real MAVLink 2: it parses back
    buf = msgs[5][1].get_msgbuf()
    assert mavlink2.MAVLink(None).parse_char(bytes(buf)).get_type() == msgs[5][1].get_type()


def test_truncated_log_ends_cleanly():
    _skip(TRUNC)
    conv = DataflashToMavlink(TRUNC)
    msgs = list(conv)
    assert conv.counts.get("ATTITUDE", 0) >= 4 and conv.counts.get("GLOBAL_POSITION_INT", 0) >= 3
    gp = decode_global_position_int(next(m for _, m in msgs if m.get_type() == "GLOBAL_POSITION_INT"))
    assert gp.lat_deg == pytest.approx(52.4556, abs=1e-3)


def test_missing_and_garbage_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        DataflashToMavlink(tmp_path / "none.bin")
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\x00" * 1000)
    assert list(DataflashToMavlink(bad)) == []
