"""Autopilot feed builders, encoded with real pymavlink into a real .tlog, read back and checked
by the conformance checker; and the checker catching each rule broken on purpose."""

import math
import struct

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from shared.mavlink.autopilot_feed import (
    FixHealth,
    GpsInputConfig,
    PositionEstimate,
    gps_input_fields,
    gps_week_from_unix,
    odometry_fields,
    set_gps_global_origin_fields,
    vision_position_estimate_fields,
)
from shared.mavlink.feed_conformance import check_stream

T0_UNIX = 1_797_000_000.0  # 2026-12


def estimate(k: int, dt_s: float = 0.1, **overrides) -> PositionEstimate:
    t = k * dt_s
    base = dict(t_unix_s=T0_UNIX + t, t_boot_us=int(5e6 + t * 1e6), lat_deg=-35.3632621 + 1e-6 * k,
                lon_deg=149.1652374, alt_amsl_m=584.5, pos_ned_m=(0.11 * k, 0.0, -0.5),
                cov_pos_ned_m2=np.diag([0.25, 0.16, 1.0]), vel_ned_mps=(1.1, 0.0, 0.0),
                cov_vel_ned_m2ps2=np.diag([0.04, 0.04, 0.09]), yaw_rad=0.0, sigma_yaw_rad=0.05)
    base.update(overrides)
    return PositionEstimate(**base)


def write_tlog(path, items):
    """items: (t_host_s, pymavlink message). Real MAVLink2 bytes with the tlog's µs prefix."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    with open(path, "wb") as fh:
        for t, msg in items:
            fh.write(struct.pack(">Q", int(round((T0_UNIX + t) * 1e6))) + msg.pack(mav))


def read_tlog(path):
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while (msg := log.recv_match()) is not None:
        if msg.get_type() != "BAD_DATA":
            out.append((msg._timestamp - T0_UNIX, msg.get_type(), msg.to_dict()))
    return out


def good_stream(mav, n=50, dt_s=0.1):
    items = [(0.0, mav.set_gps_global_origin_encode(**set_gps_global_origin_fields(1, -35.3632621, 149.1652374,
                                                                                  584.0, int(5e6))))]
    for k in range(n):
        est = estimate(k, dt_s)
        t = k * dt_s + 0.01
        items.append((t, mav.gps_input_encode(**gps_input_fields(est))))
        items.append((t, mav.vision_position_estimate_encode(**vision_position_estimate_fields(est, 0))))
        items.append((t, mav.odometry_encode(**odometry_fields(est, 0))))
    return items


MAV = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)


def test_gps_week():
    # 2017-01-01T00:00:00Z: GPS week 1930, 0 d + 18 leap s
    week, ms = gps_week_from_unix(1_483_228_800.0)
    assert (week, ms) == (1930, 18_000)
    week, ms = gps_week_from_unix(315_964_800.0 - 18)
    assert (week, ms) == (0, 0)


def test_gps_input_fields_rules():
    f = gps_input_fields(estimate(0))
    assert f["gps_id"] == 0 and f["fix_type"] == 3 and f["yaw"] == 36000  # North is 36000, not 0
    assert f["lat"] == -353632621 and f["horiz_accuracy"] == pytest.approx(math.sqrt(0.41))
    assert f["hdop"] == pytest.approx(math.sqrt(0.41)) and f["ignore_flags"] == 0
    assert f["satellites_visible"] >= 6 and f["time_week"] > 2000
    no_vel = gps_input_fields(estimate(0, vel_ned_mps=None, cov_vel_ned_m2ps2=None))
    assert no_vel["ignore_flags"] == 8 | 16 | 32
    no_alt = gps_input_fields(estimate(0, alt_amsl_m=None))
    assert no_alt["ignore_flags"] & 1 and no_alt["fix_type"] == 2
    assert gps_input_fields(estimate(0, yaw_rad=None))["yaw"] == 0
    assert gps_input_fields(estimate(0, yaw_rad=-math.pi / 2))["yaw"] == 27000
    lost = gps_input_fields(estimate(0, health=FixHealth.LOST))
    assert lost["fix_type"] == 1 and lost["satellites_visible"] == 0
    with pytest.raises(ValueError, match="satellites_visible"):
        GpsInputConfig(satellites_visible=300)


def test_estimates_refuse_nan():
    with pytest.raises(ValueError, match="lat_deg"):
        estimate(0, lat_deg=float("nan"))
    with pytest.raises(ValueError, match="cov_pos_ned_m2"):
        estimate(0, cov_pos_ned_m2=np.full((3, 3), np.inf))
    with pytest.raises(ValueError, match="velocity"):
        odometry_fields(estimate(0, vel_ned_mps=None, cov_vel_ned_m2ps2=None), 0)


def test_odometry_frames_and_body_velocity():
    f = odometry_fields(estimate(0, yaw_rad=math.pi / 2), 3)
    assert f["frame_id"] == 20 and f["child_frame_id"] == 12 and f["reset_counter"] == 3
    # heading East, moving North at 1.1 m/s: body velocity is to the left (-y)
    assert f["vx"] == pytest.approx(0.0, abs=1e-12) and f["vy"] == pytest.approx(-1.1)
    assert len(f["pose_covariance"]) == 21 and f["pose_covariance"][0] == pytest.approx(0.25)


def test_real_encoded_stream_conforms(tmp_path):
    path = tmp_path / "out.tlog"
    write_tlog(path, good_stream(MAV))
    msgs = read_tlog(path)
    assert sum(1 for m in msgs if m[1] == "GPS_INPUT") == 50
    assert check_stream(msgs) == []
    gi = next(m[2] for m in msgs if m[1] == "GPS_INPUT")
    assert gi["lat"] == -353632621 and gi["fix_type"] == 3


@pytest.mark.parametrize("breakage, expected", [
    ("slow", "gaps longer than 215 ms"),
    ("ms_in_usec", "not microseconds"),
    ("zero_velocity", "stationary"),
    ("no_origin", "before any SET_GPS_GLOBAL_ORIGIN"),
    ("odometry_frame", "ArduPilot drops anything but 20 / 12"),
    ("gps_id", "gps_id 1"),
    ("few_sats", "satellites"),
    ("week0", "time_week 0"),
    ("nan", "non-finite"),
])
def test_checker_catches_each_broken_rule(tmp_path, breakage, expected):
    items = good_stream(MAV, n=20, dt_s=0.25 if breakage == "slow" else 0.1)
    fixed = []
    for t, msg in items:
        name = msg.get_type()
        if breakage == "no_origin" and name == "SET_GPS_GLOBAL_ORIGIN":
            continue
        if name == "GPS_INPUT":
            if breakage == "zero_velocity":
                msg.vn = msg.ve = msg.vd = 0.0
            elif breakage == "gps_id":
                msg.gps_id = 1
            elif breakage == "few_sats":
                msg.satellites_visible = 4
            elif breakage == "week0":
                msg.time_week = 0
            elif breakage == "nan":
                msg.horiz_accuracy = float("nan")
        if breakage == "ms_in_usec" and name == "VISION_POSITION_ESTIMATE":
            msg.usec = msg.usec // 1000
        if name == "ODOMETRY" and breakage in ("odometry_frame", "ms_in_usec"):
            if breakage == "odometry_frame":
                msg.frame_id = 1
            else:
                continue
        fixed.append((t, msg))
    path = tmp_path / "bad.tlog"
    write_tlog(path, fixed)
    violations = check_stream(read_tlog(path))
    assert any(expected in v for v in violations), violations
