"""Strict, typed configuration: a TOML file plus command-line overrides -> frozen dataclasses.

A process declares its configuration as (nested) dataclasses with type annotations and defaults;
:func:`load_config` reads the TOML file, applies ``section.key=value`` overrides (values in TOML
syntax), and refuses at start-up, with the file and key named, anything it does not understand:
unknown keys, wrong types, values a dataclass's ``__post_init__`` rejects. Safety limits have no
silent fallback. :func:`describe_config` renders the effective configuration for the log.

Paths: a relative path written in the TOML file is taken from the file's folder (so a config and
its database can move together, and a service finds them whatever its working directory); the
keys that are paths are the root dataclass's ``config_path_keys``. An absolute path (or ``~/...``)
is kept; a path given on the command line (an override, ``--db``) is taken from the current folder.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration the process must not start with."""


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp, where: str):
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: invalid value {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table [{where}], got {value!r}")
        return _build(tp, value, where)
    if origin in (list, tuple):
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (item_tp, *_) = typing.get_args(tp) or (Any,)
        items = [_coerce(v, item_tp, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type):
        try:
            return tp(value)  # enums and other value types
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: invalid {_type_name(tp)} {value!r}: {exc}") from exc
    raise ConfigError(f"{where}: unsupported type {tp!r}")


def _build(cls, table: dict, prefix: str):
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        where = f"[{prefix}]" if prefix else "top level"
        raise ConfigError(f"unknown key(s) {', '.join(unknown)} in {where}; allowed: {', '.join(sorted(fields))}")
    kwargs = {}
    for name, value in table.items():
        kwargs[name] = _coerce(value, hints[name], f"{prefix}.{name}" if prefix else name)
    missing = [n for n, f in fields.items() if n not in kwargs and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"missing required key(s) {', '.join(missing)} in {f'[{prefix}]' if prefix else 'top level'}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{prefix or 'config'}: {exc}") from exc


def parse_override(text: str) -> tuple[list[str], Any]:
    """``section.key=value`` (value in TOML syntax; a bare word is taken as a string)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not section.key=value")
    key, raw = text.split("=", 1)
    path = [p for p in key.strip().split(".") if p]
    if not path:
        raise ConfigError(f"override {text!r} has no key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return path, value


def _path_field_type(cls, keys: list[str]):
    """The annotation of the field ``keys`` names in ``cls`` (nested dataclasses), or None."""
    tp = cls
    for k in keys:
        if not dataclasses.is_dataclass(tp):
            return None
        hints = typing.get_type_hints(tp)
        if k not in hints:
            return None
        tp = hints[k]
    return tp


def resolve_config_paths(cls, table: dict, base_dir: Path) -> None:
    """Make the relative paths of ``table`` (a TOML file's content, before the overrides) relative
    to ``base_dir``, the file's folder, in place. ``cls.config_path_keys`` lists the dotted keys
    that are paths; an entry ``(key, is_path)`` is a path only when ``is_path(value)`` (a camera
    source that may also be a device index or a URL). Empty values mean "not configured" and stay."""
    for entry in getattr(cls, "config_path_keys", ()):
        key, is_path = (entry, None) if isinstance(entry, str) else entry
        keys = key.split(".")
        if _path_field_type(cls, keys) is not str:
            raise TypeError(f"{cls.__name__}.config_path_keys: {key} is not a str field")  # a programming error
        node = table
        for k in keys[:-1]:
            node = node.get(k)
            if not isinstance(node, dict):
                break
        else:
            value = node.get(keys[-1])
            if isinstance(value, str) and value and (is_path is None or is_path(value)):
                expanded = os.path.expanduser(value)
                if not os.path.isabs(expanded):
                    expanded = os.path.normpath(os.path.join(base_dir.absolute(), expanded))
                node[keys[-1]] = expanded


def load_config(cls: type[T], path: str | Path | None = None, overrides: list[str] | tuple = ()) -> T:
    """Build ``cls`` from the TOML file at ``path`` (optional) and the overrides. Relative paths in
    the file are taken from its folder (``cls.config_path_keys``); those in overrides stay as given
    (the current folder)."""
    table: dict = {}
    if path is not None:
        p = Path(path)
        try:
            table = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError as exc:
            raise ConfigError(f"config file not found: {p}") from exc
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"cannot read config file {p}: {exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
        resolve_config_paths(cls, table, p.parent)
    for text in overrides:
        keys, value = parse_override(text)
        node = table
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {text!r}: {k} is not a table")
        node[keys[-1]] = value
    try:
        return _build(cls, table, "")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}" if path is not None else str(exc)) from None


def describe_config(cfg, prefix: str = "") -> list[str]:
    """``key = value`` lines of the effective configuration, for logging once at start-up.
    Fields whose name contains "key" or "secret" are masked."""
    lines = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            lines += describe_config(value, name + ".")
        elif any(s in f.name for s in ("key", "secret")) and value:
            lines.append(f"{name} = <hidden>")
        else:
            lines.append(f"{name} = {value!r}")
    return lines


# --- checks the process configs share (each raises ValueError naming the key) -------------------
def one_of(name: str, value: str, allowed: tuple[str, ...]) -> None:
    """``value`` must be one of ``allowed``."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")


def mavlink_ids(name: str, sysid: int, compid: int) -> None:
    """A MAVLink system id 1..255 and component id 0..255."""
    if not 1 <= sysid <= 255 or not 0 <= compid <= 255:
        raise ValueError(f"{name}: sysid must be 1..255 and compid 0..255, got {sysid}/{compid}")


def signing_key_file(path: str) -> None:
    """A configured signing key must exist, be private (0600) and well-formed at start, not at the
    first message (:func:`shared.mavlink.signing.load_key`; the key itself is never logged). Empty = none."""
    if path:
        from shared.mavlink.signing import load_key

        load_key(path)
