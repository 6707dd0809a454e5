"""MAVLink 2 signing on a real UDP link: keys, signed traffic, and every kind of spoof rejected."""

from __future__ import annotations

import logging
import os
import socket
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from shared.mavlink.link import MavLink, SimClock  # noqa: E402
from shared.mavlink.signing import SigningKeyError, generate_key, key_id, load_key, signing_timestamp  # noqa: E402
from sitl.net import free_udp_port

KEY = bytes(range(1, 33))


def _drain(link: MavLink, wait_s: float = 0.3) -> list:
    out, t_end = [], time.monotonic() + wait_s
    while time.monotonic() < t_end:
        out += link.poll()
        time.sleep(0.01)
    return out


def _packet(sysid: int, key: bytes | None, timestamp: int | None = None, text: bytes = b"hello") -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=191)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 3
        mav.signing.timestamp = timestamp if timestamp is not None else signing_timestamp(time.time())
    return mavlink.MAVLink_statustext_message(6, text, 0, 0).pack(mav)


def test_key_files(tmp_path):
    path = tmp_path / "partner.key"
    kid = generate_key(path)
    assert (path.stat().st_mode & 0o777) == 0o600
    key = load_key(path)
    assert len(key) == 32 and key_id(key) == kid
    with pytest.raises(SigningKeyError, match="already exists"):
        generate_key(path)
    path.chmod(0o644)
    with pytest.raises(SigningKeyError, match="chmod 600"):
        load_key(path)
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    raw.chmod(0o600)
    assert load_key(raw) == KEY
    bad = tmp_path / "bad.key"
    bad.write_text("abc\n")
    bad.chmod(0o600)
    with pytest.raises(SigningKeyError, match="64 hex"):
        load_key(bad)
    with pytest.raises(SigningKeyError, match="No such file"):
        load_key(tmp_path / "missing.key")


def test_signed_link_accepts_its_partner_and_rejects_spoofs(caplog):
    caplog.set_level(logging.DEBUG)
    caplog.set_level(logging.DEBUG, logger="shared.mavlink.link")
    port = free_udp_port()
    rx = MavLink(f"udpin:127.0.0.1:{port}", 1, 191, signing_key=KEY, allowed_sysids={2})
    good = MavLink(f"udpout:127.0.0.1:{port}", 2, 191, signing_key=KEY)
    try:
        assert KEY.hex() not in caplog.text and key_id(KEY) in caplog.text  # fingerprint only, never the key
        good.send("STATUSTEXT", severity=6, text=b"partner", id=0, chunk_seq=0)
        got = _drain(rx)
        assert [m.get_type() for m in got] == ["STATUSTEXT"]
        assert rx.mav.signing.goodsig_count == 1

        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        dst = ("127.0.0.1", port)
        raw.sendto(_packet(2, None), dst)  # unsigned
        raw.sendto(_packet(2, bytes(32)), dst)  # signed with the wrong key
        old = _packet(2, KEY, timestamp=signing_timestamp(time.time()) - 10_000_000)  # 100 s old, new stream
        raw.sendto(old, dst)
        fresh = _packet(2, KEY, text=b"fresh")
        raw.sendto(fresh, dst)
        raw.sendto(fresh, dst)  # the same signed bytes again: a replay
        raw.sendto(_packet(9, KEY, text=b"stranger"), dst)  # correctly signed but not our partner
        got = _drain(rx)
        raw.close()
        assert [m.text for m in got] == ["fresh"]
        assert rx.rejected["unsigned"] == 1
        assert rx.rejected["bad_signature"] == 1
        assert rx.rejected["replayed"] == 2  # the stale new stream and the repeated packet
        assert rx.rejected["foreign_sysid"] == 1
        assert rx.received["BAD_DATA"] == 0  # policy rejects are not counted as corruption
    finally:
        rx.close()
        good.close()


def test_unsigned_link_is_unchanged_and_signing_timestamp_follows_the_clock():
    port = free_udp_port()
    rx = MavLink(f"udpin:127.0.0.1:{port}", 1, 191)
    tx = MavLink(f"udpout:127.0.0.1:{port}", 2, 191, clock=SimClock(t0_unix_s=1_800_000_000.0), signing_key=KEY)
    try:
        assert tx.mav.signing.timestamp == signing_timestamp(1_800_000_000.0)
        tx.send("STATUSTEXT", severity=6, text=b"signed", id=0, chunk_seq=0)
        assert [m.get_type() for m in _drain(rx)] == ["STATUSTEXT"]  # a receiver without a key still reads it
    finally:
        rx.close()
        tx.close()
    with pytest.raises(ValueError, match="32 bytes"):
        MavLink("udpin:127.0.0.1:0", 1, 191, signing_key=b"short")


def test_companion_config_checks_the_key_file_and_its_partner_link_drops_unsigned(tmp_path):
    from companion.config import CompanionConfig
    from shared.process.config import ConfigError, load_config
    from sitl.assets import WorldAssets
    from sitl.closed_loop import start_closed_loop
    from sitl.trajectory import simulate_truth
    from sitl.world import generate_world

    key = tmp_path / "partner.key"
    generate_key(key)
    key.chmod(0o640)
    with pytest.raises(ConfigError, match="chmod 600"):
        load_config(CompanionConfig, None, [f'partner.signing_key_file="{key}"'])
    key.chmod(0o600)
    world = generate_world(0, "street")
    truth = simulate_truth(world, 20.0, 50.0, 0)
    run = start_closed_loop(world, truth, WorldAssets(world), overrides=[f'partner.signing_key_file="{key}"'])
    try:
        run.run_until(3.0)
        link = run.app.partner_link
        assert link.signing and link.rejected["unsigned"] >= 20  # the emulated ground unit does not sign
        assert run.app.inputs.get("FOLLOW_TARGET") is None
    finally:
        run.close()
