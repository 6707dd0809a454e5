"""The MAVLink input boundary on real recordings and on bad messages built with pymavlink."""

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from shared.mavlink.mavlink_decode import (
    DECODERS,
    BootClock,
    Rejected,
    decode_distance_sensor,
    decode_follow_target,
    decode_gimbal_device_attitude_status,
    decode_global_position_int,
    decode_highres_imu,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mavlink"
GIMBAL_TLOG = DATA / "ardupilot_sitl_copter_gimbal_flight.tlog"
BENCH_TLOG = DATA / "apm_real_quad_2014_magfit.tlog"
MAV = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)


def test_flag_constants_are_common_xml_values():
    """The one definition of the FOLLOW_TARGET capability bits and tracking-status flags against
    pymavlink's generated enums (CAMERA_TRACKING_STATUS_FLAGS_ERROR is 2; 4 is MTI)."""
    from shared.mavlink import mavlink_decode as d

    for name in ("CAMERA_TRACKING_STATUS_FLAGS_ACTIVE", "CAMERA_TRACKING_STATUS_FLAGS_ERROR",
                 "CAMERA_TRACKING_STATUS_FLAGS_COASTING"):
        assert getattr(d, name) == getattr(mavlink2, name), name
    assert (d.FOLLOW_POS, d.FOLLOW_VEL, d.FOLLOW_ACCEL, d.FOLLOW_ATT_RATES) == (1, 2, 4, 8)


def _decode_all(path):
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    ok, rejected, samples = Counter(), Counter(), {}
    while (msg := log.recv_match()) is not None:
        kind = msg.get_type()
        if kind in DECODERS and msg.get_srcSystem() == 1:
            try:
                samples.setdefault(kind, []).append((msg, DECODERS[kind](msg)))
                ok[kind] += 1
            except Rejected as exc:
                rejected[exc.kind] += 1
    return ok, rejected, samples


@pytest.mark.skipif(not GIMBAL_TLOG.exists(), reason=f"real recording not present: {GIMBAL_TLOG}")
def test_real_gimbal_flight_decodes_with_consistent_units():
    ok, rejected, samples = _decode_all(GIMBAL_TLOG)
    assert ok["GIMBAL_DEVICE_ATTITUDE_STATUS"] > 4000 and ok["ATTITUDE"] > 4000
    # only the GLOBAL_POSITION_INT before the GPS fix (lat = lon = 0) are refused
    assert set(rejected) <= {"GLOBAL_POSITION_INT.nofix"}
    g = samples["GIMBAL_DEVICE_ATTITUDE_STATUS"][10][1]
    assert g.angular_velocity_rad_s is None and g.flags == 44  # ArduPilot sends NaN rates
    # SCALED_IMU (mG, mrad/s) and HIGHRES_IMU (m/s^2, rad/s) are the same sensor: units agree
    scaled = np.array([s.specific_force_frd_mps2 for _, s in samples["SCALED_IMU"][:200]])
    high = np.array([s.specific_force_frd_mps2 for _, s in samples["HIGHRES_IMU"][:200]])
    assert np.median(scaled[:, 2]) == pytest.approx(np.median(high[:, 2]), abs=0.05)
    assert np.median(high[:, 2]) == pytest.approx(-9.80665, abs=0.1)  # at rest on the ground
    # GLOBAL_POSITION_INT is metres, at home (584 m AMSL)
    gp = samples["GLOBAL_POSITION_INT"][50][1]
    assert gp.lat_deg == pytest.approx(-35.36326, abs=1e-3) and gp.alt_amsl_m == pytest.approx(584, abs=2)


@pytest.mark.skipif(not BENCH_TLOG.exists(), reason=f"real recording not present: {BENCH_TLOG}")
def test_bench_log_without_fix_gives_no_position():
    ok, rejected, _ = _decode_all(BENCH_TLOG)
    assert ok["GLOBAL_POSITION_INT"] == 0 and rejected["GLOBAL_POSITION_INT.nofix"] > 0
    assert ok["ATTITUDE"] > 0


