"""``scenefix-ground``: the ground-unit process.

``scenefix-ground --config ground.toml`` (or ``scenefix-ground run --config ground.toml``) runs the
process (:mod:`ground.app`): D435i frames, depth and IMU -> scene fixes (Eq. 4-8) -> INS EKF ->
GPS_INPUT / VISION_POSITION_ESTIMATE to the rover autopilot and FOLLOW_TARGET to the UAV.
``--scenario DIR`` runs it against a simulator scenario folder (camera, depth and IMU from the
folder, its survey manifest as the reference poses) in real time; ``--frames DIR`` plays a folder
of photos (a survey walk with a phone: no depth, no IMU) through the whole pipeline with no
autopilot connected and writes what it would have sent to ``--out`` (:mod:`ground.replay`);
``--db DB`` names the scene database (instead of ``scene.database``); ``--set section.key=value``
overrides a config key (paths given on the command line are taken from the current folder, those
in the config file from its folder); ``--check-config`` prints the effective configuration and
exits: 0 = it would start, 2 = it would not (unknown keys, bad values, a configured file that does
not exist, a connection string that does not parse; each named on one line). The same checks run
at start-up.
SIGTERM (``systemctl stop``) stops it as Ctrl-C does.

Tools: ``fix`` turns a recognised scene's coordinate, the depth to its features and the camera
heading into the camera's position (Eq. 8, exact rotation form), and ``centroid`` computes a
scene's coordinate from its features (Eq. 5). Angles on the command line are degrees; everything
inside is radians.
"""

from __future__ import annotations

import argparse
import sys

from shared.process import cli_common
from shared.process.cli_common import add_keygen_command, add_verbose, emit, finite_float, run_command, stop_on_signals

# numpy, the geometry and the pipeline are imported by the commands, not here: --help stays fast


def _latlon(text: str) -> tuple[float, float]:
    try:
        lat_s, lon_s = text.split(",")
        return cli_common.latitude_deg(lat_s), cli_common.longitude_deg(lon_s)
    except (ValueError, argparse.ArgumentTypeError) as exc:
        raise argparse.ArgumentTypeError(f"expected LAT,LON in degrees (latitude within [-90, 90], longitude "
                                         f"within [-180, 180]), got {text!r}") from exc




def _cmd_fix(args: argparse.Namespace) -> int:
    from shared.geometry.geodesy import GeodeticOrigin, enu_from_geodetic, geodetic_from_enu
    from shared.geometry.scene_geometry import camera_position_from_landmark
    from shared.geometry.units import heading_rad_from_deg

    origin = GeodeticOrigin(args.landmark_lat_deg, args.landmark_lon_deg, 0.0)
    landmark_en = enu_from_geodetic(args.landmark_lat_deg, args.landmark_lon_deg, 0.0, origin)[:2]
    cam_en = camera_position_from_landmark(landmark_en, args.range_m, args.lateral_m,
                                           heading_rad_from_deg(args.heading_deg))
    lat, lon, _ = geodetic_from_enu([cam_en[0], cam_en[1], 0.0], origin)
    emit({"camera_lat_deg": float(lat), "camera_lon_deg": float(lon)}, args.json)
    return 0


def _cmd_centroid(args: argparse.Namespace) -> int:
    from shared.geometry.scene_geometry import centroid_geodetic

    lats = [p[0] for p in args.feature]
    lons = [p[1] for p in args.feature]
    lat, lon = centroid_geodetic(lats, lons)
    emit({"scene_lat_deg": lat, "scene_lon_deg": lon, "features": len(lats)}, args.json)
    return 0


