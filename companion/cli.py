"""``scenefix-companion``: the UAV companion process.

``scenefix-companion --config uav.toml`` (or ``scenefix-companion run --config uav.toml``) runs the
process (:mod:`companion.app`): gimbal tracking over MAVLink and positions from Eq. 16-18.
``--set section.key=value`` overrides a config key; ``--check-config`` prints the effective
configuration and exits: 0 = it would start, 2 = it would not (unknown keys, bad values, a
configured file that does not exist, a connection string that does not parse; each named on one
line). The same checks run at start-up. SIGTERM (``systemctl stop``) stops it as Ctrl-C does:
zero rate and gimbal control released, links closed.

Tools: ``geolocate`` turns a UAV fix plus gimbal yaw/pitch into the ground target's position
(Eq. 16) and ``locate-uav`` does the reverse. Angles on the command line are degrees, as an
operator reads them from a ground station; everything inside is radians.
"""

from __future__ import annotations

import argparse
import sys

from shared.process.cli_common import (
    add_keygen_command,
    add_verbose,
    emit,
    finite_float,
    latitude_deg,
    longitude_deg,
    pitch_deg,
    run_command,
    stop_on_signals,
)

# numpy and the geometry are imported by the commands, not here: --help stays fast


def _add_gimbal_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--gimbal-yaw-deg", type=finite_float, required=True,
                   help="boresight azimuth in the earth frame, degrees clockwise from North "
                        "(for ArduPilot's vehicle-frame yaw, add the vehicle's heading)")
    p.add_argument("--gimbal-pitch-deg", type=pitch_deg, required=True,
                   help="boresight elevation, degrees, negative looking down (MAVLink convention)")
    p.add_argument("--ground-alt-m", type=finite_float, required=True,
                   help="altitude of the ground plane the target stands on, m, same datum as the UAV's")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")




def _cmd_geolocate(args: argparse.Namespace) -> int:
    from shared.geometry.conversion import target_geodetic_from_uav
    from shared.geometry.units import heading_rad_from_deg, rad_from_deg

    lat, lon, alt = target_geodetic_from_uav(args.uav_lat_deg, args.uav_lon_deg, args.uav_alt_m,
                                             args.ground_alt_m, heading_rad_from_deg(args.gimbal_yaw_deg),
                                             rad_from_deg(args.gimbal_pitch_deg))
    emit({"target_lat_deg": lat, "target_lon_deg": lon, "target_alt_m": alt}, args.json)
    return 0


def _cmd_locate_uav(args: argparse.Namespace) -> int:
    from shared.geometry.conversion import uav_geodetic_from_target
    from shared.geometry.units import heading_rad_from_deg, rad_from_deg

    lat, lon, alt = uav_geodetic_from_target(args.target_lat_deg, args.target_lon_deg, args.ground_alt_m,
                                             args.uav_alt_m, heading_rad_from_deg(args.gimbal_yaw_deg),
                                             rad_from_deg(args.gimbal_pitch_deg))
    emit({"uav_lat_deg": lat, "uav_lon_deg": lon, "uav_alt_m": alt}, args.json)
    return 0


def _add_run_args(p: argparse.ArgumentParser, top: bool) -> None:
    default = None if top else argparse.SUPPRESS
    p.add_argument("--config", metavar="TOML", default=default,
                   help="the companion's configuration file (uav.toml); relative paths in it are taken from its folder")
    p.add_argument("--set", dest="overrides", action="append", metavar="SECTION.KEY=VALUE",
                   default=[] if top else argparse.SUPPRESS,
                   help="override one config key (TOML value syntax), repeatable; a relative path given here is "
                        "taken from the current folder (in the config file: from the file's folder)")
    p.add_argument("--check-config", action="store_true", default=False if top else argparse.SUPPRESS,
                   help="print the effective configuration, check its files and connection strings, and exit "
                        "(0 = it would start, 2 = it would not)")
    p.add_argument("--duration-s", type=finite_float, default=None if top else argparse.SUPPRESS,
                   help="stop after this many seconds (default: run until interrupted)")