def test_bad_messages_are_rejected_with_a_kind():
    zero_q = MAV.gimbal_device_attitude_status_encode(0, 0, 1000, 44, [0, 0, 0, 0], math.nan, math.nan, math.nan,
                                                     0, math.nan, math.nan, 1)
    with pytest.raises(Rejected) as exc:
        decode_gimbal_device_attitude_status(zero_q)
    assert exc.value.kind == "GIMBAL_DEVICE_ATTITUDE_STATUS.quaternion"
    nan_q = MAV.gimbal_device_attitude_status_encode(0, 0, 1000, 44, [math.nan, 0, 0, 0], 0, 0, 0, 0, 0, 0, 1)
    with pytest.raises(Rejected, match="nonfinite"):
        decode_gimbal_device_attitude_status(nan_q)
    far = MAV.follow_target_encode(1000, 1, 1_000_000_000, 0, 10.0, [0, 0, 0], [0, 0, 0], [1, 0, 0, 0], [0, 0, 0],
                                   [0, 0, 0], 0)
    with pytest.raises(Rejected) as exc:
        decode_follow_target(far)
    assert exc.value.kind == "FOLLOW_TARGET.range"
    at_max = MAV.distance_sensor_encode(1000, 20, 4000, 4000, 0, 0, 25, 0)
    with pytest.raises(Rejected, match="out_of_span"):
        decode_distance_sensor(at_max)
    zero = MAV.distance_sensor_encode(1000, 20, 4000, 0, 0, 0, 25, 0)
    with pytest.raises(Rejected, match="out_of_span"):
        decode_distance_sensor(zero)
    absurd = MAV.highres_imu_encode(1, 1e6, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    with pytest.raises(Rejected, match="range"):
        decode_highres_imu(absurd)
    nofix = MAV.global_position_int_encode(1000, 0, 0, 0, 0, 0, 0, 0, 65535)
    with pytest.raises(Rejected, match="nofix"):
        decode_global_position_int(nofix)


def test_good_messages_convert_units_once():
    r = decode_distance_sensor(MAV.distance_sensor_encode(1500, 20, 10000, 5012, 0, 0, 25, 0))
    assert r.distance_m == pytest.approx(50.12) and r.t_boot_s == pytest.approx(1.5)
    gp = decode_global_position_int(MAV.global_position_int_encode(2000, -353632621, 1491652374, 634000, 50000,
                                                                   150, -20, 5, 9000))
    assert gp.relative_alt_m == pytest.approx(50.0) and gp.vel_ned_mps == pytest.approx((1.5, -0.2, 0.05))
    assert gp.heading_rad == pytest.approx(math.pi / 2)
    ft = decode_follow_target(MAV.follow_target_encode(3000, 1 | 2 | 4, -353632621, 1491652374, 584.0,
                                                       [1, 2, 0], [0.1, 0, 0], [1, 0, 0, 0], [0, 0, 0.1],
                                                       [0.25, 0.25, 1.0], 0))
    assert ft.vel_ned_mps == (1.0, 2.0, 0.0) and ft.attitude_q_wxyz is None and ft.position_cov_m2[0] == 0.25


def test_boot_clock_detects_reboot():
    clock = BootClock()
    assert not any(clock.observe(t) for t in (1.0, 2.0, 1.9, 3.0))  # small reorder is not a reboot
    assert clock.observe(0.2)
    assert clock.reboots == 1 and clock.last_boot_s == 0.2
    assert not clock.observe(0.4)


def test_param_id_as_text_from_pymavlink_and_from_bytes():
    """PARAM_VALUE's param_id: pymavlink gives a str (NULs cut), a raw parse 16 NUL-padded bytes."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from shared.mavlink.mavlink_decode import decode_param_id

    mav = mavlink.MAVLink(None)
    frame = mavlink.MAVLink_param_value_message(b"MNT1_TYPE", 1.0, 9, 900, 3).pack(mav)
    assert decode_param_id(mav.decode(bytearray(frame))) == "MNT1_TYPE"

    class Raw:
        param_id = b"MNT1_TYPE\x00\x00\x00\x00\x00\x00\x00"

    assert decode_param_id(Raw()) == "MNT1_TYPE"
