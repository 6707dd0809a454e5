"""What a process checks before it starts (and what ``--check-config`` reports): that the files a
configuration names exist and that its connection strings parse. Each check returns a one-line
problem naming the key, or None; :func:`require` raises one :class:`~shared.process.config.ConfigError`
listing them all, so a missing database is one line at start-up, not a traceback later."""

from __future__ import annotations

import os
import re
from collections.abc import Iterable
from pathlib import Path

from shared.process.config import ConfigError

PYMAVLINK_FORMS = ("udpin:HOST:PORT (listen)", "udp:HOST:PORT (listen)", "udpout:HOST:PORT", "udpbcast:HOST:PORT",
                   "tcp:HOST:PORT", "tcpin:HOST:PORT", "/dev/SERIAL,BAUD (e.g. /dev/ttyACM0,921600)")
MAVSDK_FORMS = ("udp://[HOST]:PORT", "udpin://HOST:PORT", "udpout://HOST:PORT", "tcp://HOST:PORT",
                "tcpin://HOST:PORT", "serial:///dev/SERIAL[:BAUD]")

_HOST_PORT = re.compile(r"^(?P<host>[A-Za-z0-9_.\-]*|\[[0-9A-Fa-f:]+\]):(?P<port>\d{1,5})$")


def _host_port(rest: str, need_host: bool) -> str | None:
    m = _HOST_PORT.match(rest)
    if m is None:
        return "expected HOST:PORT"
    if need_host and not m.group("host"):
        return "no host"
    if not 1 <= int(m.group("port")) <= 65535:
        return f"port {m.group('port')} is not 1..65535"
    return None


def _serial_problem(device: str, baud: str | None) -> str | None:
    if baud is not None and not (baud.isdigit() and int(baud) > 0):
        return f"baud rate {baud!r} is not a positive integer"
    try:
        import serial  # noqa: F401 - pymavlink opens serial ports with pyserial
    except ImportError:
        return "serial links need pyserial (pip install pyserial)"
    if not os.path.exists(device):
        return f"serial device {device} does not exist"
    return None


def connection_problem(text: str) -> str | None:
    """Why pymavlink could not use the connection string ``text``, or None when it parses (and a
    serial device exists)."""
    if not text:
        return "empty"
    scheme, sep, rest = text.partition(":")
    if sep and scheme in ("udp", "udpin", "udpout", "udpbcast", "tcp", "tcpin"):
        return _host_port(rest, need_host=scheme in ("udpout", "udpbcast", "tcp"))
    if text.startswith("/dev/") or re.match(r"^COM\d+", text):
        device, _, baud = text.partition(",")
        return _serial_problem(device, baud or None)
    return "not a connection string pymavlink knows"


def mavsdk_connection_problem(text: str) -> str | None:
    """Why MAVSDK could not use the URL ``text``, or None."""
    scheme, sep, rest = text.partition("://")
    if not sep:
        return "not a MAVSDK URL"
    if scheme in ("udp", "udpin", "udpout", "tcp", "tcpin"):
        return _host_port(rest, need_host=scheme in ("udpout", "tcp"))
    if scheme == "serial":
        device, _, baud = rest.partition(":")
        return _serial_problem(device, baud or None)
    return f"unknown scheme {scheme!r}"


def check_connection(key: str, text: str, mavsdk: bool = False) -> str | None:
    """``key = text`` as a one-line problem naming the accepted forms, or None."""
    why = (mavsdk_connection_problem if mavsdk else connection_problem)(text)
    if why is None:
        return None
    if why.startswith(("serial device", "serial links")):  # the form is right; the port is not there
        return f"{key} = {text!r}: {why}"
    forms = MAVSDK_FORMS if mavsdk else PYMAVLINK_FORMS
    return f"{key} = {text!r}: {why}; accepted forms: {', '.join(forms)}"


def check_file(key: str, path: str, what: str = "file", label: str | None = None) -> str | None:
    """``key = path`` must name an existing file (``what`` = "file") or folder ("folder"); empty =
    not configured, no problem. ``label`` says what it is ("scene database")."""
    if not path:
        return None
    p = Path(path)
    if p.is_dir() if what == "folder" else p.is_file():
        return None
    label = label or what
    if p.exists():
        return f"{label} {path} is not a {what} ({key})"
    where = "" if p.is_absolute() else f"; a relative path is taken from the current folder, {Path.cwd()}"
    return f"{label} not found: {path} ({key}{where})"


def require(problems: Iterable[str | None]) -> None:
    """Raise one ConfigError listing every problem (one per line), if there is any."""
    found = [p for p in problems if p]
    if found:
        raise ConfigError("; ".join(found) if len(found) == 1 else
                          f"{len(found)} problems:\n  " + "\n  ".join(found))
