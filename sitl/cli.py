"""``scenefix-sitl``: the synthetic world, scenario generation and the demo.

Subcommands are registered in :func:`build_parser`; each has its own ``--help``.
"""

from __future__ import annotations

import argparse
import logging
import sys


def _cmd_demo(args: argparse.Namespace) -> int:
    from sitl import geometry_demo

    return geometry_demo.run(seed=args.seed, out=sys.stdout)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scenefix-sitl",
        description=(
            "scenefix simulator and test bench: a synthetic UAV + ground-vehicle world with known "
            "ground truth, used to exercise and measure the positioning pipeline without hardware."
        ),
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    demo = sub.add_parser(
        "demo",
        help="run the built-in UAV/target scenario and print true vs computed positions",
        description=(
            "Runs the geometry core (Eq. 8, 13-18) on a built-in scenario: a ground vehicle driving "
            "a street and a UAV at 50 m following it with a gimbal locked on it. Prints a table of "
            "true vs computed positions (static Eq. 16 both directions from MAVLink-quantised "
            "telemetry, off-centre pixels, Eq. 18 propagation between looks, Eq. 8 ground fixes) "
            "and the Eq. 16 sensitivity table."
        ),
    )
    demo.add_argument("--seed", type=int, default=0, help="seed for the telemetry noise (default 0)")
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
