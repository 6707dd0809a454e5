"""``scenefix-sitl ardupilot``: the rover harnesses (:mod:`sitl.ardupilot`, truth-driven;
:mod:`sitl.ardupilot_rover`, firmware-flown) or the copter's (:mod:`sitl.ardupilot_copter`,
firmware-flown; :mod:`sitl.ardupilot_copter_truth`, truth-driven). Here, above both, so that neither
harness module imports the other (tests/test_architecture.py: no import circle)."""

from __future__ import annotations

import json
import sys

from sitl.ardupilot import run_ardupilot
from sitl.ardupilot_copter import CopterFlight, copter_lines, copter_ok, run_copter
from sitl.ardupilot_copter_truth import CopterReplay, copter_truth_lines, copter_truth_ok, run_copter_truth
from sitl.ardupilot_pair import PairRun, pair_lines, pair_ok, run_pair
from sitl.ardupilot_rover import RoverDrive, rover_lines, rover_ok, run_rover_flown


def cmd_ardupilot(args, out) -> int:
    """``scenefix-sitl ardupilot``: exit 2 without binaries, 1 when the EKF never accepted us (the
    copter: when it lost our position after its own GPS was cut, or did not land in RTL; the
    truth-driven copter: when it lost it; the firmware-flown rover: when it lost it, or did not reach
    every stop)."""
    from sitl.evaluate import format_table, json_record

    vehicle = getattr(args, "vehicle", "rover")
    flown = vehicle == "rover" and getattr(args, "firmware_flown", False)
    replayed = vehicle == "copter" and getattr(args, "truth_driven", False)
    paired = vehicle == "pair"
    try:
        if paired:
            pair = PairRun(cut_uav_gps=not getattr(args, "keep_uav_gps", False),
                           vision_speedup=1.0 if args.speedup is None else args.speedup,
                           uav_aerial=getattr(args, "uav_aerial", False))
            result = run_pair(args.out, args.ardupilot_bin, args.seed, pair, args.set, getattr(args, "set_uav", []),
                              args.ground_fps, progress=not args.json)
        elif replayed:
            replay = CopterReplay(duration_s=args.duration_s, speedup=10.0 if args.speedup is None else args.speedup)
            result = run_copter_truth(args.out, args.ardupilot_bin, args.seed, replay, args.set,
                                      progress=not args.json)
        elif flown:
            drive = RoverDrive() if args.speedup is None else RoverDrive(vision_speedup=args.speedup)
            result = run_rover_flown(args.out, args.ardupilot_bin, args.seed, drive, args.set, args.ground_fps,
                                     uav_fixes=not args.no_uav, progress=not args.json)
        elif vehicle == "copter":
            flight = CopterFlight(vision_speedup=1.0 if args.speedup is None else args.speedup)
            result = run_copter(args.out, args.ardupilot_bin, args.seed, flight, args.set, progress=not args.json)
        else:
            result = run_ardupilot(args.out, args.ardupilot_bin, args.scenario, args.duration_s, args.seed,
                                   args.ground_fps, 10.0 if args.speedup is None else args.speedup, args.set,
                                   uav_fixes=not args.no_uav, preroll_s=args.preroll_s, progress=not args.json)
    except FileNotFoundError as exc:
        print(f"scenefix-sitl ardupilot: {exc}", file=sys.stderr)
        return 2
    if args.json:
        rec = json_record(result)
        if paired:
            rec["ardupilot"] = result["ardupilot"]
        elif vehicle == "copter" or flown:
            rec["ardupilot"] = {k: v for k, v in result["ardupilot"].items() if k not in ("params", "extra_params")}
        print(json.dumps(rec), file=out)
    else:
        print(format_table(result), file=out)
        if paired:
            print("\n".join(pair_lines(result["ardupilot"])), file=out)
        elif replayed:
            print("\n".join(copter_truth_lines(result["ardupilot"])), file=out)
        elif vehicle == "copter":
            print("\n".join(copter_lines(result["ardupilot"])), file=out)
        elif flown:
            print("\n".join(rover_lines(result["ardupilot"])), file=out)
    if paired:
        return 0 if pair_ok(result["ardupilot"]) else 1
    if replayed:
        return 0 if copter_truth_ok(result["ardupilot"]) else 1
    if vehicle == "copter":
        return 0 if copter_ok(result["ardupilot"]) else 1
    if flown:
        return 0 if rover_ok(result["ardupilot"]) else 1
    return 0 if result.get("ground", {}).get("autopilot_accepted") else 1
