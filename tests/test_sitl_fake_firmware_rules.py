"""Issue #21 item 5: what the real firmware does, in our fake autopilot (sitl/fake_autopilot.py).
Each test names the ArduPilot 4.7 SITL measurement it reproduces and where it is written down:
``../shared/tools/ardupilot-sitl/README.md`` ("SITL README"), ``../shared/docs/MAVLINK.md``
("MAVLINK.md") or ``sitl/README.md`` (the ArduRover runs of ``scenefix-sitl ardupilot``)."""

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
    once its biases are learned" (30 s pre-roll); SITL README / MAVLINK.md: an ideal stream from a
    cold boot was used after ~31 s (flags 167 -> 831)."""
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


def test_2d_fixes_are_ignored_and_restart_the_count():
    """SITL README / MAVLINK.md: "A stream of fix_type 2 is never used, whatever its rate and
    accuracy; short 3-D windows (~10 s) are not enough" (issue #21: 0 of 972 at fix_type 3, never
    accepted; two 3-D windows of 10.5 s and 10.8 s, not taken)."""
    ekf = EkfSources()
    _stream(ekf, 0.0, 60.0, fix=2)
    assert not ekf.gps_using and ekf.gps_ignored_2d == 600
    # 3-D windows shorter than the delay, separated by 2-D fixes: never used
    ekf = EkfSources(gps_accept_delay_s=11.0)
    for w in range(3):
        _stream(ekf, 20.0 * w, 20.0 * w + 10.8)
        _stream(ekf, 20.0 * w + 10.8, 20.0 * w + 20.0, fix=2)
    assert ekf.gps_accepted_at_s is None
    # once used, a 2-D fix stops the use
    ekf = EkfSources()
    _stream(ekf, 0.0, 12.0)
    assert ekf.gps_using
    _stream(ekf, 12.0, 13.0, fix=2)
    assert not ekf.gps_using


def test_alignment_checks_refuse_a_dishonest_or_weak_stream():
    """MAVLINK.md: "a stream with horiz_accuracy = 20 m showed up in GPS_RAW_INT and even in
    GLOBAL_POSITION_INT, but the EKF never used it" (EKF3 checks: accuracy <= 5 m, HDOP <= 2.5,
    >= 6 satellites)."""
    for kw in ({"hacc": 20.0}, {"hdop": 8.7}, {"sats": 4}):
        ekf = EkfSources()
        _stream(ekf, 0.0, 40.0, **kw)
        assert not ekf.gps_using, kw


def test_a_gap_of_the_driver_timeout_stops_the_use():
    """MAVLINK.md / the fake's GPS_RAW_INT echo: no GPS_INPUT for 4 s -> the instance reports
    NO_GPS; the EKF then has no GPS."""
    ekf = EkfSources()
    _stream(ekf, 0.0, 12.0)
    assert ekf.gps_using
    ekf.step(15.0)
    assert ekf.gps_using
    ekf.step(16.2)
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
