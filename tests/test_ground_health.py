"""The ground process's signed partner link and health reporting: the signing key files checked at
start, ``scenefix-ground keygen``, unsigned / foreign CAMERA_TRACKING_GEO_STATUS dropped over real
UDP when the link is signed, and the health status (fix source, accuracy, reason) as
NAMED_VALUE_FLOAT / STATUSTEXT towards the autopilot (the closed-loop check is in
``tests/test_ground_loop.py``)."""

from __future__ import annotations

import math
import os
import stat

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from ground.app import GroundApp  # noqa: E402
from ground.cli import main as ground_main  # noqa: E402
from ground.config import load_ground_config  # noqa: E402
from shared.mavlink.link import MavLink, SimClock  # noqa: E402
from shared.mavlink.signing import generate_key, load_key  # noqa: E402
from shared.process.config import ConfigError  # noqa: E402
from sitl.closed_loop import free_udp_port  # noqa: E402
from sitl.fake_rover import FakeRover  # noqa: E402


class _NoFrames:
    connected = True

    def read(self, timeout_s):
        return None

    def close(self):
        pass


def test_key_files_are_checked_at_start(tmp_path):
    good = tmp_path / "link.key"
    generate_key(good)
    for section in ("autopilot", "partner"):
        cfg = load_ground_config(None, [f'{section}.signing_key_file="{good}"',
                                        'partner.connection="udpin:127.0.0.1:0"', "vehicle.ground_alt_amsl_m=10.0"])
        assert getattr(cfg, section).signing_key_file == str(good)
        with pytest.raises(ConfigError, match=f"{section}: signing key .*No such file"):
            load_ground_config(None, [f'{section}.signing_key_file="{tmp_path / "missing.key"}"'])
    loose = tmp_path / "loose.key"
    loose.write_text(load_key(good).hex() + "\n")
    loose.chmod(0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        load_ground_config(None, [f'partner.signing_key_file="{loose}"'])
    bad = tmp_path / "bad.key"
    bad.write_text("not a key\n")
    bad.chmod(0o600)
    with pytest.raises(ConfigError, match="hex"):
        load_ground_config(None, [f'partner.signing_key_file="{bad}"'])


def test_keygen_writes_a_private_key_and_never_overwrites(tmp_path, capsys):
    path = tmp_path / "uav_link.key"
    assert ground_main(["keygen", str(path)]) == 0
    key = load_key(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and len(key) == 32
    assert key.hex() not in capsys.readouterr().out  # only the fingerprint is printed
    assert ground_main(["keygen", str(path)]) == 2
    assert load_key(path) == key


def _geo_status_fields():
    from companion.output import camera_tracking_geo_status_fields

    return camera_tracking_geo_status_fields(32.06, 118.79, 10.0, np.diag([1.0, 1.0]), (2.0, 0.5, 0.0), 55.0,
                                             coasting=False)


def test_signed_partner_link_drops_unsigned_and_foreign_fixes_over_udp(tmp_path):
    key_file = tmp_path / "uav_link.key"
    generate_key(key_file)
    key = load_key(key_file)
    rover = FakeRover()
    port = free_udp_port()
    clock = SimClock(t0_unix_s=1_800_000_000.0, t0_monotonic_s=0.0)
    cfg = load_ground_config(None, [f'autopilot.connection="udpout:127.0.0.1:{rover.port}"', 'camera.source="external"',
                                    f'partner.connection="udpin:127.0.0.1:{port}"', "partner.uav_sysid=1",
                                    f'partner.signing_key_file="{key_file}"', "vehicle.ground_alt_amsl_m=10.0"])
    app = GroundApp(cfg, clock, _NoFrames())
    spoof = MavLink(f"udpout:127.0.0.1:{port}", 1, 1, clock)  # the right sysid, no key
    stranger = MavLink(f"udpout:127.0.0.1:{port}", 7, 1, clock, signing_key=key)  # the key, not our UAV
    uav = MavLink(f"udpout:127.0.0.1:{port}", 1, 1, clock, signing_key=key, signing_link_id=1)
    try:
        assert app.partner_link.signing and app.partner_link.allowed_sysids == frozenset({1})
        fields = _geo_status_fields()

        def exchange(sender, n):
            for _ in range(n):
                sender.send("CAMERA_TRACKING_GEO_STATUS", **fields)
                clock.advance(0.3)
                for _ in range(50):  # until the datagram has been read (no timing assumed)
                    before = app.counts["uav_fixes_received"] + sum(app.partner_link.rejected.values())
                    app.step()
                    if app.counts["uav_fixes_received"] + sum(app.partner_link.rejected.values()) > before:
                        break

        exchange(spoof, 3)
        assert app.counts["uav_fixes_received"] == 0 and app.partner_link.rejected["unsigned"] == 3
        exchange(stranger, 2)
        assert app.counts["uav_fixes_received"] == 0 and app.partner_link.rejected["foreign_sysid"] == 2
        exchange(uav, 2)
        assert app.counts["uav_fixes_received"] == 2
        snap = app.health_snapshot(clock.monotonic_s())
        assert snap.dropped >= 5  # the spoofs show in the health counters
    finally:
        for link in (spoof, stranger, uav):
            link.close()
        app.close()
        rover.close()


def _app_on_a_fake_rover():
    """(fake rover, clock, ground process on it with no camera frames): the health tests' set-up."""
    rover = FakeRover()
    clock = SimClock(t0_unix_s=1_800_000_000.0, t0_monotonic_s=0.0)
    cfg = load_ground_config(None, [f'autopilot.connection="udpout:127.0.0.1:{rover.port}"', 'camera.source="external"',
                                    "vehicle.ground_alt_amsl_m=10.0"])
    return rover, clock, GroundApp(cfg, clock, _NoFrames())


def test_health_snapshot_names_the_source_and_why_it_is_degraded():
    rover, clock, app = _app_on_a_fake_rover()
    try:
        snap = app.health_snapshot(0.0)
        assert snap.source == "none" and snap.sigma_h_m is None and snap.reason
        for _ in range(30):
            app.step()
            clock.advance(0.1)
        nvf = [m for m in _drain(rover, clock) if m]
        assert nvf, "no NAMED_VALUE_FLOAT reached the rover"
        assert all(math.isfinite(m["value"]) for m in nvf)
        assert {m["name"] for m in nvf} >= {"SF_SRC", "SF_SIGH", "SF_AGE", "SF_APAGE", "SF_DROP"}
    finally:
        app.close()
        rover.close()


def test_the_status_line_carries_the_heading_and_its_sigma_once_initialised():
    """A coast drifts with the heading the vehicle drives off with (sitl/README.md, the pair runs): the 1 Hz
    status line says the EKF's heading and its sigma, nothing before the filter starts."""
    from shared.process.health import status_line

    rover, clock, app = _app_on_a_fake_rover()
    try:
        assert "hdg" not in app.health_snapshot(0.0).counters
        app.estimator.fusion.initialise(np.array([3.0, 4.0]), 0.5, math.radians(-30.0), math.radians(6.0), 0.0,
                                        "the test")
        line = status_line(app.health_snapshot(0.0))
        assert " hdg=330.0deg " in line and " hdg_sd=6.0deg " in line, line
    finally:
        app.close()
        rover.close()


def _drain(rover, clock):
    for _ in range(20):
        rover.step(clock.monotonic_s())
    return rover.received["NAMED_VALUE_FLOAT"]
