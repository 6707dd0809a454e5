"""What every scenefix command line shares: finite-number arguments, text-or-JSON output, one
convention for ``-v`` / ``-q`` (before or after the subcommand) and ``--version``, logging set-up
(only in entry points), SIGTERM handled like Ctrl-C (only when run as a program, never when a
test or a library calls ``main(argv)``), a long-running loop stopped by a signal without an exception
(:func:`stop_on_signals`), negative numbers as option values, and the
error-to-exit-status mapping."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import re
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from shared import __version__

_NEGATIVE_VALUE = re.compile(r"^-\.?\d")

CONVENTIONS = (
    "Every scenefix command: -v (debug) / -q (warnings only, no progress lines) before or after the subcommand, "
    "--version; --db DB.sqlite names a scene database (a file, or a tiled database's folder); --out may always be "
    "a folder (created if missing): a command that writes several files writes them there, one that writes a single "
    "file (scenefix-db build, scenefix-detector train, calibrate, export; scenefix-sitl replay's --record too) "
    "gives it its default name there when "
    "--out is an existing folder or ends in '/', and otherwise takes --out as the file itself (its folder created). "
    "Paths on the command line are taken from the current folder, relative paths in a config file from the file's "
    "folder.")
"""The command-line conventions, at the end of every scenefix command's ``--help`` (:func:`parse_command_line`)."""


def out_file(value: str | os.PathLike, default_name: str) -> Path:
    """Where a command that writes one file writes it, from its ``--out`` (:data:`CONVENTIONS`): a
    folder (one that exists, or a name ending in ``/``) gets ``default_name`` inside it; anything
    else is the file itself. Nothing is created here."""
    text = os.fspath(value)
    if text.endswith(("/", os.sep)) or Path(text).is_dir():
        return Path(text) / default_name
    return Path(text)


OUT_FILE_HELP = "a folder (the file is then {default} in it), or the file itself; its folder is created"
"""The ``--out`` help of a command that writes one file: ``OUT_FILE_HELP.format(default=...)``."""


def finite_float(text: str) -> float:
    """argparse type: a finite number (NaN and infinity refused before any work starts)."""
    try:
        value = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from exc
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def degrees_within(lo: float, hi: float) -> Callable[[str], float]:
    """argparse type: a finite angle in degrees within [lo, hi]; the message is in degrees, as
    typed (``argument --gimbal-pitch-deg: must be within [-90, 90] degrees, got -100``)."""

    def parse(text: str) -> float:
        value = finite_float(text)
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be within [{lo:g}, {hi:g}] degrees, got {text}")
        return value

    parse.__name__ = "degrees"
    return parse


latitude_deg = degrees_within(-90.0, 90.0)
longitude_deg = degrees_within(-180.0, 180.0)
pitch_deg = degrees_within(-90.0, 90.0)


def emit(result: dict, as_json: bool) -> None:
    """Print a result as one JSON object, or as ``key=value`` pairs (floats with 7 decimals)."""
    if as_json:
        print(json.dumps(result))
    else:
        print(" ".join(f"{k}={v:.7f}" if isinstance(v, float) else f"{k}={v}" for k, v in result.items()))


def add_verbose(parser: argparse.ArgumentParser, version: bool = True, sub: bool = False) -> None:
    """``-v`` (repeatable: more detail) and ``-q`` (warnings and errors only), and ``--version`` on
    the top-level parser. ``sub``: for a subcommand's parser (accepted after the subcommand too;
    a value given there wins)."""
    default = argparse.SUPPRESS if sub else 0
    parser.add_argument("-v", "--verbose", action="count", default=default,
                        help="more log output (debug messages, the effective configuration)")
    names = [n for n in ("-q", "--quiet") if n not in parser._option_string_actions]
    if names:
        parser.add_argument(*names, dest="quiet_log", action="count", default=default,
                            help="only warnings and errors in the log")
    if version and not sub:
        parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")