def _add_run_args(p: argparse.ArgumentParser, top: bool) -> None:
    default = None if top else argparse.SUPPRESS
    p.add_argument("--config", metavar="TOML", default=default,
                   help="the ground unit's configuration file (ground.toml; see ground/ground.example.toml); "
                        "relative paths in it are taken from its folder")
    p.add_argument("--scenario", metavar="DIR", default=default,
                   help="run against a scenefix-sitl scenario folder (sets camera.source = 'scenario')")
    p.add_argument("--frames", metavar="DIR", default=default,
                   help="play a folder of photos (jpg/png, name order; times from DIR/timestamps.csv with image,t_s "
                        "columns, else EXIF DateTimeOriginal, else camera.frames_rate_hz) through the whole pipeline "
                        "with no autopilot connected: what it would have sent goes to --out, a summary is printed")
    p.add_argument("--db", metavar="DB.sqlite", default=default,
                   help="the scene database (a file, or a tiled database's folder), instead of the config's "
                        "scene.database (with --config, --scenario or --frames)")
    p.add_argument("--timestamps", metavar="CSV", default=default,
                   help="with --frames: the timestamps file (image,t_s) if not DIR/timestamps.csv")
    p.add_argument("--out", metavar="DIR", default="frames_out" if top else argparse.SUPPRESS,
                   help="with --frames: the folder (created) where autopilot.tlog, positions.jsonl, frames.jsonl "
                        "and summary.json go (default frames_out)")
    p.add_argument("--set", dest="overrides", action="append", metavar="SECTION.KEY=VALUE",
                   default=[] if top else argparse.SUPPRESS,
                   help="override one config key (TOML value syntax), repeatable; a relative path given here is "
                        "taken from the current folder (in the config file: from the file's folder)")
    p.add_argument("--check-config", action="store_true", default=False if top else argparse.SUPPRESS,
                   help="print the effective configuration, check its files and connection strings, and exit "
                        "(0 = it would start, 2 = it would not)")
    p.add_argument("--duration-s", type=finite_float, default=None if top else argparse.SUPPRESS,
                   help="stop after this many seconds (default: run until interrupted)")


def _scenario_overrides(folder: str) -> list[str]:
    import json
    from pathlib import Path

    root = Path(folder)
    if not (root / "world.json").is_file():
        raise ValueError(f"--scenario {folder}: not a scenario folder (no world.json)")
    world = json.loads((root / "world.json").read_text())
    out = ['camera.source="scenario"', f'camera.scenario_dir="{root.as_posix()}"',
           f"vehicle.ground_alt_amsl_m={float(world['origin']['alt_m'])!r}"]
    if (root / "survey" / "manifest.csv").is_file():
        out.append(f'scene.reference_poses="{(root / "survey" / "manifest.csv").as_posix()}"')
    return out


def _frames_overrides(args: argparse.Namespace) -> list[str]:
    """--frames: the photo folder as the camera, no UAV link (and --db, --timestamps)."""
    import json

    if args.scenario:
        raise ValueError("--frames and --scenario are two different cameras: give one")
    out = ['camera.source="frames"', f"camera.frames_dir={json.dumps(args.frames)}", 'partner.connection=""']
    if args.timestamps:
        out.append(f"camera.frames_timestamps={json.dumps(args.timestamps)}")
    return out


def startup_problems(cfg, dry: bool = False) -> list[str | None]:
    """What would stop the ground unit at start: files and folders it names that do not exist,
    connection strings that do not parse (:mod:`shared.process.preflight`). ``dry`` (``--frames``): no
    links are opened."""
    from shared.process.preflight import check_connection, check_file

    c, s = cfg.camera, cfg.scene
    out = [check_file("scene.database", s.database, label="scene database"),
           check_file("scene.reference_poses", s.reference_poses, label="reference poses (survey CSV)"),
           check_file("scene.detector_model", s.detector_model, label="detector model")]
    if c.source == "bag":
        out.append(check_file("camera.bag_path", c.bag_path, label="RealSense recording"))
    elif c.source == "scenario":
        out.append(check_file("camera.scenario_dir", c.scenario_dir, "folder", label="scenario folder"))
    elif c.source == "frames":
        out.append(check_file("camera.frames_dir", c.frames_dir, "folder", label="photo folder"))
        out.append(check_file("camera.frames_timestamps", c.frames_timestamps, label="timestamps file"))
    if not dry:
        out.append(check_connection("autopilot.connection", cfg.autopilot.connection))
        if cfg.partner.connection:
            out.append(check_connection("partner.connection", cfg.partner.connection))
    return out


