"""The companion's strict configuration and its command line: the example loads, unknown keys and
bad values are refused at start-up with the key named, ``--check-config`` prints the effective
configuration, and the Eq. 16 tools still work."""

import math
from pathlib import Path

import pytest

from companion import cli
from companion.config import CompanionConfig, load_companion_config
from shared.process.config import ConfigError

EXAMPLE = Path(__file__).resolve().parents[1] / "companion" / "uav.example.toml"


def test_example_config_loads_and_equals_the_defaults():
    cfg = load_companion_config(EXAMPLE)
    assert cfg == CompanionConfig()
    assert cfg.gimbal.limits.rate_max_rad_s == pytest.approx(math.radians(30.0))
    assert cfg.camera.intrinsics.fx_px == pytest.approx(640 / math.tan(math.radians(35.0)))
    assert cfg.streams.rates_hz()["GIMBAL_DEVICE_ATTITUDE_STATUS"] == 20.0


@pytest.mark.parametrize("override, words", [
    ("gimbal.setpoint_rate_hz=10", "setpoint_rate_hz"),
    ("gimbal.setpoint_rate_hz=60", "setpoint_rate_hz"),
    ("gimbal.model='gyro'", "model"),
    ("output.mode='gps'", "mode"),
    ("output.rate_hz=1", "rate_hz"),
    ("autopilot.source_system=0", "sysid"),
    ("gimbal.backend='mavros'", "backend"),
    ("autopilot.backend='mavsdk'", "backend"),
    (["gimbal.backend='mavsdk'", "gimbal.mavsdk_component=191"], "mavsdk_component"),
    (["gimbal.backend='mavsdk'", "gimbal.setpoint_message='set_pitchyaw'"], "mavsdk backend"),
    ("partner.sysid=1", "partner.sysid"),
    ("streams.attitude_hz=0", "attitude_hz"),
    ("tracker.kp_per_s=-1", "kp_per_s"),
    ("camera.hfov_deg=200", "hfov_deg"),
    ("fallback.role='whoever'", "role"),
    ("streams.gps2_raw_hz=0", "GPS2_RAW stream"),
    ("fallback.own_fix_message='GPS_RAW_INT'", "fallback.own_fix_message = 'GPS2_RAW'"),
    ("fallback.echo_tolerance_m=50", "echo_tolerance_m"),
    ("height.max_disagreement_m=0", "max_disagreement_m"),
    ("fallback.own_fix_message='GPS3'", "own_fix_message"),
    ("gimbal.rate_max_deg_s='fast'", "rate_max_deg_s"),
    ("gimbal.bogus=1", "bogus"),
    ("nosuchsection.x=1", "nosuchsection"),
])
def test_bad_values_and_unknown_keys_are_refused(override, words):
    with pytest.raises(ConfigError, match=words.replace(".", r"\.")):
        load_companion_config(EXAMPLE, override if isinstance(override, list) else [override])


def test_unknown_key_in_a_file_is_refused_naming_it(tmp_path):
    f = tmp_path / "uav.toml"
    f.write_text(EXAMPLE.read_text() + "\n[gimbal.extra]\nx = 1\n")
    with pytest.raises(ConfigError, match="extra"):
        load_companion_config(f)
    f.write_text("[gimbal]\npitch_min_deg = 10.0\npitch_max_deg = 0.0\n")
    with pytest.raises(ConfigError, match="pitch_min_deg"):
        load_companion_config(f)


def test_cli_refuses_bad_config_and_checks_a_good_one(capsys, tmp_path):
    assert cli.main(["--config", str(EXAMPLE), "--check-config"]) == 0
    out = capsys.readouterr().out
    assert "gimbal.setpoint_rate_hz = 25.0" in out and "output.mode = 'gps_input'" in out
    assert cli.main(["run", "--config", str(EXAMPLE), "--set", "gimbal.setpoint_rate_hz=5", "--check-config"]) == 2
    assert "setpoint_rate_hz" in capsys.readouterr().err
    assert cli.main(["--config", str(tmp_path / "missing.toml")]) == 2
    assert cli.main([]) == 2  # neither --config nor a tool


def test_eq16_tools_are_kept(capsys):
    assert cli.main(["geolocate", "--uav-lat-deg", "-35.3632", "--uav-lon-deg", "149.1652", "--uav-alt-m", "634",
                     "--ground-alt-m", "584", "--gimbal-yaw-deg", "90", "--gimbal-pitch-deg", "-45", "--json"]) == 0
    assert '"target_lon_deg"' in capsys.readouterr().out
    assert cli.main(["locate-uav", "--target-lat-deg", "-35.3632", "--target-lon-deg", "149.1652", "--uav-alt-m",
                     "634", "--ground-alt-m", "584", "--gimbal-yaw-deg", "90", "--gimbal-pitch-deg", "10"]) == 3