def add_verbose_to_subcommands(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """:func:`add_verbose` on every subcommand of ``parser`` that lacks it (``-v`` / ``-q`` after
    the subcommand too); :func:`run_command` does it for every parser it runs."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for p in dict.fromkeys(action.choices.values()):
                if not any(a.dest == "verbose" for a in p._actions):
                    add_verbose(p, sub=True)
    return parser


def log_level(verbose: int = 0, quiet: int = 0, default: int = logging.INFO) -> int:
    """INFO for normal events (the default), DEBUG with ``-v``, WARNING with ``-q``."""
    if quiet:
        return max(default, logging.WARNING) + 10 * (quiet - 1)
    return max(default - 10 * int(verbose), logging.DEBUG)


def configure_logging(verbose: int = 0, quiet: int = 0) -> None:
    logging.basicConfig(level=log_level(int(verbose or 0), int(quiet or 0)),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def negative_values(argv: Sequence[str]) -> list[str]:
    """``--feature -35.36,149.16`` -> ``--feature=-35.36,149.16``: argparse takes a value that
    starts with ``-`` for an option unless it is a plain number (the southern and western
    hemispheres). Only a token right after a ``--long`` option without ``=`` is joined."""
    out: list[str] = []
    for tok in argv:
        prev = out[-1] if out else ""
        if _NEGATIVE_VALUE.match(tok) and prev.startswith("--") and "=" not in prev and len(prev) > 2:
            out[-1] = f"{prev}={tok}"
        else:
            out.append(tok)
    return out


@contextlib.contextmanager
def sigterm_as_interrupt(enabled: bool = True) -> Iterator[None]:
    """While inside: SIGTERM (what ``systemctl stop`` and ``docker stop`` send) raises
    KeyboardInterrupt in the main thread, so a process shuts down as on Ctrl-C (its ``finally``
    blocks run). The previous handler is restored on exit. ``enabled`` False, or not the main
    thread: nothing is installed (a library or a test calling ``main(argv)`` keeps its own)."""
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield
        return

    def _raise(signum, frame):  # noqa: ARG001
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, _raise)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def stop_on_signals(stop: Callable[[], None], enabled: bool = True) -> Iterator[None]:
    """While inside: the first SIGTERM or SIGINT (``systemctl stop``, ``docker stop``, Ctrl-C) calls
    ``stop()`` from a watcher thread, so a long-running loop (``scenefix-companion`` and
    ``scenefix-ground`` without a duration) ends as after its duration, every ``finally`` and
    ``close`` run; a second one raises KeyboardInterrupt (a stop that hangs can still be forced).
    The handler only sets an Event only it and the watcher touch, and never raises into the main
    thread at an arbitrary instruction: KeyboardInterrupt raised there inside ``Event.wait`` can leave
    the Event's lock released twice (``RuntimeError: release unlocked lock``, exit 1 instead of 0:
    seen in CI). Not the main thread, or ``enabled`` False: nothing is installed."""
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield
        return
    signalled = threading.Event()
    done = False
    count = [0]

    def _handle(signum, frame):  # noqa: ARG001
        count[0] += 1  # counted before anything that takes a lock: a second signal inside set() forces
        if count[0] > 1:
            raise KeyboardInterrupt(f"signal {signum}")
        signalled.set()

    def _watch() -> None:
        signalled.wait()
        if not done:
            logging.getLogger(__name__).info("stop requested by a signal: shutting down")
            stop()

    watcher = threading.Thread(target=_watch, name="signal-watcher", daemon=True)
    watcher.start()
    previous = {sig: signal.signal(sig, _handle) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, handler in previous.items():  # restored before the watcher is woken: no handler runs
            signal.signal(sig, handler)        # while this thread holds the Event's lock
        done = True
        if not signalled.is_set():
            signalled.set()
        watcher.join(timeout=1.0)


def parse_command_line(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """``parser.parse_args`` with the shared conventions: ``-v`` / ``-q`` after any subcommand too,
    negative numbers as option values, :data:`CONVENTIONS` at the end of the top-level ``--help``.
    ``argv`` None: the real command line."""
    add_verbose_to_subcommands(parser)
    if CONVENTIONS not in (parser.epilog or ""):
        parser.epilog = f"{parser.epilog} {CONVENTIONS}" if parser.epilog else CONVENTIONS
    return parser.parse_args(negative_values(sys.argv[1:] if argv is None else argv))


def run_command(parser: argparse.ArgumentParser, argv: list[str] | None, prog: str,
                exit_codes: tuple[tuple[type[BaseException], int, str], ...] | Callable[[], tuple] = ()) -> int:
    """Parse, set up logging, run ``args.func(args)``; map the given exception types to exit
    statuses with a one-line message (``(ExcType, status, label)``; or a function returning them,
    called after parsing so that ``--help`` imports nothing), and any other ValueError to 2.
    ``argv`` None (the real command line): SIGTERM is handled like Ctrl-C for the run."""
    as_program = argv is None
    args = parse_command_line(parser, argv)
    if callable(exit_codes):
        exit_codes = exit_codes()
    configure_logging(getattr(args, "verbose", 0), getattr(args, "quiet_log", 0))
    func: Callable = args.func
    args.as_program = as_program  # a long-running command's stop_on_signals: only then
    try:
        with sigterm_as_interrupt(as_program):
            return int(func(args) or 0)
    except KeyboardInterrupt:
        print(f"{prog}: stopped", file=sys.stderr)
        return 130
    except FileNotFoundError as exc:
        print(f"{prog}: error: {exc.strerror or exc}: {exc.filename}" if exc.filename else f"{prog}: error: {exc}",
              file=sys.stderr)
        return 2
    except tuple(e for e, _, _ in exit_codes) as exc:
        for exc_type, status, label in exit_codes:
            if isinstance(exc, exc_type):
                print(f"{prog}: {label}: {exc}", file=sys.stderr)
                return status
        raise
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2


def add_keygen_command(sub) -> None:
    """``keygen FILE``: a new MAVLink 2 signing key (32 random bytes as hex, mode 0600, never
    overwrites); prints only its fingerprint. Copy the same file to both vehicles for their link."""

    def _cmd(args) -> int:
        from shared.mavlink.signing import generate_key

        kid = generate_key(args.file)
        print(f"wrote a new signing key to {args.file} (mode 0600, fingerprint {kid}); copy it to the other "
              "vehicle over a trusted channel and name it in both configs (signing_key_file)")
        return 0

    kg = sub.add_parser("keygen", help="write a new MAVLink 2 signing key file (0600)",
                        description="Write a new 32-byte MAVLink 2 signing key (hex, mode 0600) to FILE; "
                                    "refuses to overwrite an existing file. The key is never printed.")
    kg.add_argument("file", metavar="FILE", help="where to write the key")
    kg.set_defaults(func=_cmd)
