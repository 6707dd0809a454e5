"""``scenefix-db``: build, inspect and query a scene database.

    scenefix-db build --manifest M.csv --out DB.sqlite [--images-root DIR] [--aerial --sizes-from GROUND.sqlite]
    scenefix-db info DB.sqlite [--json]
    scenefix-db locate --db DB.sqlite [--json] IMAGE [IMAGE ...]

Exit status: 0 on success (also when some images have no fix), 1 on errors (unreadable
database, missing or unreadable image, bad manifest), 2 on usage errors, 130 when interrupted
(Ctrl-C or SIGTERM: an interrupted build leaves no file behind). ``-v`` / ``-q`` go before or after
the subcommand. Called as a library (``main(argv)``) it installs no signal handler.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import replace
from pathlib import Path

from shared.process import cli_common
from shared.process.cli_common import add_verbose, log_level, parse_command_line, sigterm_as_interrupt
from shared.scenedb.errors import SceneDBError

# OpenCV, SciPy and the pipeline are imported by the commands, not here: --help stays fast. The
# defaults shown in --help are FeatureConfig.max_keypoints and RecogniserConfig.shortlist_k (a test
# checks that they agree).
DEFAULT_MAX_KEYPOINTS = 1000
DEFAULT_TOP_K = 6

log = logging.getLogger("scenefix-db")

MANIFEST_HELP = """manifest columns (CSV with a header row):
  image        photo path, relative to --images-root (default: the manifest's folder)
  lat_deg      WGS84 latitude of the scene   } optional: without them, the photo's
  lon_deg      WGS84 longitude of the scene  } EXIF GPS is read
  heading_deg  optional camera heading, clockwise from North
  scene_id     optional; photos with the same id form one scene (default: the image path)
  features     optional priority-ordered boxes in photo pixels, e.g.
               "x0 y0 x1 y1 lat lon; x0 y0 x1 y1" or
               '[{"box": [x0, y0, x1, y1], "lat_deg": 43.1, "lon_deg": 11.8}]'
               JSON objects may add "feature_id" (or "sign_id"), "alt_m", "width_m", "height_m"
               (the sign's size, m), "normal_enu" [e, n, u], "corners_px" [[u, v] x 4: TL, TR, BR, BL]
  depth        optional 16-bit depth image aligned with the photo (level camera), with the columns
  fx_px fy_px cx_px cy_px [depth_scale_m, default 0.001]: feature sizes by Eq. 9 (median over the
               photos), size_source "depth"; else the manifest's width_m/height_m ("manifest")

aerial database (UAV survey photos; the companion's [aerial] ranging, Eq. 10):
  scenefix-db build --aerial --sizes-from ground.sqlite --manifest survey_aerial/manifest.csv --out aerial.sqlite
  takes each feature's coordinate, altitude, size and normal from the ground database by feature id.
  The simulator writes such a survey with: scenefix-sitl scenario ... --aerial-survey-altitude-m H
"""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="scenefix-db",
        description="Geotagged scene database: build it from photos, inspect it, and locate frames "
        "(RootSIFT + VLAD retrieval + MAGSAC verification, Eq. 4 score, Eq. 5 centroid).",
    )
    add_verbose(p)
    sub = p.add_subparsers(dest="command", required=True, metavar="{build,info,locate}")

    b = sub.add_parser(
        "build",
        help="build a database from a manifest CSV",
        description="Build a scene database (one SQLite file) from a manifest of photos.",
        epilog=MANIFEST_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    b.add_argument("--manifest", required=True, metavar="M.csv", help="manifest CSV (see below)")
    b.add_argument(
        "--out", "--db", dest="out", required=True, metavar="DB.sqlite",
        help="the database: " + cli_common.OUT_FILE_HELP.format(default="scenes.sqlite (aerial.sqlite with --aerial)")
        + "; the file is replaced atomically; with --tiles the tiled database's folder",
    )
    b.add_argument("--images-root", metavar="DIR", help="folder the manifest's image paths are relative to")
    b.add_argument(
        "--max-keypoints",
        type=int,
        default=DEFAULT_MAX_KEYPOINTS,
        metavar="N",
        help="keypoints kept per photo (default %(default)s)",
    )
    b.add_argument("--aerial", action="store_true",
                   help="the photos are an aerial (UAV) survey: the database is marked 'aerial' (for the companion)")
    b.add_argument("--sizes-from", metavar="GROUND.sqlite",
                   help="take feature coordinates, altitudes, sizes and normals from this (ground) database, "
                   "by feature id")
    b.add_argument("--quiet", action="store_true", help="no progress bar (so does -q)")
    b.add_argument("--workers", type=int, default=None, metavar="N",
                   help="extract photos on a local Dask cluster of N worker processes (0: in this process; "
                   "default: one per CPU from 64 photos on, else in this process)")
    b.add_argument("--scheduler", metavar="tcp://HOST:8786",
                   help="extract on a running dask.distributed cluster (its workers need scenefix and the photos)")
    b.add_argument("--tiles", action="store_true",
                   help="write a tiled database: --out is a folder (catalogue.json, tiles/*.sqlite); an existing "
                   "one keeps its retrieval model and gets only the tiles these photos fall in rebuilt, each from "
                   "these photos alone (a re-survey of a tile lists all of its photos)")
    b.add_argument("--tile-deg", type=float, default=None, metavar="DEG",
                   help="tile size in degrees of latitude / longitude (default 0.01, about 1 km)")
    b.add_argument("--resume-dir", metavar="DIR",
                   help="where extracted photos are kept until the build succeeds (default OUT.parts): a failed or "
                   "interrupted build run again extracts only what is missing")
    b.add_argument("--skip-failed", action="store_true",
                   help="leave photos that cannot be read out (each named) instead of refusing the build")

    i = sub.add_parser(
        "info",
        help="print a database summary",
        description="Print the summary of a scene database (scenes, features, keypoints, size).",
    )
    i.add_argument("db", metavar="DB", nargs="?", help="scene database file (or --db DB, as in locate)")
    i.add_argument("--db", dest="db_option", metavar="DB.sqlite", help="scene database file")
    i.add_argument("--json", action="store_true", help="one JSON object instead of text")

    loc = sub.add_parser(
        "locate",
        help="recognise the scene in images",
        description="Recognise the scene shown in each image and print its position. "
        "Images without a fix are reported with the reason "
        "(no_features, no_candidate, below_threshold, ambiguous).",
    )
    loc.add_argument("--db", required=True, metavar="DB.sqlite", help="scene database")
    loc.add_argument(
        "--json",
        action="store_true",
        help='one JSON object per image per line: {"image", "fix", "lat_deg", "lon_deg", '
        '"scene_id", "score", "latency_ms"} (+ "reason" when "fix" is false)',
    )
    loc.add_argument(
        "--top-k",
        type=int,
        default=DEFAULT_TOP_K,
        metavar="K",
        help="candidates verified after retrieval (default %(default)s; 0 = all, exhaustive)",
    )
    loc.add_argument("--prior-lat-deg", type=cli_common.latitude_deg, help="geofence centre latitude")
    loc.add_argument("--prior-lon-deg", type=cli_common.longitude_deg, help="geofence centre longitude")
    loc.add_argument("--radius-m", type=float, help="geofence radius (m) around the prior")
    loc.add_argument("images", nargs="+", metavar="IMAGE", help="image files")
    return p


def _cmd_build(args) -> int:
    from shared.scenedb.build import BuildConfig, parse_manifest
    from shared.scenedb.features import FeatureConfig
    from shared.scenedb.parallel import build_parallel

    if args.workers is not None and args.workers < 0:
        print("scenefix-db build: --workers must be >= 0", file=sys.stderr)
        return 2
    if args.tile_deg is not None and not 1e-5 <= args.tile_deg <= 1.0:
        print("scenefix-db build: --tile-deg must be within [0.00001, 1] degrees", file=sys.stderr)
        return 2
    cfg = BuildConfig(features=replace(FeatureConfig(), max_keypoints=args.max_keypoints))

    if args.tiles:
        out = Path(args.out)
    else:  # --out's convention: a folder gets the file's default name, a missing folder is created
        from shared.scenedb.tiles import is_tiled

        if is_tiled(args.out):
            print(f"scenefix-db build: {args.out} is a tiled database: add --tiles to rebuild its tiles, or give "
                  "another --out", file=sys.stderr)
            return 2
        out = cli_common.out_file(args.out, "aerial.sqlite" if args.aerial else "scenes.sqlite")
    out.absolute().parent.mkdir(parents=True, exist_ok=True)
    photos = parse_manifest(args.manifest, args.images_root)
    summary, report = build_parallel(
        photos, str(out), cfg, workers=args.workers, scheduler=args.scheduler, tiles=args.tiles,
        tile_deg=args.tile_deg, resume_dir=args.resume_dir, skip_failed=args.skip_failed,
        progress=not (args.quiet or args.quiet_log),
        sizes_from=args.sizes_from, view="aerial" if args.aerial else "ground")
    for label, why in report.failures:
        print(f"left out: {label}: {why}", file=sys.stderr)
    if args.tiles:
        print(f"tiled database {out}: {len(summary.tiles)} tile(s) of {summary.tile_deg} deg, "
              f"{sum(t.n_scenes for t in summary.tiles.values())} scenes, "
              f"{sum(t.n_photos for t in summary.tiles.values())} photos")
    else:
        print("\n".join(summary.lines()))
    print(f"extracted {len(photos) - len(report.failures)} photo(s) with {report.workers} worker(s)"
          f"{f', {report.from_cache} from the resume folder' if report.from_cache else ''}"
          f"{f', {len(report.failures)} left out' if report.failures else ''}")
    return 0


def _cmd_info(args) -> int:
    from shared.scenedb.tiles import RETRIEVAL, Catalogue, is_tiled, open_tiles

    if (args.db is None) == (args.db_option is None):
        print("scenefix-db info: give the database once: info DB or info --db DB", file=sys.stderr)
        return 2
    args.db = args.db or args.db_option

    if is_tiled(args.db):
        cat = Catalogue.load(args.db)
        with open_tiles(args.db, cache_photos=0) as db:
            s = db.summary()
        model_bytes = (Path(args.db) / RETRIEVAL).stat().st_size
        d = {**s.to_dict(), "path": str(args.db), "tiles": len(cat.tiles), "tile_deg": cat.tile_deg,
             "catalogue_schema": cat.schema, "retrieval_model_bytes": model_bytes}
        if args.json:
            print(json.dumps(d))
        else:
            print(f"tiled database {args.db}: {len(cat.tiles)} tile(s) of {cat.tile_deg} deg "
                  f"(catalogue schema {cat.schema}; the shared {RETRIEVAL} {model_bytes / 1e6:.2f} MB, "
                  "file size below: the tiles)")
            print("\n".join(s.lines()[1:]))
        return 0
    from shared.scenedb.store import SceneDatabase

    with SceneDatabase(args.db, cache_photos=0) as db:
        s = db.summary()
    print(json.dumps(s.to_dict()) if args.json else "\n".join(s.lines()))
    return 0


def _cmd_locate(args) -> int:
    geofence = (args.prior_lat_deg, args.prior_lon_deg, args.radius_m)
    if any(v is not None for v in geofence) and not all(v is not None for v in geofence):
        print(
            "scenefix-db locate: --prior-lat-deg, --prior-lon-deg and --radius-m go together", file=sys.stderr
        )
        return 2
    if args.top_k is not None and args.top_k < 0:
        print("scenefix-db locate: --top-k must be >= 0", file=sys.stderr)
        return 2
    from shared.scenedb.recognise import Recogniser, RecogniserConfig

    cfg = replace(RecogniserConfig(), shortlist_k=None if args.top_k == 0 else args.top_k)
    status = 0
    from shared.scenedb.tiles import is_tiled, open_tiles, tiles_within

    database = args.db
    if is_tiled(args.db) and args.radius_m is not None:  # only the tiles the geofence touches
        from shared.scenedb.tiles import Catalogue

        cat = Catalogue.load(args.db)
        keys = tiles_within(args.prior_lat_deg, args.prior_lon_deg, args.radius_m, cat.tile_deg)
        database = open_tiles(args.db, keys)
    with Recogniser(database, cfg) as rec:
        for image in args.images:
            try:
                res = rec.recognise(
                    image,
                    prior_lat_deg=args.prior_lat_deg,
                    prior_lon_deg=args.prior_lon_deg,
                    radius_m=args.radius_m,
                )
            except (FileNotFoundError, SceneDBError) as exc:
                print(f"scenefix-db locate: {image}: {exc}", file=sys.stderr)
                status = 1
                if args.json:  # every image gets its line
                    reason = "not_found" if isinstance(exc, FileNotFoundError) else "unreadable"
                    print(json.dumps({"image": image, "fix": False, "reason": reason, "detail": str(exc)}),
                          flush=True)
                continue
            if args.json:
                print(json.dumps(res.to_json_dict(image)), flush=True)
            elif res.fix:
                print(
                    f"{image}: FIX scene {res.scene_id} lat {res.lat_deg:.7f} lon {res.lon_deg:.7f} "
                    f"score {res.score:.4f} inliers {res.n_inliers} ({res.latency_ms:.1f} ms)",
                    flush=True,
                )
            else:
                print(f"{image}: no fix ({res.reason}: {res.detail}) ({res.latency_ms:.1f} ms)", flush=True)
    return status


def main(argv: list[str] | None = None) -> int:
    args = parse_command_line(_parser(), argv)
    level = log_level(args.verbose, args.quiet_log, default=logging.WARNING)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    from shared.scenedb.threads import limit_blas_threads

    limit_blas_threads(1)  # small matrix products: one BLAS thread is faster, esp. on a busy CPU
    try:
        # SIGTERM like Ctrl-C (an interrupted build removes its temporary file), only as a program
        with sigterm_as_interrupt(argv is None):
            if args.command == "build":
                return _cmd_build(args)
            if args.command == "info":
                return _cmd_info(args)
            return _cmd_locate(args)
    except (SceneDBError, FileNotFoundError) as exc:
        print(f"scenefix-db {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("scenefix-db: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
