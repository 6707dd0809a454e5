"""The fake autopilots against the real ArduPilot 4.7 firmware, on the same hand-made GPS_INPUT
stream (issue #21: "what the real firmware says, in our fakes").

The recordings (``tests/data/ardupilot47_gps_input_*.tlog.gz``, made by
``tests/data/make_ardupilot_rules_recordings.py`` with :func:`sitl.ardupilot.run_gps_input_probe`:
the SITL vehicle standing still in JSON lock-step, fed on serial 1) hold what we sent and what the
firmware reported: EKF_STATUS_REPORT at 10 Hz, GPS_RAW_INT at 5 Hz, STATUSTEXT. The same GPS_INPUT
messages, at the same times since boot, go over real UDP into :class:`sitl.fake_rover.FakeRover`
(booted when the recording's firmware booted: :func:`firmware_boot_s`), and what it reports must be
what ArduRover reported: the same EKF flag sequence (1024,
0, 167, 831, 37, ...), each change of "uses our GPS" within 0.2 s, GPS_RAW_INT's fix type and echoed
fields, and the same status texts. The ArduCopter recording checks the rules the fake ArduCopter
(:class:`sitl.fake_autopilot.FakeAutopilot`) shares (:mod:`sitl.firmware_rules`). With the SITL
binaries present, the rover probe also runs live (about 13 s of wall time) and the fake is compared
with what the firmware does today.
"""

from __future__ import annotations

import gzip
import os
import shutil
import socket
from dataclasses import dataclass, field
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from sitl.ardupilot import ekf_accepts, find_ardupilot_bin  # noqa: E402
from sitl.evaluate import read_tlog  # noqa: E402
from sitl.fake_rover import FakeRover  # noqa: E402
from sitl.firmware_rules import EkfSources, MavlinkGps  # noqa: E402
from sitl.telemetry import EPOCH_UNIX_US  # noqa: E402

DATA = Path(__file__).resolve().parent / "data"
TEXTS = ("GPS 1: detected MAV", "EKF3 IMU0 origin set", "EKF3 IMU0 is using GPS", "AHRS: DCM active",
         "AHRS: EKF3 active")
"""The firmware's status texts the fake rover says too (its boot messages up to "GPS 1: specified as MAV"
and its "AHRS: DCM active" at 2.9 s are not faked)."""
ACCEPT_TOL_S = 0.2
BOOT_TOL_S = 0.5


@dataclass
class Behaviour:
    """What an autopilot reported, as ``(t_s since boot, ...)``."""

    sent: list = field(default_factory=list)  # (t, GPS_INPUT fields): what it was fed
    ekf: list = field(default_factory=list)  # (t, flags)
    raw: list = field(default_factory=list)  # (t, GPS_RAW_INT fields)
    texts: list = field(default_factory=list)  # (t, text)


def load_recording(path: Path, tmp_path: Path) -> Behaviour:
    if path.suffix == ".gz":
        plain = tmp_path / path.stem
        with gzip.open(path) as src, plain.open("wb") as dst:
            shutil.copyfileobj(src, dst)
        path = plain
    b = Behaviour()
    for t, kind, f in read_tlog(path, EPOCH_UNIX_US, ("GPS_INPUT", "EKF_STATUS_REPORT", "GPS_RAW_INT", "STATUSTEXT")):
        {"GPS_INPUT": b.sent, "EKF_STATUS_REPORT": b.ekf, "GPS_RAW_INT": b.raw}.get(kind, b.texts).append(
            (t, f["text"] if kind == "STATUSTEXT" else (f["flags"] if kind == "EKF_STATUS_REPORT" else f)))
    assert b.sent and b.ekf and b.raw, f"{path}: not a probe recording"
    return b


def _gps_input(fields: dict):
    return mavlink.MAVLink_gps_input_message(**{k: v for k, v in fields.items() if k != "mavpackettype"})


