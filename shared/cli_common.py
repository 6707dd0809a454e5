"""What every scenefix command line shares: finite-number arguments, text-or-JSON output, logging
set-up (only in entry points) and the error-to-exit-status mapping."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Callable


def finite_float(text: str) -> float:
    """argparse type: a finite number (NaN and infinity refused before any work starts)."""
    try:
        value = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from exc
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def emit(result: dict, as_json: bool) -> None:
    """Print a result as one JSON object, or as ``key=value`` pairs (floats with 7 decimals)."""
    if as_json:
        print(json.dumps(result))
    else:
        print(" ".join(f"{k}={v:.7f}" if isinstance(v, float) else f"{k}={v}" for k, v in result.items()))


def add_verbose(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def configure_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def run_command(parser: argparse.ArgumentParser, argv: list[str] | None, prog: str,
                exit_codes: tuple[tuple[type[BaseException], int, str], ...] = ()) -> int:
    """Parse, set up logging, run ``args.func(args)``; map the given exception types to exit
    statuses with a one-line message (``(ExcType, status, label)``), and any other ValueError to 2."""
    args = parser.parse_args(argv)
    configure_logging(getattr(args, "verbose", False))
    func: Callable = args.func
    try:
        return int(func(args) or 0)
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
        from shared.signing import generate_key

        kid = generate_key(args.file)
        print(f"wrote a new signing key to {args.file} (mode 0600, fingerprint {kid}); copy it to the other "
              "vehicle over a trusted channel and name it in both configs (signing_key_file)")
        return 0

    kg = sub.add_parser("keygen", help="write a new MAVLink 2 signing key file (0600)",
                        description="Write a new 32-byte MAVLink 2 signing key (hex, mode 0600) to FILE; "
                                    "refuses to overwrite an existing file. The key is never printed.")
    kg.add_argument("file", metavar="FILE", help="where to write the key")
    kg.set_defaults(func=_cmd)