def startup_problems(cfg) -> list[str | None]:
    """What would stop the companion at start: files it names that do not exist, connection
    strings that do not parse (:mod:`shared.process.preflight`)."""
    from shared.process.preflight import check_connection, check_file

    out = [check_connection("autopilot.connection", cfg.autopilot.connection)]
    if cfg.partner.connection:
        out.append(check_connection("partner.connection", cfg.partner.connection))
    if cfg.gimbal.backend == "mavsdk":
        out.append(check_connection("gimbal.mavsdk_connection", cfg.gimbal.mavsdk_connection, mavsdk=True))
    if cfg.telemetry.backend == "mavsdk":
        out.append(check_connection("telemetry.mavsdk_connection", cfg.telemetry.mavsdk_connection, mavsdk=True))
    if cfg.aerial.enabled:
        out.append(check_file("aerial.database", cfg.aerial.database, label="aerial scene database"))
        out.append(check_file("aerial.detector_model", cfg.aerial.detector_model, label="detector model"))
    if cfg.tracker.detector == "vehicle_class":
        out.append(check_file("tracker.detector_model", cfg.tracker.detector_model, label="detector model"))
    if cfg.camera.source.startswith("/") and not cfg.camera.source.startswith("/dev/"):
        out.append(check_file("camera.source", cfg.camera.source, label="video file"))
    return out


def _cmd_run(args: argparse.Namespace) -> int:
    from companion.config import load_companion_config
    from shared.process.config import describe_config
    from shared.process.preflight import require

    if args.config is None:
        raise ValueError("run needs --config uav.toml (see companion/uav.example.toml)")
    cfg = load_companion_config(args.config, args.overrides)
    if args.check_config:
        print("\n".join(describe_config(cfg)))
    require(startup_problems(cfg))
    if args.check_config:
        return 0
    from companion.app import CompanionApp

    app = CompanionApp(cfg)
    try:
        with stop_on_signals(app.stop, enabled=getattr(args, "as_program", False)):
            app.run(args.duration_s)
    except KeyboardInterrupt:  # a second signal: forced
        pass
    finally:
        app.close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scenefix-companion",
        description=(
            "scenefix UAV companion: runs on the drone's companion computer next to an ArduPilot or "
            "PX4 autopilot, keeps the gimbal on the ground vehicle and converts positions between the "
            "two vehicles from gimbal yaw/pitch and height (Wang et al. 2025, Eq. 11-18)."
        ),
        epilog="Run: scenefix-companion --config uav.toml. Tool: scenefix-companion geolocate "
               "--uav-lat-deg -35.3632 --uav-lon-deg 149.1652 "
               "--uav-alt-m 634 --ground-alt-m 584 --gimbal-yaw-deg 90 --gimbal-pitch-deg -45",
    )
    add_verbose(parser)
    _add_run_args(parser, top=True)
    parser.set_defaults(func=_cmd_run)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    run = sub.add_parser("run", help="run the companion process (the default when --config is given)",
                         description="Run the companion: autopilot link, gimbal tracking, Eq. 16-18 positions.")
    _add_run_args(run, top=False)
    run.set_defaults(func=_cmd_run)
    geo = sub.add_parser("geolocate", help="ground target position from the UAV's fix and gimbal angles (Eq. 16)",
                         description="Eq. 16, target from UAV: the point on the ground that the gimbal's "
                                     "boresight hits, on a flat ground plane at --ground-alt-m.")
    geo.add_argument("--uav-lat-deg", type=latitude_deg, required=True, help="UAV latitude, WGS84 degrees")
    geo.add_argument("--uav-lon-deg", type=longitude_deg, required=True, help="UAV longitude, WGS84 degrees")
    geo.add_argument("--uav-alt-m", type=finite_float, required=True, help="UAV altitude, m (same datum as ground)")
    _add_gimbal_args(geo)
    geo.set_defaults(func=_cmd_geolocate)
    loc = sub.add_parser("locate-uav", help="UAV position from the ground vehicle's fix and gimbal angles (Eq. 16)",
                         description="Eq. 16, UAV from target: where the UAV must be for its gimbal, at "
                                     "the given angles and altitude, to look at the target.")
    loc.add_argument("--target-lat-deg", type=latitude_deg, required=True, help="target latitude, WGS84 degrees")
    loc.add_argument("--target-lon-deg", type=longitude_deg, required=True, help="target longitude, WGS84 degrees")
    loc.add_argument("--uav-alt-m", type=finite_float, required=True, help="UAV altitude, m (same datum as ground)")
    _add_gimbal_args(loc)
    loc.set_defaults(func=_cmd_locate_uav)
    add_keygen_command(sub)
    from shared.process.service_install import add_install_service_command

    add_install_service_command(sub, "scenefix-companion", "companion", "uav.toml")
    return parser


def _exit_codes():
    from shared.geometry.conversion import NoGroundIntersection
    from shared.mavlink.signing import SigningKeyError
    from shared.process.config import ConfigError

    return ((NoGroundIntersection, 3, "no position"), (ConfigError, 2, "bad configuration"),
            (SigningKeyError, 2, "signing key"), (ConnectionError, 4, "cannot connect"))


def main(argv: list[str] | None = None) -> int:
    return run_command(build_parser(), argv, "scenefix-companion", _exit_codes)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