def firmware_boot_s(rec: Behaviour) -> float:
    """When the recorded firmware booted, on the recording's clock: its "GPS 1: specified as MAV"
    less the 2.9 s it comes after the boot. The boot is not at the clock's 0 to the step: in lock-step
    its whole sequence ("Calibrating barometer", "GPS 1: specified as MAV", the EKF's start and
    alignment, the 43 s of gyro biases) came 1.0 s earlier in 7 of 23 live probes (at 1.9 s, not
    2.9 s; the clock's 0 is SITL's first physics frame). The recordings: 0.0-0.02 s."""
    t_spec = next((t for t, s in rec.texts if s == "GPS 1: specified as MAV"), None)
    assert t_spec is not None, "the recording has no 'GPS 1: specified as MAV': its boot is unknown"
    return t_spec - MavlinkGps.DRIVER_START_AFTER_BOOT_S


def fake_rover_on(rec: Behaviour, **kwargs) -> Behaviour:
    """The fake ArduRover (``kwargs`` to it) booted when the recorded firmware booted
    (:func:`firmware_boot_s`), fed ``rec.sent`` over real UDP at the recorded times (a 0.01 s clock),
    its flags and GPS_RAW_INT sampled at the recording's report times, its STATUSTEXT off the wire."""
    rover = FakeRover(booted_at_s=firmware_boot_s(rec), rtc_set_at_s=None, **kwargs)
    feed = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    feed.bind(("127.0.0.1", 0))
    feed.setblocking(False)
    enc = mavlink.MAVLink(None, srcSystem=2, srcComponent=191)
    parser = mavlink.MAVLink(None)
    out = Behaviour(sent=rec.sent)
    ekf_times, raw_times = [t for t, _ in rec.ekf], [t for t, _ in rec.raw]
    i_sent = i_ekf = i_raw = 0
    t_end = max(ekf_times[-1], raw_times[-1]) + 0.01
    try:
        k = 0
        while (t := round(k * 0.01, 6)) <= t_end:
            k += 1
            while i_sent < len(rec.sent) and rec.sent[i_sent][0] <= t + 1e-9:
                feed.sendto(_gps_input(rec.sent[i_sent][1]).pack(enc), ("127.0.0.1", rover.port))
                i_sent += 1
            rover.step(t)
            while True:
                try:
                    data = feed.recv(65535)
                except BlockingIOError:
                    break
                for m in parser.parse_buffer(data) or []:
                    if m.get_type() == "STATUSTEXT":
                        out.texts.append((t, m.text))
            while i_ekf < len(ekf_times) and ekf_times[i_ekf] <= t + 1e-9:
                out.ekf.append((ekf_times[i_ekf], rover.ekf_flags()))
                i_ekf += 1
            while i_raw < len(raw_times) and raw_times[i_raw] <= t + 1e-9:
                out.raw.append((raw_times[i_raw], rover.gps.gps_raw_int(t, 0).to_dict()))
                i_raw += 1
    finally:
        rover.close()
        feed.close()
    return out


def rules_on(rec: Behaviour) -> Behaviour:
    """The shared rules alone (:class:`MavlinkGps` + :class:`EkfSources`, booted when the recorded
    firmware booted) on ``rec.sent``."""
    gps, ekf = MavlinkGps(booted_at_s=firmware_boot_s(rec)), EkfSources(booted_at_s=firmware_boot_s(rec))
    out = Behaviour(sent=rec.sent)
    events = sorted([(t, 0, f) for t, f in rec.sent] + [(t, 1, None) for t, _ in rec.ekf] +
                    [(t, 2, None) for t, _ in rec.raw], key=lambda e: (e[0], e[1]))
    for t, what, f in events:
        ekf.step(t)
        if what == 0 and gps.take(t, f):
            ekf.on_gps_input(t, f)
        elif what == 1:
            out.ekf.append((t, ekf.flags(t)))
        elif what == 2:
            out.raw.append((t, gps.gps_raw_int(t, 0).to_dict()))
    return out


def changes(series, key=lambda v: v):
    out, prev = [], object()
    for t, v in series:
        if key(v) != prev:
            out.append((t, key(v)))
            prev = key(v)
    return out


