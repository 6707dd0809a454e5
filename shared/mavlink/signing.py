"""MAVLink 2 message signing keys: generate, load (with a permission check), describe safely.

A key is 32 bytes, stored as 64 hex characters (one line) in a file only its owner can read
(mode 0600 or stricter): a key that other users can read is refused, because whoever reads it can
spoof positions the autopilot trusts like GPS. The key itself is never logged: :func:`key_id`
gives a short fingerprint (the first 8 hex characters of its SHA-256) for logs and status lines.

Signing itself (signed outgoing messages, incoming unsigned / wrongly signed / replayed messages
rejected) is done by pymavlink inside :class:`shared.mavlink.link.MavLink`; the timestamp rule (a stream's
timestamps must increase; a new stream may be at most a minute behind ours) is MAVLink's.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import stat
from pathlib import Path

KEY_BYTES = 32
SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z, MAVLink's signing epoch


class SigningKeyError(ValueError):
    """A key file that is missing, malformed or readable by others."""


def generate_key(path: str | Path) -> str:
    """Write a new random key to ``path`` (mode 0600; never overwrites). Returns its :func:`key_id`."""
    p = Path(path)
    key = secrets.token_bytes(KEY_BYTES)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError as exc:
        raise SigningKeyError(f"{p}: already exists; not overwriting a signing key") from exc
    except OSError as exc:
        raise SigningKeyError(f"{p}: cannot create ({exc.strerror})") from exc
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return key_id(key)


def load_key(path: str | Path) -> bytes:
    """Read a key file: 64 hex characters (whitespace around ignored) or exactly 32 raw bytes.
    Refused with :class:`SigningKeyError` when the file is not a regular file, is readable or
    writable by group or others, or holds anything else."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise SigningKeyError(f"signing key {p}: {exc.strerror}") from exc
    if not stat.S_ISREG(st.st_mode):
        raise SigningKeyError(f"signing key {p}: not a regular file")
    if st.st_mode & 0o077:
        raise SigningKeyError(f"signing key {p}: mode {stat.S_IMODE(st.st_mode):04o} lets group/others read or "
                              f"write it; run: chmod 600 {p}")
    raw = p.read_bytes()
    if len(raw) == KEY_BYTES and not _is_hex(raw):
        return raw
    text = raw.strip()
    if len(text) == 2 * KEY_BYTES and _is_hex(text):
        return bytes.fromhex(text.decode())
    raise SigningKeyError(f"signing key {p}: expected {2 * KEY_BYTES} hex characters or {KEY_BYTES} raw bytes, "
                          f"got {len(raw)} bytes")


def _is_hex(b: bytes) -> bool:
    try:
        bytes.fromhex(b.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        return False
    return True


def key_id(key: bytes) -> str:
    """A short, non-secret fingerprint of ``key`` for logs."""
    return hashlib.sha256(key).hexdigest()[:8]


def signing_timestamp(unix_s: float) -> int:
    """MAVLink signing timestamp (10 µs units since 2015-01-01) for a Unix time."""
    return int(max(unix_s - SIGNING_EPOCH_UNIX_S, 0.0) * 100_000)
