"""Issue #21 item 5: what the real firmware does, in our fake autopilots (sitl/fake_autopilot.py,
sitl/fake_rover.py, their shared rules in sitl/firmware_rules.py). Each test names the ArduPilot 4.7
SITL measurement it reproduces and where it is written down: ``sitl/firmware_rules.py`` (the
GPS_INPUT probes of ``sitl.ardupilot.run_gps_input_probe``, recorded in
``tests/data/ardupilot47_gps_input_*.tlog.gz``; tests/test_fake_firmware_vs_sitl.py compares the
fakes with those recordings message by message), ``../shared/tools/ardupilot-sitl/README.md``
("SITL README"), ``../shared/docs/MAVLINK.md`` ("MAVLINK.md") or ``sitl/README.md`` (the ArduRover
runs of ``scenefix-sitl ardupilot``)."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from sitl.fake_autopilot import EkfSources, FakeAutopilot  # noqa: E402


def _gps(fix=3, hacc=0.7, hdop=0.8, sats=12, gps_id=0):
    return {"fix_type": fix, "horiz_accuracy": hacc, "hdop": hdop, "satellites_visible": sats, "ignore_flags": 0,
            "gps_id": gps_id}


def _stream(ekf, t0, t1, rate_hz=10.0, **kw):
    n = int(round((t1 - t0) * rate_hz))
    for k in range(n):
        t = t0 + k / rate_hz
        ekf.on_gps_input(t, _gps(**kw))
        ekf.step(t)


def test_gps_input_is_used_only_after_a_steady_3d_fix_of_the_acceptance_delay():
    """sitl/README.md: "From our first fix_type 3 the EKF takes 10 s (its GPS-alignment delay)
    once its biases are learned" (30 s pre-roll); the rules probe: used 10.04-10.06 s after the first
    good message (flags 167 -> 831); the cold-boot probe: a good stream from boot, origin set at
    15.0 s, used only at 43.0 s (the gyro biases)."""
    ekf = EkfSources()  # 10 s: the pre-rolled firmware
    _stream(ekf, 0.0, 9.8)
    assert not ekf.gps_using and not ekf.using_external(9.8)
    _stream(ekf, 9.9, 10.5)
    assert ekf.gps_using and abs(ekf.gps_accepted_at_s - 10.0) < 0.11
    cold = EkfSources(gps_accept_delay_s=31.0)
    _stream(cold, 0.0, 30.0)
    assert not cold.gps_using
    _stream(cold, 30.0, 32.0)
    assert cold.gps_using and abs(cold.gps_accepted_at_s - 31.0) < 0.11
    assert EkfSources.FLAGS_NOT_USING == 167 and EkfSources.FLAGS_USING == 831
    boot = EkfSources(booted_at_s=0.0)  # the firmware just booted: origin at 15 s, used at 43 s
    _stream(boot, 2.9, 42.9)
    assert abs(boot.origin_set_at_s - 14.9) < 0.11 and not boot.gps_using and boot.flags(42.9) == 167
    _stream(boot, 42.9, 43.5)
    assert abs(boot.gps_accepted_at_s - 43.0) < 0.11 and boot.flags(43.5) == 831
    assert boot.flags(3.0) == 1024 and boot.flags(6.0) == 0


def test_2d_fixes_are_ignored_and_restart_the_count():
    """SITL README / MAVLINK.md: "A stream of fix_type 2 is never used, whatever its rate and
    accuracy; short 3-D windows (~10 s) are not enough" (issue #21: 0 of 972 at fix_type 3, never
    accepted; two 3-D windows of 10.5 s and 10.8 s, not taken). Once used (the rules probe): a 2-D
    fix for 5 s keeps the use, for 10 s ends it 7.0-7.1 s after the last 3-D fix (flags 831 -> 37),
    and the next 3-D fix is used again at once."""
    ekf = EkfSources()
    _stream(ekf, 0.0, 60.0, fix=2)
    assert not ekf.gps_using and ekf.gps_ignored_2d == 600
    # 3-D windows shorter than the delay, separated by 2-D fixes: never used
    ekf = EkfSources(gps_accept_delay_s=11.0)
    for w in range(3):
        _stream(ekf, 20.0 * w, 20.0 * w + 10.8)
        _stream(ekf, 20.0 * w + 10.8, 20.0 * w + 20.0, fix=2)
    assert ekf.gps_accepted_at_s is None
    # once used, 5 s of 2-D fixes keep it; 10 s end it 7 s after the last 3-D fix; a 3-D fix brings it back
    ekf = EkfSources()
    _stream(ekf, 0.0, 12.0)
    assert ekf.gps_using
    _stream(ekf, 12.0, 17.0, fix=2)
    assert ekf.gps_using and ekf.flags(17.0) == 831
    _stream(ekf, 17.0, 20.0)
    _stream(ekf, 20.0, 30.0, fix=2)
    assert not ekf.gps_using and abs(ekf.gps_lost_at_s - (19.9 + 7.0)) < 0.11 and ekf.flags(30.0) == 37
    _stream(ekf, 30.0, 30.1)
    assert ekf.gps_using and ekf.flags(30.0) == 831


def test_alignment_checks_refuse_a_dishonest_or_weak_stream():
    """MAVLINK.md: "a stream with horiz_accuracy = 20 m showed up in GPS_RAW_INT and even in
    GLOBAL_POSITION_INT, but the EKF never used it" (EKF3 checks: accuracy <= 5 m, HDOP <= 2.5,
    >= 6 satellites); the rules probe: 14 s each of horiz_accuracy 20 m, hdop 3.0, 4 satellites,
    never used; but once used, 10 s at horiz_accuracy 20 m keep it (the checks are for the start)."""
    for kw in ({"hacc": 20.0}, {"hdop": 3.0}, {"sats": 4}):
        ekf = EkfSources()
        _stream(ekf, 0.0, 40.0, **kw)
        assert not ekf.gps_using, kw
    ekf = EkfSources()
    _stream(ekf, 0.0, 12.0)
    _stream(ekf, 12.0, 22.0, hacc=20.0)
    assert ekf.gps_using


def test_a_gap_stops_the_use_7_s_after_the_last_fix():
    """The rules probe, 10 s of nothing once used: GPS_RAW_INT NO_FIX 4.0-4.2 s after the last
    GPS_INPUT (the driver's timeout), EKF_STATUS_REPORT 831 -> 37 7.1 s after it; back at the first
    message."""
    ekf = EkfSources()
    _stream(ekf, 0.0, 12.0)
    assert ekf.gps_using
    ekf.step(15.0)
    assert ekf.gps_using
    ekf.step(11.9 + 6.9)
    assert ekf.gps_using
    ekf.step(11.9 + 7.1)
    assert not ekf.gps_using


def test_vision_is_used_after_0_2_s_and_its_covariance_is_ignored():
    """SITL README: VISION_POSITION_ESTIMATE "used ~0.2 s after the first estimate; ArduPilot
    ignores the estimate's covariance and keeps using it at full weight"; MAVLINK.md: "stopped
    aiding" ~8 s after the last one (issue #21: sent at full weight with sigma 9-14 m)."""
    ekf = EkfSources()
    for k in range(31):
        t = k * 0.1
        lost = k >= 10  # the sender calls it lost: covariance of (14 m)^2
        ekf.on_vision(t, {"covariance": [196.0 if lost else 0.25] + [0.0] * 20})
    assert not ekf.vision_using(0.1) and ekf.vision_using(0.3)
    assert len(ekf.vision_fused_weights) == 29 and set(ekf.vision_fused_weights) == {1.0}
    assert ekf.vision_using(3.0 + 7.9) and not ekf.vision_using(3.0 + 8.1)
    # EK3_SRC1_POSXY picks the source: 3 (GPS, gps-input.parm) leaves vision unused, 6 (vision.parm) uses it
    for posxy, used in ((3, False), (6, True)):
        ekf = EkfSources(ek3_src1_posxy=posxy)
        for k in range(5):
            ekf.on_vision(k * 0.1, {"covariance": [0.25] + [0.0] * 20})
        assert ekf.vision_using(0.4) is used and ekf.flags(0.4) == (831 if used else 167)


def _wire(msg, sysid=245, compid=191):
    msg.pack(mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid))
    return msg