def assert_same_behaviour(real: Behaviour, fake: Behaviour, texts: bool = True) -> dict:
    # EKF_STATUS_REPORT: the same sequence of flag values; "uses our GPS" changing at the same reports
    real_flags, fake_flags = changes(real.ekf), changes(fake.ekf)
    assert [v for _, v in fake_flags] == [v for _, v in real_flags], (real_flags, fake_flags)
    for (tr, v), (tf, _) in zip(real_flags, fake_flags, strict=True):
        assert abs(tf - tr) <= (ACCEPT_TOL_S if v in (831, 37) else BOOT_TOL_S), (v, tr, tf)
    real_use, fake_use = changes(real.ekf, ekf_accepts), changes(fake.ekf, ekf_accepts)
    assert len(real_use) == len(fake_use)
    for (tr, _), (tf, _) in zip(real_use, fake_use, strict=True):
        assert abs(tf - tr) <= ACCEPT_TOL_S, (real_use, fake_use)
    # GPS_RAW_INT: the echo of what GPS1 took, NO_FIX before and after
    real_fix, fake_fix = changes(real.raw, lambda f: f["fix_type"]), changes(fake.raw, lambda f: f["fix_type"])
    assert [v for _, v in fake_fix] == [v for _, v in real_fix], (real_fix, fake_fix)
    for (tr, _), (tf, _) in zip(real_fix, fake_fix, strict=True):
        assert abs(tf - tr) <= 0.25, (real_fix, fake_fix)
    keys = ("fix_type", "lat", "lon", "alt", "eph", "epv", "vel", "satellites_visible", "h_acc", "v_acc", "vel_acc")
    near_change = [t for t, _ in changes(real.raw, lambda f: tuple(f[k] for k in keys))]
    compared = 0
    for (t, fr), (_, ff) in zip(real.raw, fake.raw, strict=True):
        if all(abs(t - tc) > 0.3 for tc in near_change):
            assert {k: ff[k] for k in keys} == {k: fr[k] for k in keys}, t
            compared += 1
    assert compared > 0.8 * len(real.raw)
    if texts:  # each of the fake's texts where the firmware said it, as often
        for text in TEXTS:
            tr = [t for t, s in real.texts if s == text and t > firmware_boot_s(real) + 2.92]  # after "GPS 1: ..."
            tf = [t for t, s in fake.texts if s == text]
            assert len(tf) == len(tr) and all(abs(a - b) <= ACCEPT_TOL_S for a, b in zip(tr, tf, strict=True)), \
                (text, tr, tf)
    return {"flags": real_flags, "fake_flags": fake_flags, "compared_raw": compared}


RECORDINGS = {name: DATA / f"ardupilot47_gps_input_{name}.tlog.gz" for name in ("rules_rover", "cold_rover")}


@pytest.mark.parametrize("name", sorted(RECORDINGS))
def test_fake_rover_reports_what_the_recorded_ardurover_reported(name, tmp_path):
    """The rules recording: 12 s of gps_id 1 (dropped: GPS_RAW_INT stays NO_FIX), 14 s each of a
    2-D fix, horiz_accuracy 20 m, hdop 3.0, 4 satellites (never used), a good 4 Hz stream (used
    10.1 s after it began: flags 167 -> 831 at 108.2 s), a 2-D fix for 5 s (kept), for 10 s (lost
    7.1 s after the last 3-D fix: 37), horiz_accuracy 20 m once used (kept), 10 s of nothing (GPS_RAW_INT
    NO_FIX 4.1 s, flags 37 7.1 s after the last), and each time back at once (831 at the first 3-D
    fix). The cold-boot recording: a good stream from boot is used only at 43.0 s (the gyro biases),
    though its origin was set at 15.0 s."""
    real = load_recording(RECORDINGS[name], tmp_path)
    fake = fake_rover_on(real)
    seen = assert_same_behaviour(real, fake)
    expected = [1024, 0, 167, 831, 37, 831, 37, 831] if name == "rules_rover" else [1024, 0, 167, 831]
    assert [v for _, v in seen["flags"]] == expected
    first_use = next(t for t, v in seen["flags"] if v == 831)
    assert first_use == pytest.approx(108.2 if name == "rules_rover" else 43.0, abs=0.15)


