"""Strict config: unknown keys, wrong types and bad values refused with the key named."""

from dataclasses import dataclass, field
from enum import Enum

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.process.config import ConfigError, describe_config, load_config, parse_override


class Output(str, Enum):
    GPS_INPUT = "gps_input"
    VISION = "vision_position_estimate"


@dataclass(frozen=True)
class Link:
    connection: str = "udp:127.0.0.1:14550"
    sysid: int = 245
    signing_key_file: str | None = None

    def __post_init__(self):
        if not 1 <= self.sysid <= 255:
            raise ValueError(f"sysid must be 1..255, got {self.sysid}")


@dataclass(frozen=True)
class Cfg:
    rate_hz: float = 10.0
    output: Output = Output.GPS_INPUT
    link: Link = field(default_factory=Link)
    names: tuple[str, ...] = ("a",)


def test_defaults_file_and_overrides(tmp_path):
    assert load_config(Cfg) == Cfg()
    f = tmp_path / "c.toml"
    f.write_text('rate_hz = 20\noutput = "vision_position_estimate"\n[link]\nconnection = "/dev/ttyACM0,921600"\n')
    cfg = load_config(Cfg, f, ["link.sysid=12", "names=['x', 'y']"])
    assert cfg.rate_hz == 20.0 and cfg.output is Output.VISION and cfg.link.sysid == 12
    assert cfg.link.connection == "/dev/ttyACM0,921600" and cfg.names == ("x", "y")
    assert "link.connection = '/dev/ttyACM0,921600'" in describe_config(cfg)


@pytest.mark.parametrize("text, message", [
    ("rate_hzz = 1", "unknown key(s) rate_hzz"),
    ("[link]\nport = 1", r"unknown key(s) port in [link]"),
    ('rate_hz = "fast"', "rate_hz: expected a number"),
    ("rate_hz = nan", "must be finite"),
    ('output = "mavros"', "output: invalid Output"),
    ("[link]\nsysid = 300", "sysid must be 1..255"),
    ("[link]\nsysid = true", "expected an integer"),
    ("link = 3", "expected a table"),
    ("rate_hz = = 1", "not valid TOML"),
])
def test_bad_configs_refused_with_the_key_named(tmp_path, text, message):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(Cfg, f)
    assert message in str(exc.value) and str(f) in str(exc.value)


def test_missing_file_and_bad_override(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(Cfg, tmp_path / "none.toml")
    with pytest.raises(ConfigError, match="section.key=value"):
        load_config(Cfg, None, ["rate_hz"])
    assert parse_override("link.connection=udp:1.2.3.4:5") == (["link", "connection"], "udp:1.2.3.4:5")


def test_secrets_are_masked():
    cfg = load_config(Cfg, None, ["link.signing_key_file=/etc/scenefix/key"])
    assert "link.signing_key_file = <hidden>" in describe_config(cfg)


@given(st.text(max_size=200))
@settings(max_examples=200, deadline=None)
def test_fuzzed_config_text_never_crashes(tmp_path_factory, text):
    f = tmp_path_factory.mktemp("fz") / "c.toml"
    f.write_text(text, encoding="utf-8")
    try:
        cfg = load_config(Cfg, f)
    except ConfigError:
        return
    assert isinstance(cfg, Cfg)
