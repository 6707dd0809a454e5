"""``scenefix-sitl``: the synthetic world, scenario generation, the demo and log replay.

Subcommands are registered in :func:`build_parser`; each has its own ``--help``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from shared.process import cli_common
from shared.process.cli_common import add_verbose, configure_logging, parse_command_line, sigterm_as_interrupt

log = logging.getLogger("sitl")


def _cmd_demo(args: argparse.Namespace) -> int:
    from sitl import geometry_demo

    rc = geometry_demo.run(seed=args.seed, out=sys.stdout)
    if rc:
        return rc
    if args.duration_s <= 0:
        return 0
    from sitl.demo_run import cmd_demo

    quiet = () if args.verbose else ("companion", "ground", "shared", "sitl.fake_autopilot", "sitl.fake_rover",
                                     "distributed")
    levels = {name: logging.getLogger(name).level for name in quiet}
    for name in quiet:  # the processes' (and the database build's Dask cluster's) INFO lines would drown the
        # progress; the run folder keeps the facts
        logging.getLogger(name).setLevel(logging.WARNING)
    try:
        return cmd_demo(args, sys.stdout)
    except ValueError as exc:
        print(f"scenefix-sitl demo: {exc}", file=sys.stderr)
        return 2
    finally:
        for name, level in levels.items():
            logging.getLogger(name).setLevel(level)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from sitl.demo_run import cmd_evaluate
    from sitl.evaluate import RunError

    try:
        return cmd_evaluate(args, sys.stdout)
    except RunError as exc:
        print(f"scenefix-sitl evaluate: {exc}", file=sys.stderr)
        return 2


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return v


def _cmd_scenario(args: argparse.Namespace) -> int:
    from shared.geometry.geodesy import GeodeticOrigin
    from sitl.scenario import ScenarioConfig, generate_scenario, validate_config
    from sitl.world import DEFAULT_ORIGIN

    def _or(value, default):
        return default if value is None else value

    try:
        origin = GeodeticOrigin(_or(args.origin_lat_deg, DEFAULT_ORIGIN.lat_deg),
                                _or(args.origin_lon_deg, DEFAULT_ORIGIN.lon_deg),
                                _or(args.origin_alt_m, DEFAULT_ORIGIN.alt_m))
        cfg = ScenarioConfig(out=Path(args.out), seed=args.seed, duration_s=args.duration_s,
                             altitude_m=args.altitude_m, preset=args.preset, ground_fps=args.ground_fps,
                             uav_fps=args.uav_fps, uav_width_px=args.uav_width, uav_height_px=args.uav_height,
                             survey=not args.no_survey, origin=origin, survey_depth=args.survey_depth,
                             aerial_survey_altitude_m=args.aerial_survey_altitude_m,
                             gimbal_rate_timeout_s=None if args.gimbal_keeps_turning else 3.0)
        validate_config(cfg)
    except ValueError as exc:
        args.parser.error(str(exc))
    summary = generate_scenario(cfg, progress=not (args.quiet or args.quiet_log))
    print(summary.format())
    return 0


def _cmd_fake_autopilot(args: argparse.Namespace) -> int:
    import time

    from sitl.fake_autopilot import FakeAutopilot
    from sitl.scenario import gps_denied_windows, track_with_gimbal
    from sitl.trajectory import simulate_truth
    from sitl.world import generate_world

    world = generate_world(args.seed, "street")
    if args.altitude_m <= world.tallest_building_m:
        args.parser.error(f"altitude_m {args.altitude_m:g} m is not above the tallest building "
                          f"({world.tallest_building_m:.1f} m)")
    truth = simulate_truth(world, args.duration_s, args.altitude_m, args.seed)
    track_with_gimbal(truth)
    peers = []
    if args.out_udp:
        host, _, port = args.out_udp.rpartition(":")
        peers.append((host or "127.0.0.1", int(port)))
    ap = FakeAutopilot(truth, world.origin, bind=(args.host, args.port), peers=peers,
                       gimbal_rate_timeout_s=None if args.gimbal_keeps_turning else 3.0,
                       gps_denied_windows_s=gps_denied_windows(args.duration_s), seed=args.seed,
                       gimbal_device_compid=args.gimbal_compid)
    log.info("fake autopilot on udp %s:%d, streaming to %s, for %.0f s", args.host, ap.port, peers or "peers that "
             "contact it", args.duration_s)
    ap.start()
    try:
        time.sleep(args.duration_s)
    except KeyboardInterrupt:
        pass
    finally:
        ap.close()
    for k, v in ap.received.items():
        log.info("received %d %s", len(v), k)
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from sitl.replay import ReplayError, run_replay

    if args.speed is not None and not (args.speed > 0):
        args.parser.error(f"--speed must be > 0, got {args.speed}")
    record = cli_common.out_file(args.record, f"{Path(args.log).stem}.{args.to}.tlog")
    record.absolute().parent.mkdir(parents=True, exist_ok=True)
    try:
        summary = run_replay(args.log, args.to, str(record), speed=None if args.fast else (args.speed or 1.0),
                             frames=args.frames, config_path=args.config, overrides=args.set,
                             autopilot_sysid=args.autopilot_sysid, gimbal_report=args.sim_gimbal_report,
                             start_s=args.start_s, duration_s=args.duration_s)
    except ReplayError as exc:
        print(f"scenefix-sitl replay: {exc}", file=sys.stderr)
        return 2
    print(summary.format())
    return 0


def _cmd_ardupilot(args: argparse.Namespace) -> int:
    from sitl.ardupilot_cli import cmd_ardupilot

    if args.speedup is not None and not args.speedup > 0:
        args.parser.error(f"--speedup must be > 0, got {args.speedup}")
    if args.firmware_flown and (args.vehicle != "rover" or args.scenario is not None):
        args.parser.error("--firmware-flown is the rover's (the copter flies on SITL's physics without "
                          "--truth-driven) and drives its own route: no --scenario")
    if (args.keep_uav_gps or args.set_uav or args.uav_aerial) and args.vehicle != "pair":
        args.parser.error("--keep-uav-gps, --uav-aerial and --set-uav are the pair's (--vehicle pair)")
    if args.vehicle == "pair" and (args.truth_driven or args.firmware_flown or args.scenario is not None
                                   or args.no_uav):
        args.parser.error("--vehicle pair is firmware-flown, both vehicles, on its own route: no --truth-driven, "
                          "--firmware-flown, --scenario or --no-uav")
    if args.truth_driven and args.vehicle == "copter" and not args.duration_s > 15.0:
        args.parser.error(f"--truth-driven copter: --duration-s must be over 15 (its own GPS is cut 15 s into the "
                          f"scenario), got {args.duration_s:g}")
    if args.truth_driven and (args.firmware_flown or (args.vehicle == "copter" and args.scenario is not None)):
        args.parser.error("--truth-driven excludes --firmware-flown; the copter replays the UAV of the scenario "
                          "of --seed and --duration-s (no --scenario: its frames are rendered live through the "
                          "firmware's gimbal)")
    if not args.preroll_s >= 0:
        args.parser.error(f"--preroll-s must be >= 0, got {args.preroll_s}")
    return cmd_ardupilot(args, sys.stdout)


def add_ardupilot_arguments(p) -> None:
    """``ardupilot``'s options (here, so that --help imports nothing heavy)."""
    p.add_argument("--out", required=True, metavar="RUN_DIR",
                   help="the run folder (created): run.json, tlogs, SITL log")
    p.add_argument("--ardupilot-bin", metavar="DIR", default=None,
                   help="folder with the SITL binaries (default $SCENEFIX_ARDUPILOT_BIN, else "
                        "../shared/tools/ardupilot-sitl/bin beside the repository)")
    p.add_argument("--vehicle", choices=("rover", "copter", "pair"), default="rover",
                   help="rover (default): scenefix-ground on ArduRover, truth-driven; copter: scenefix-companion on "
                        "ArduCopter, firmware-flown (take-off, its own GPS cut, a GUIDED waypoint and RTL on our "
                        "position; --truth-driven: the scenario's UAV replayed); pair: both at once, firmware-flown "
                        "(ArduRover drives a leg of the route on scenefix-ground, ArduCopter follows it in FOLLOW "
                        "mode on scenefix-companion, its own GPS cut, then RTL; the two processes on one partner "
                        "link; --duration-s does not apply); --scenario, --no-uav and --preroll-s are the rover's")
    p.add_argument("--truth-driven", action="store_true",
                   help="copter: SITL's JSON physics replays the scenario's UAV (--seed, --duration-s) in lock-step, "
                        "standing until its EKF uses its own GPS, climbing to the start, then flying the scenario "
                        "over the driving ground vehicle; the companion's camera is rendered at the replayed pose "
                        "through the firmware's own servo gimbal; the UAV's own GPS cut 15 s into the scenario "
                        "(deterministic up to the firmware's sensor noise, faster than real time; --speedup: "
                        "SITL's pacing limit, default 10). The rover is truth-driven without it")
    p.add_argument("--firmware-flown", action="store_true",
                   help="rover: SITL's own rover physics, no GPS receiver; ArduRover drives the scenario's route "
                        "(an AUTO mission, two legs stop to stop) on scenefix-ground's GPS_INPUT alone, the camera "
                        "rendered live at the pose SITL reports (--seed, --ground-fps, --no-uav, --set, --speedup: at "
                        "most this x real time once the camera runs, default 1; --duration-s and --preroll-s do not "
                        "apply)")
    p.add_argument("--scenario", metavar="DIR", default=None,
                   help="an existing scenefix-sitl scenario (default: generate one into RUN_DIR/scenario)")
    p.add_argument("--duration-s", type=_positive_float, default=60.0,
                   help="scenario / run length, s (default 60; rover, and copter --truth-driven)")
    p.add_argument("--seed", type=int, default=0, help="scenario seed (default 0)")
    p.add_argument("--ground-fps", type=_positive_float, default=5.0,
                   help="ground frame rate of a generated scenario (default 5)")
    p.add_argument("--speedup", type=float, default=None,
                   help="rover: SITL's pacing limit (lock-step: it never runs ahead of the ground process; default "
                        "10); copter: SITL's speed from the take-off on, while the companion's camera runs (default "
                        "1: real time; the boot runs at 10); copter --truth-driven: the pacing limit (default 10)")
    p.add_argument("--no-uav", action="store_true", help="no UAV cross fixes on the partner link (scene fixes only)")
    p.add_argument("--preroll-s", type=float, default=30.0,
                   help="the firmware runs this long (simulated s, standing) before the ground process starts, "
                        "as a rover powered up before it drives: its EKF learns its gyro biases (default 30)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="ground (rover, pair) or companion (copter) config override, repeatable")
    p.add_argument("--set-uav", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="pair: companion config override, repeatable")
    p.add_argument("--keep-uav-gps", action="store_true",
                   help="pair: the copter keeps its own GPS (it positions the rover throughout) instead of losing "
                        "it 10 s into FOLLOW")
    p.add_argument("--uav-aerial", action="store_true",
                   help="pair: the companion's aerial sign ranging on (Eq. 9-10): an aerial database of the scenes "
                        "near the rover's legs, surveyed at the flight's height, and 1280 x 720 UAV frames")
    p.add_argument("--json", action="store_true",
                   help="print the evaluate record (with the autopilot_* keys per vehicle) as one JSON object")


def add_demo_arguments(p) -> None:
    """``demo``'s options (here, so that --help imports nothing heavy)."""
    p.add_argument("--out", default="demo_out", metavar="RUN_DIR",
                   help="the run folder (created; default demo_out): report.html, run.json, tlogs, the scenario")
    p.add_argument("--duration-s", type=float, default=120.0,
                   help="scenario length, s (default 120; 0 = only the geometry tables)")
    p.add_argument("--preset", default="street", choices=("street", "occluded", "dark"),
                   help="street (default), occluded (trees hide the signs: the UAV positions the ground) or dark")
    p.add_argument("--seed", type=int, default=0, help="world and noise seed (default 0)")
    p.add_argument("--ground-fps", type=float, default=5.0, help="ground camera frame rate (default 5)")
    p.add_argument("--uav-fps", type=float, default=5.0, help="UAV camera frame rate (default 5)")
    p.add_argument("--loss", type=float, default=0.0, help="fault injection: datagram loss probability on both links")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="fault injection: uniform extra delay up to this, ms")
    p.add_argument("--duplicate", type=float, default=0.0, help="fault injection: duplicate probability")
    p.add_argument("--corrupt", type=float, default=0.0, help="fault injection: bit-flip probability per datagram")
    p.add_argument("--no-reuse", action="store_true", help="regenerate the scenario even if RUN_DIR has it")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scenefix-sitl",
        description=(
            "scenefix simulator and test bench: a synthetic UAV + ground-vehicle world with known "
            "ground truth, used to exercise and measure the positioning pipeline without hardware."
        ),
    )
    add_verbose(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    demo = sub.add_parser(
        "demo",
        help="the whole two-vehicle scheme in closed loop, with its report (make demo)",
        description=(
            "First the geometry tables (Eq. 8, 13-18 on MAVLink-quantised telemetry and the Eq. 16 "
            "sensitivity). Then the closed loop: generate a scenario (default 120 s 'street'; "
            "'occluded' = the fallback case), build its scene database from the survey, run the "
            "ground and companion processes against two fake autopilots, all over real MAVLink on "
            "UDP loopback on one simulated clock, and write RUN_DIR/report.html with its PNGs, "
            "the tlogs of what each autopilot received and run.json. Prints the accuracy table; "
            "exit 1 when a threshold of the preset is broken."
        ),
    )
    add_demo_arguments(demo)
    demo.set_defaults(func=_cmd_demo)

    sc = sub.add_parser(
        "scenario",
        help="generate a synthetic scenario folder (world, truth, frames, IMU, survey, labels, tlogs, map)",
        description=(
            "Writes DIR/world.json, truth.csv, uav.tlog, ground.tlog, frames/ground/ (colour + 16-bit depth), "
            "frames/uav/, imu_ground.csv, survey/manifest.csv + photos, labels/ (YOLO) and map.png. "
            "Deterministic: the same arguments give byte-identical files. See sitl/README.md."
        ),
    )
    sc.add_argument("--out", required=True, metavar="DIR", help="the scenario folder (created)")
    sc.add_argument("--seed", type=int, default=0, help="world and noise seed (default 0)")
    sc.add_argument("--duration-s", type=_positive_float, default=120.0, help="scenario length, s (default 120)")
    sc.add_argument("--altitude-m", type=float, default=50.0,
                    help="UAV height above the ground, m (default 50; must be above the tallest building)")
    sc.add_argument("--preset", choices=("street", "occluded", "dark"), default="street",
                    help="street (daylight), occluded (trees hide signs), dark (night) (default street)")
    sc.add_argument("--ground-fps", type=_positive_float, default=10.0, help="ground frame rate (default 10)")
    sc.add_argument("--uav-fps", type=_positive_float, default=5.0, help="UAV frame rate (default 5)")
    sc.add_argument("--uav-width", type=int, default=1280, help="UAV frame width px (default 1280)")
    sc.add_argument("--uav-height", type=int, default=720, help="UAV frame height px (default 720)")
    sc.add_argument("--origin-lat-deg", type=float, default=None,
                    help="WGS84 latitude of the local ENU origin (default: sitl.world.DEFAULT_ORIGIN's)")
    sc.add_argument("--origin-lon-deg", type=float, default=None,
                    help="WGS84 longitude of the local ENU origin (default: DEFAULT_ORIGIN's)")
    sc.add_argument("--origin-alt-m", type=float, default=None,
                    help="street level AMSL at the origin, m (default: DEFAULT_ORIGIN's)")
    sc.add_argument("--no-survey", action="store_true", help="skip the scene-database survey photos")
    sc.add_argument("--survey-depth", action="store_true",
                    help="also write the survey camera's depth (photos/*_depth.png + manifest 'depth' column): "
                    "scenefix-db build then sizes each sign by Eq. 9")
    sc.add_argument("--aerial-survey-altitude-m", type=_positive_float, metavar="H",
                    help="also write an aerial (UAV) survey at H m above the street: survey_aerial/manifest.csv + "
                    "photos, for 'scenefix-db build --aerial --sizes-from GROUND.sqlite' (aerial ranging, Eq. 10)")
    sc.add_argument("--gimbal-keeps-turning", action="store_true",
                    help="gimbal rate targets never time out (the measured 4.7 SITL behaviour)")
    sc.add_argument("-q", "--quiet", action="store_true", help="no progress bars, warnings only in the log")
    sc.set_defaults(func=_cmd_scenario, parser=sc)

    fa = sub.add_parser(
        "fake-autopilot",
        help="run a fake ArduCopter + gimbal manager on UDP in real time (for mavsdk / companion tests)",
        description=(
            "Flies the UAV of a synthetic scenario and streams ArduPilot-like MAVLink2 on UDP; its gimbal obeys "
            "Gimbal Protocol v2 commands. Streams to --out-udp and to every address that sends it a packet."
        ),
    )
    fa.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    fa.add_argument("--port", type=int, default=14555, help="UDP port to bind (default 14555)")
    fa.add_argument("--out-udp", default="127.0.0.1:14550", metavar="HOST:PORT",
                    help="also stream to this address (default 127.0.0.1:14550; '' for none)")
    fa.add_argument("--seed", type=int, default=0)
    fa.add_argument("--duration-s", type=_positive_float, default=600.0)
    fa.add_argument("--altitude-m", type=float, default=50.0)
    fa.add_argument("--gimbal-compid", type=int, choices=(1, 154), default=1,
                    help="component of the gimbal device: 1 (ArduPilot servo mount, default) or 154")
    fa.add_argument("--gimbal-keeps-turning", action="store_true", help="rate targets never time out")
    fa.set_defaults(func=_cmd_fake_autopilot, parser=fa)

    rp = sub.add_parser(
        "replay",
        help="play a recorded .tlog / DataFlash .bin into the real companion (or ground) process over UDP",
        description=(
            "Plays the autopilot's messages of LOG (.tlog, or DataFlash .bin converted to MAVLink) over a real UDP "
            "socket into the process, paced by the autopilot's boot time, on a simulated clock (deterministic; "
            "--fast as fast as possible). Commands the process sends are answered as the autopilot would; a log "
            "without a gimbal gets the simulator's gimbal. Everything the process sends is recorded to --record "
            "on the log's timeline. Damaged, truncated, duplicated or out-of-order input is skipped and counted."
        ),
    )
    rp.add_argument("log", metavar="LOG", help="a .tlog or ArduPilot DataFlash .bin")
    rp.add_argument("--to", choices=("companion", "ground"), required=True, help="the process to replay into")
    rp.add_argument("--record", required=True, metavar="OUT.tlog",
                    help="what the process sends, as a .tlog: "
                    + cli_common.OUT_FILE_HELP.format(default="LOG's stem.TO.tlog"))
    rp.add_argument("--frames", metavar="DIR", help="camera frames (index.csv with time_usec = boot time, images)")
    rp.add_argument("--config", metavar="FILE", help="the process's TOML config (its links are set by the replay)")
    rp.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="config override, repeatable (e.g. --set gimbal.model=\"servo_joints\")")
    pace = rp.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=None, metavar="X", help="X times real time (default 1)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible")
    rp.add_argument("--autopilot-sysid", type=int, default=None,
                    help="the recorded autopilot's system id (default: the system whose HEARTBEAT is an autopilot)")
    rp.add_argument("--start-s", type=float, default=0.0,
                    help="start this far into the log (s of the autopilot's boot time from its first message)")
    rp.add_argument("--duration-s", type=_positive_float, default=None, help="replay only this long (s)")
    rp.add_argument("--sim-gimbal-report", choices=("stabilised", "servo_joints"), default="stabilised",
                    help="how the simulated gimbal reports, for logs without a gimbal (default stabilised)")
    rp.set_defaults(func=_cmd_replay, parser=rp)

    ev = sub.add_parser(
        "evaluate",
        help="accuracy, fix share and conformance of a run folder; exit 1 when a threshold is broken",
        description=(
            "Reads RUN_DIR (written by 'scenefix-sitl demo --out RUN_DIR'): the tlogs of what each "
            "autopilot received and the scenario's truth. Per vehicle: median / p95 / max horizontal "
            "error at arrival time, share of time with a fix; conformance of each stream to "
            "ArduPilot's rules. Exit 1 when a threshold in run.json is broken, 2 for an unreadable folder."
        ),
    )
    ev.add_argument("run_dir", metavar="RUN_DIR", help="a run folder")
    ev.add_argument("--json", action="store_true",
                    help='one JSON object: {"ground": {...}, "uav": {...}, "conformance": {...}}')
    ev.set_defaults(func=_cmd_evaluate, parser=ev)

    ap = sub.add_parser(
        "ardupilot",
        help="the ground unit on the real ArduRover SITL firmware (truth-driven), or the companion on ArduCopter "
             "(firmware-flown), with the EKF's verdict",
        description=(
            "Launches the real ArduPilot 4.7 ArduRover SITL binary (--ardupilot-bin) in its own temporary "
            "folder, its home at the scenario's origin and its physics (JSON backend, lock-step) replaying "
            "the scenario's ground trajectory; runs scenefix-ground connected to it over TCP (SITL serial 1) "
            "as on a vehicle, the UAV's cross fixes on the partner link. RUN_DIR is a 'scenefix-sitl "
            "evaluate' folder; per vehicle also autopilot_accepted, autopilot_accept_s and "
            "autopilot_median_error_m (the autopilot's own GLOBAL_POSITION_INT against the truth while "
            "its EKF uses our position). --vehicle copter: the real ArduCopter flies (its own physics), "
            "scenefix-companion on serial 1 with the rendered view of its servo gimbal, the UAV's own GPS "
            "(GPS2) cut at altitude, then a GUIDED waypoint and RTL on the companion's GPS_INPUT (GPS1); with "
            "--truth-driven its physics replays the scenario's UAV instead (JSON backend, lock-step). "
            "Exit 1 when the EKF never accepted it (copter: lost it, or no landing in RTL), 2 without binaries."
        ),
    )
    add_ardupilot_arguments(ap)
    ap.set_defaults(func=_cmd_ardupilot, parser=ap)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Ctrl-C (and SIGTERM, when run as a program) stops any subcommand with one line, exit 130."""
    args = parse_command_line(build_parser(), argv)
    configure_logging(args.verbose, args.quiet_log or int(bool(getattr(args, "quiet", False))))
    try:
        with sigterm_as_interrupt(argv is None):
            return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"scenefix-sitl {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