def test_fake_rover_with_external_navigation_as_its_source_never_uses_gps_input(tmp_path):
    """ArduRover with EK3_SRC1_POSXY 6 (external navigation) and EK3_SRC1_VELXY 0, a good GPS_INPUT
    stream from boot: "GPS 1: detected MAV" at 2.9 s, "EKF3 IMU0 origin set" at 15.0 s, and never
    "is using GPS" (flags 167 to the end at 60 s). The fake rover set up the same way says the same;
    set up as gps-input.parm (the default) it would take the stream at 43 s."""
    real = load_recording(DATA / "ardupilot47_gps_input_extnav_rover.tlog.gz", tmp_path)
    seen = assert_same_behaviour(real, fake_rover_on(real, ek3_src1_posxy=6))
    assert [v for _, v in seen["flags"]] == [1024, 0, 167]
    assert [v for _, v in changes(fake_rover_on(real).ekf)] == [1024, 0, 167, 831]


def test_the_old_fake_rules_do_not_match_the_recording(tmp_path):
    """The comparison can fail: the rules the fakes had before this measurement (a 2-D fix or a
    failing accuracy check ends the use at once, a 4 s gap too, no gyro-bias wait) give another
    flag sequence than the firmware's."""
    real = load_recording(RECORDINGS["rules_rover"], tmp_path)

    class OldRules(EkfSources):
        GPS_LOST_S = 0.0  # "a 2-D fix is not used" -> use ends at the first one

    gps, ekf = MavlinkGps(booted_at_s=firmware_boot_s(real)), OldRules(booted_at_s=firmware_boot_s(real))
    fake = Behaviour(sent=real.sent)
    for t, f in real.sent:
        if gps.take(t, f):
            ekf.on_gps_input(t, f)
        fake.ekf.append((t, ekf.flags(t)))
    with pytest.raises(AssertionError):
        assert_same_behaviour(real, fake, texts=False)


def test_the_shared_rules_report_what_the_recorded_arducopter_reported(tmp_path):
    """ArduCopter 4.7 on the same rules probe: the same times as ArduRover to 0.1 s (used at 108.1 s,
    lost at 142.0 and 182.0 s, back at 145.1 and 185.1 s), so the fake ArduCopter takes the same
    rules (its status texts differ: "EKF variance", no "AHRS: EKF3 active"; not compared)."""
    real = load_recording(DATA / "ardupilot47_gps_input_rules_copter.tlog.gz", tmp_path)
    seen = assert_same_behaviour(real, rules_on(real), texts=False)
    assert [v for _, v in seen["flags"]] == [1024, 0, 167, 831, 37, 831, 37, 831]


BIN = find_ardupilot_bin()


@pytest.mark.skipif(BIN is None, reason="ArduPilot SITL binaries not found (../shared/tools/ardupilot-sitl/bin or "
                                        "$SCENEFIX_ARDUPILOT_BIN): the live firmware comparison needs them")
def test_fake_rover_matches_the_live_ardurover_firmware(tmp_path):
    """The rules probe on the real ArduRover binary now (about 13 s of wall time at speedup 20,
    lock-step), then the same comparison: the fake must still be what the firmware is."""
    from sitl.ardupilot import RULES_PROBE, run_gps_input_probe

    tlog = tmp_path / "probe.tlog"
    summary = run_gps_input_probe(tlog, RULES_PROBE, BIN, vehicle="rover")
    real = load_recording(tlog, tmp_path)
    assert_same_behaviour(real, fake_rover_on(real))
    # what the real rover streams unasked on the port the ground process is wired to: the fake's 1 Hz
    for kind in ("HEARTBEAT", "SYSTEM_TIME", "EKF_STATUS_REPORT", "GPS_RAW_INT"):
        assert 0.8 <= summary["serial1_rates_hz"].get(kind, 0.0) <= 1.2, summary["serial1_rates_hz"]