def _cmd_run(args: argparse.Namespace) -> int:
    import json

    from ground.config import load_ground_config
    from shared.process.config import describe_config
    from shared.process.preflight import require

    if args.timestamps and not args.frames:
        raise ValueError("--timestamps goes with --frames DIR")
    if args.config is None and args.scenario is None and args.frames is None:
        raise ValueError("run needs --config ground.toml (see ground/ground.example.toml), --scenario DIR or "
                         "--frames DIR")
    overrides = (_scenario_overrides(args.scenario) if args.scenario else []) \
        + (_frames_overrides(args) if args.frames else []) \
        + ([f"scene.database={json.dumps(args.db)}"] if args.db else []) + list(args.overrides)
    cfg = load_ground_config(args.config, overrides)
    if args.check_config:
        print("\n".join(describe_config(cfg)))
    if args.check_config or not args.frames:  # a photo walk names its own bad input, in order
        require(startup_problems(cfg, dry=bool(args.frames)))
    if args.check_config:
        return 0
    if args.frames:
        from ground.replay import run_frames, summary_lines

        print("\n".join(summary_lines(run_frames(cfg, args.out))))
        return 0
    from ground.app import GroundApp

    app = GroundApp(cfg)
    try:
        with stop_on_signals(app.stop, enabled=getattr(args, "as_program", False)):
            app.run(args.duration_s)
    except KeyboardInterrupt:  # a second signal: forced
        pass
    finally:
        app.close()
    if app.ended:
        print(f"scenefix-ground: {app.ended}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scenefix-ground",
        description=(
            "scenefix ground unit: runs next to an Intel RealSense D435i (and usually an ArduPilot "
            "Rover autopilot); recognises geotagged scenes, ranges their signs from depth and "
            "computes the camera's position (Wang et al. 2025, Eq. 4-8)."
        ),
        epilog="Run: scenefix-ground --config ground.toml. A photo walk, dry: scenefix-ground --frames DIR --db "
               "scenes.sqlite --out frames_out. Tool: scenefix-ground fix --landmark-lat-deg -35.3632 "
               "--landmark-lon-deg 149.1652 --range-m 8.2 --lateral-m 1.5 --heading-deg 270",
    )
    add_verbose(parser)
    _add_run_args(parser, top=True)
    parser.set_defaults(func=_cmd_run)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    run = sub.add_parser("run", help="run the ground process (the default when --config is given)",
                         description="Run the ground unit: camera, scene fixes, EKF, autopilot and UAV links.")
    _add_run_args(run, top=False)
    run.set_defaults(func=_cmd_run)
    fix = sub.add_parser("fix", help="camera position from a scene coordinate, depth and heading (Eq. 8)",
                         description="Eq. 8 (exact rotation form): camera = landmark - R(heading) "
                                     "[lateral, range]. Range is the depth along the level optical axis.")
    fix.add_argument("--landmark-lat-deg", type=cli_common.latitude_deg, required=True,
                     help="scene/landmark latitude, degrees")
    fix.add_argument("--landmark-lon-deg", type=cli_common.longitude_deg, required=True,
                     help="scene/landmark longitude, degrees")
    fix.add_argument("--range-m", type=finite_float, required=True, help="forward depth z to the landmark, m")
    fix.add_argument("--lateral-m", type=finite_float, default=0.0,
                     help="landmark offset to the right of the optical axis, m (default 0)")
    fix.add_argument("--heading-deg", type=finite_float, required=True,
                     help="camera heading, degrees clockwise from North (any value, normalised)")
    fix.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    fix.set_defaults(func=_cmd_fix)
    cen = sub.add_parser("centroid", help="scene coordinate as the centroid of its features (Eq. 5)",
                         description="Eq. 5 polygon centroid in a local metric frame; 1 feature -> itself, "
                                     "2 -> midpoint, collinear -> mean.")
    cen.add_argument("--feature", type=_latlon, action="append", required=True, metavar="LAT,LON",
                     help="a feature's WGS84 position in degrees; repeat in polygon order")
    cen.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    cen.set_defaults(func=_cmd_centroid)
    add_keygen_command(sub)
    from shared.process.service_install import add_install_service_command

    add_install_service_command(sub, "scenefix-ground", "ground", "ground.toml")
    return parser


def _exit_codes():
    from ground.camera import CameraUnavailable
    from shared.mavlink.signing import SigningKeyError
    from shared.process.config import ConfigError
    from shared.scenedb.errors import SceneDatabaseError

    return ((ConfigError, 2, "bad configuration"), (SigningKeyError, 2, "signing key"),
            (SceneDatabaseError, 2, "scene database"), (ConnectionError, 4, "cannot connect"),
            (CameraUnavailable, 5, "no camera"))


def main(argv: list[str] | None = None) -> int:
    return run_command(build_parser(), argv, "scenefix-ground", _exit_codes)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