def test_fake_autopilot_routes_gps_id_and_reports_the_ekf_flags_and_mount_type(tmp_path):
    """SITL README: "ArduPilot drops a GPS_INPUT whose gps_id is not the instance of a GPS of type
    14" (MAVLINK.md: gps_id = 1 gave no fix at all); GPS_RAW_INT echoes GPS_INPUT (MAVLINK.md);
    MAVLINK.md: "MNT1_TYPE is readable as a parameter" (1 for the servo mount)."""
    from sitl.trajectory import simulate_truth
    from sitl.world import generate_world

    world = generate_world(8, "street")
    truth = simulate_truth(world, 15.0, 50.0, 8)
    ap = FakeAutopilot(truth, world.origin, gimbal_report="servo_joints", gps_denied_windows_s=[(0.0, 100.0)])
    try:
        assert ap.mnt1_type == 1
        gps = mavlink.MAVLink_gps_input_message(0, 1, 0, 0, 0, 3, -353600000, 1491600000, 584.0, 0.8, 0.8,
                                                0.0, 0.0, 0.0, 0.2, 0.7, 1.0, 12, 0)
        ap._handle(_wire(gps), ("127.0.0.1", 9))
        assert ap.gps_input_dropped == 1 and ap.gps_input_last is None  # gps_id 1: dropped
        assert ap.ekf_flags(0.0) == EkfSources.FLAGS_NOT_USING  # receiver denied, feed not yet used
        gps.gps_id = 0
        for k in range(110):
            ap.t_s = k * 0.1
            ap._handle(_wire(gps), ("127.0.0.1", 9))
        assert ap.gps_echo().fix_type == 3 and ap.gps_echo().lat == -353600000
        assert ap.ekf.gps_using and ap.ekf_flags(ap.t_s) == EkfSources.FLAGS_USING
    finally:
        ap.close()
