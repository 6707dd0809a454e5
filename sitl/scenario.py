"""``scenefix-sitl scenario``: generate a scenario folder (world, truth, frames, IMU, survey, labels,
tlogs, map). See ``sitl/README.md`` for every file's format.

Everything is a function of the :class:`ScenarioConfig` (seed included): two runs with the same
config write byte-identical files (PNG compression fixed, no wall-clock time anywhere, matplotlib
metadata stripped).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.geometry.camera import yaw_pitch_from_ned
from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_enu, ned_from_enu
from sitl import telemetry
from sitl.assets import SIGN_ID0, TREE_ID0, VEHICLE_HEIGHT_M, VEHICLE_ID0, WorldAssets
from sitl.gimbal import GimbalModel
from sitl.imu import ImuNoise, simulate_imu
from sitl.progress import track
from sitl.render import (
    DEPTH_MAX_M,
    GROUND_INTRINSICS,
    CameraPose,
    RenderResult,
    apply_lighting,
    depth_sigma_m,
    depth_to_z16,
    uav_intrinsics,
)
from sitl.survey import frame_rng, visible_boxes, write_image, write_survey
from sitl.trajectory import CAMERA_HEIGHT_M, DT_S, Truth, simulate_truth
from sitl.world import DEFAULT_ORIGIN, PRESETS, World, generate_world

log = logging.getLogger(__name__)

BASE_RATE_HZ = round(1.0 / DT_S)
LABEL_CLASSES = ("road_sign", "shop_sign", "ground_vehicle")
MIN_LABEL_PX = 60
MIN_LABEL_SIDE_PX = 6


@dataclass
class ScenarioConfig:
    """Scenario parameters (CLI flags of ``scenefix-sitl scenario``)."""

    out: Path
    seed: int = 0
    duration_s: float = 120.0
    altitude_m: float = 50.0
    preset: str = "street"
    ground_fps: float = 10.0
    uav_fps: float = 5.0
    uav_width_px: int = 1280
    uav_height_px: int = 720
    label_every: int = 4
    survey: bool = True
    survey_pans_deg: tuple = (-55.0, -30.0, 0.0, 30.0, 55.0)
    survey_depth: bool = False
    """Also write the survey camera's depth (``photos/*_depth.png``, the ``depth`` manifest column):
    ``scenefix-db build`` then sizes the signs by Eq. 9."""
    aerial_survey_altitude_m: float | None = None
    """Also write an aerial (UAV) survey at this height, ``survey_aerial/`` (:mod:`sitl.aerial_survey`)."""
    gimbal_rate_timeout_s: float | None = 3.0
    origin: GeodeticOrigin = field(default_factory=lambda: DEFAULT_ORIGIN)


@dataclass
class ScenarioSummary:
    out: Path
    seed: int
    preset: str
    duration_s: float
    altitude_m: float
    n_signs: int
    n_scenes: int
    n_ground_frames: int
    n_uav_frames: int
    n_survey_photos: int
    n_label_images: int
    n_uav_tlog_messages: int
    n_ground_tlog_messages: int
    ground_distance_m: float
    uav_distance_m: float
    gps_denied_windows_s: list
    tallest_building_m: float
    elapsed_s: float
    timings_s: dict

    def format(self) -> str:
        lines = [
            f"scenario {self.out}  seed {self.seed}  preset {self.preset}  "
            f"{self.duration_s:.1f} s at {self.altitude_m:.1f} m AGL",
            f"  world      : {self.n_scenes} scenes, {self.n_signs} signs, tallest building "
            f"{self.tallest_building_m:.1f} m",
            f"  trajectory : ground {self.ground_distance_m:.0f} m, UAV {self.uav_distance_m:.0f} m; GPS denied "
            + ", ".join(f"{a:.0f}-{b:.0f} s" for a, b in self.gps_denied_windows_s),
            f"  frames     : {self.n_ground_frames} ground (colour + depth), {self.n_uav_frames} UAV",
            f"  survey     : {self.n_survey_photos} photos; labels: {self.n_label_images} images",
            f"  tlogs      : uav.tlog {self.n_uav_tlog_messages} msgs, ground.tlog {self.n_ground_tlog_messages} msgs",
            f"  time       : {self.elapsed_s:.1f} s ("
            + ", ".join(f"{k} {v:.1f}" for k, v in self.timings_s.items()) + ")",
        ]
        return "\n".join(lines)


def validate_config(cfg: ScenarioConfig) -> World:
    """Check the config and build its world (milliseconds). Raises ``ValueError`` with a clear
    message for an unknown preset, a non-positive duration, an altitude not above the tallest
    building, or bad frame rates / sizes, before any file is written."""
    if cfg.preset not in PRESETS:
        raise ValueError(f"unknown preset {cfg.preset!r}: choose one of {', '.join(PRESETS)}")
    if not (isinstance(cfg.duration_s, (int, float)) and math.isfinite(cfg.duration_s) and cfg.duration_s > 0):
        raise ValueError(f"duration_s must be a positive number of seconds, got {cfg.duration_s!r}")
    if not math.isfinite(cfg.altitude_m):
        raise ValueError(f"altitude_m must be finite, got {cfg.altitude_m!r}")
    for name in ("ground_fps", "uav_fps"):
        fps = getattr(cfg, name)
        if not (fps > 0 and abs(BASE_RATE_HZ / fps - round(BASE_RATE_HZ / fps)) < 1e-9):
            raise ValueError(f"{name} must be > 0 and divide {BASE_RATE_HZ} Hz (e.g. 5, 10, 20), got {fps!r}")
    if cfg.uav_width_px < 32 or cfg.uav_height_px < 32:
        raise ValueError("UAV frame size must be at least 32 x 32 px")
    if cfg.label_every < 1:
        raise ValueError(f"label_every must be >= 1, got {cfg.label_every}")
    world = generate_world(cfg.seed, cfg.preset, cfg.origin)
    if cfg.altitude_m <= world.tallest_building_m:
        raise ValueError(f"altitude_m {cfg.altitude_m:g} m is not above the tallest building "
                         f"({world.tallest_building_m:.1f} m) of this world: fly higher")
    return world


def gps_denied_windows(duration_s: float) -> list[tuple[float, float]]:
    """GPS-denied intervals (s): 30-50 % and 70-85 % of the scenario."""
    return [(round(0.3 * duration_s, 3), round(0.5 * duration_s, 3)),
            (round(0.7 * duration_s, 3), round(0.85 * duration_s, 3))]


# ---- gimbal --------------------------------------------------------------------------------

def track_with_gimbal(truth: Truth, rate_timeout_s: float | None = 3.0, command_every: int = 4) -> GimbalModel:
    """Drive a :class:`GimbalModel` as a companion's ROI tracker would (earth-frame yaw + pitch
    angle targets at the ground vehicle's roof, 50 Hz) and store the gimbal state in ``truth``."""
    g = GimbalModel(rate_timeout_s=rate_timeout_s)
    n = len(truth.t_s)
    out = np.zeros((n, 4))
    flags = np.zeros(n, np.int32)
    yaw = truth.uav_yaw_rad
    yaw_rate = np.gradient(np.unwrap(yaw), DT_S)
    target = truth.ground_pos_enu.copy()
    target[:, 2] = VEHICLE_HEIGHT_M
    for k in range(n):
        if k % command_every == 0:
            d = ned_from_enu(target[k] - truth.uav_pos_enu[k])
            y, p = yaw_pitch_from_ned(d)
            g.set_angles(p, y, yaw_earth=True)
        if k == 0:
            # start on target
            g.pitch_rad = g.pitch_target_rad
            g.yaw_body_rad = math.remainder(g.yaw_target_rad - yaw[0], 2 * math.pi)
        else:
            g.step(truth.t_s[k], DT_S, yaw[k], yaw_rate[k])
        r, p, ye = g.earth_angles(yaw[k])
        out[k] = (r, p, g.yaw_body_rad, ye % (2 * math.pi))
        flags[k] = g.device_flags
    truth.gimbal_roll_rad, truth.gimbal_pitch_rad = out[:, 0], out[:, 1]
    truth.gimbal_yaw_body_rad, truth.gimbal_yaw_rad = out[:, 2], out[:, 3]
    truth.gimbal_flags = flags
    return g


# ---- poses ----------------------------------------------------------------------------------

def ground_camera_pose(truth: Truth, k: int) -> CameraPose:
    p = truth.ground_pos_enu[k].copy()
    p[2] += CAMERA_HEIGHT_M
    yaw = float(np.mod(truth.ground_yaw_rad[k] + truth.ground_pan_rad[k], 2 * np.pi))  # = ground_cam_yaw_rad[k]
    return CameraPose(p, yaw, 0.0, 0.0)


def uav_camera_pose(truth: Truth, k: int) -> CameraPose:
    return CameraPose(truth.uav_pos_enu[k].copy(), float(truth.gimbal_yaw_rad[k]), float(truth.gimbal_pitch_rad[k]),
                      float(truth.gimbal_roll_rad[k]))


# ---- labels -----------------------------------------------------------------------------------

def yolo_lines(res: RenderResult, assets: WorldAssets, include_vehicle: bool, min_side_per_640_px: float = 12.0,
               min_fill: float = 0.5) -> list[str]:
    """The frame's YOLO label lines. A sign is labelled only where it is a detectable object: at
    least ``MIN_LABEL_PX`` visible pixels, the shorter side of its visible box at least
    ``min_side_per_640_px`` px per 640 px of frame width (12 px on the 640 x 480 ground camera, 24 px
    on a 1280-wide UAV frame: the same angular size at any resolution), and its visible pixels filling
    at least ``min_fill`` of that box (not a sign seen edge-on, e.g. the thin diagonal sliver a
    vertical sign is from 50 m above, nor one mostly hidden behind a tree). The ground vehicle (UAV
    frames, ``include_vehicle``) is labelled from 20 visible pixels."""
    H, W = res.ids.shape
    min_side = max(MIN_LABEL_SIDE_PX, min_side_per_640_px * W / 640.0)
    lines = []
    boxes = visible_boxes(res.ids, SIGN_ID0, TREE_ID0, MIN_LABEL_PX)
    for pid, (b, cnt) in sorted(boxes.items()):
        bw, bh = b[2] - b[0], b[3] - b[1]
        if min(bw, bh) < min_side or cnt < min_fill * bw * bh:
            continue  # too small, edge-on or mostly hidden: not a detectable sign
        kind, _sid = assets.id_info[pid]
        lines.append(_yolo(LABEL_CLASSES.index(kind), b, W, H))
    if include_vehicle:
        vb = visible_boxes(np.where((res.ids >= VEHICLE_ID0) & (res.ids < VEHICLE_ID0 + 5), VEHICLE_ID0, -1),
                           VEHICLE_ID0, VEHICLE_ID0 + 1, 20)
        for _pid, (b, _) in vb.items():
            lines.append(_yolo(2, b, W, H))
    return lines


def _yolo(cls: int, b, W: int, H: int) -> str:
    x1, y1, x2, y2 = b
    return f"{cls} {(x1 + x2) / 2 / W:.6f} {(y1 + y2) / 2 / H:.6f} {(x2 - x1) / W:.6f} {(y2 - y1) / H:.6f}"


# ---- main ------------------------------------------------------------------------------------

def generate_scenario(cfg: ScenarioConfig, progress: bool = True) -> ScenarioSummary:
    """Write the scenario folder ``cfg.out``; returns its summary. Raises ``ValueError`` (from
    :func:`validate_config`) before writing anything when the config is bad."""
    t_start = time.perf_counter()
    world = validate_config(cfg)
    out = Path(cfg.out)
    timings: dict[str, float] = {}
    if out.exists():
        for sub in ("frames", "survey", "labels"):
            if (out / sub).exists():
                shutil.rmtree(out / sub)
    for sub in ("frames/ground", "frames/uav", "survey/photos", "labels/images/train", "labels/images/val",
                "labels/labels/train", "labels/labels/val"):
        (out / sub).mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    truth = simulate_truth(world, cfg.duration_s, cfg.altitude_m, cfg.seed)
    track_with_gimbal(truth, cfg.gimbal_rate_timeout_s)
    imu_rng = np.random.default_rng([int(cfg.seed), 21])
    imu = simulate_imu(truth.t_s, truth.ground_omega_body, truth.ground_f_body, imu_rng)
    timings["truth"] = time.perf_counter() - t0
    windows = gps_denied_windows(cfg.duration_s)

    t0 = time.perf_counter()
    write_truth_csv(out / "truth.csv", truth, world.origin)
    write_imu_csv(out / "imu_ground.csv", imu)
    timings["csv"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    assets = WorldAssets(world)
    timings["textures"] = time.perf_counter() - t0
    lighting = "dark" if cfg.preset == "dark" else "light"
    uav_intr = uav_intrinsics(cfg.uav_width_px, cfg.uav_height_px)

    t0 = time.perf_counter()
    n_label = 0
    g_step = int(round(BASE_RATE_HZ / cfg.ground_fps))
    u_step = int(round(BASE_RATE_HZ / cfg.uav_fps))
    g_idx = list(range(0, len(truth.t_s), g_step))
    u_idx = list(range(0, len(truth.t_s), u_step))
    index_rows = []
    for fi, k in enumerate(track(g_idx, "scenario render: ground frames", "frames", progress)):
        pose = ground_camera_pose(truth, k)
        res = assets.ground_renderer.render(pose, GROUND_INTRINSICS)
        rng = frame_rng(cfg.seed, 1, fi)
        colour = apply_lighting(res.colour_bgr, lighting, rng)
        depth = depth_to_z16(res.depth_m, rng)
        name = f"{fi:06d}"
        data = write_image(out / "frames/ground" / f"color_{name}.jpg", colour)
        write_image(out / "frames/ground" / f"depth_{name}.png", depth)
        t_s = float(truth.t_s[k])
        index_rows.append([name, f"{t_s:.3f}", telemetry.time_usec(t_s), *_pose_cols(pose, world.origin)])
        if fi % cfg.label_every == 0:
            n_label += _write_label(out, f"ground_{name}", data, yolo_lines(res, assets, False), fi, cfg)
    _write_index(out / "frames/ground/index.csv", index_rows)
    timings["ground_frames"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    index_rows = []
    for fi, k in enumerate(track(u_idx, "scenario render: UAV frames", "frames", progress)):
        pose = uav_camera_pose(truth, k)
        vp = assets.vehicle_planes(truth.ground_pos_enu[k], float(truth.ground_yaw_rad[k]))
        res = assets.uav_renderer.render(pose, uav_intr, vp, want_depth=False)
        colour = apply_lighting(res.colour_bgr, lighting, frame_rng(cfg.seed, 2, fi))
        name = f"{fi:06d}"
        data = write_image(out / "frames/uav" / f"uav_{name}.jpg", colour)
        t_s = float(truth.t_s[k])
        index_rows.append([name, f"{t_s:.3f}", telemetry.time_usec(t_s), *_pose_cols(pose, world.origin)])
        if fi % cfg.label_every == 0:
            n_label += _write_label(out, f"uav_{name}", data, yolo_lines(res, assets, True), fi, cfg)
    _write_index(out / "frames/uav/index.csv", index_rows)
    timings["uav_frames"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    n_survey = write_survey(out / "survey", world, assets, cfg.survey_pans_deg, progress,
                            depth=cfg.survey_depth) if cfg.survey else 0
    timings["survey"] = time.perf_counter() - t0
    if cfg.aerial_survey_altitude_m is not None:
        from sitl.aerial_survey import write_aerial_survey

        t0 = time.perf_counter()
        if (out / "survey_aerial").exists():
            shutil.rmtree(out / "survey_aerial")
        write_aerial_survey(out / "survey_aerial", world, assets, cfg.aerial_survey_altitude_m, uav_intr,
                            progress=progress)
        timings["aerial_survey"] = time.perf_counter() - t0
    (out / "labels/data.yaml").write_text(
        "# YOLO detector data written by scenefix-sitl; 'path' is relative to this file's folder.\n"
        "path: .\ntrain: images/train\nval: images/val\n"
        "names:\n" + "".join(f"  {i}: {n}\n" for i, n in enumerate(LABEL_CLASSES)))

    t0 = time.perf_counter()
    n_uav_msgs, n_ground_msgs = write_tlogs(out, truth, world, windows, cfg.seed)
    timings["tlogs"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    write_map(out / "map.png", world, truth)
    timings["map"] = time.perf_counter() - t0

    extra = {"scenario": {"seed": cfg.seed, "duration_s": cfg.duration_s, "altitude_m": cfg.altitude_m,
                          "preset": cfg.preset, "lighting": lighting, "ground_fps": cfg.ground_fps,
                          "uav_fps": cfg.uav_fps, "epoch_unix_us": telemetry.EPOCH_UNIX_US,
                          "boot_offset_s": telemetry.BOOT_OFFSET_S, "gps_denied_windows_s": windows,
                          "gimbal_rate_timeout_s": cfg.gimbal_rate_timeout_s},
             "sensors": sensors_json(imu, uav_intr)}
    (out / "world.json").write_text(world.dumps(extra))
    ground_d = float(np.sum(np.linalg.norm(np.diff(truth.ground_pos_enu, axis=0), axis=1)))
    uav_d = float(np.sum(np.linalg.norm(np.diff(truth.uav_pos_enu, axis=0), axis=1)))
    summary = ScenarioSummary(out, cfg.seed, cfg.preset, cfg.duration_s, cfg.altitude_m, len(world.signs),
                              len(world.scenes), len(g_idx), len(u_idx), n_survey, n_label, n_uav_msgs, n_ground_msgs,
                              ground_d, uav_d, windows, world.tallest_building_m, time.perf_counter() - t_start,
                              {k: round(v, 2) for k, v in timings.items()})
    log.info("scenario written to %s in %.1f s", out, summary.elapsed_s)
    return summary


def sensors_json(imu, uav_intr) -> dict:
    gi = GROUND_INTRINSICS
    return {
        "ground_camera": {"model": "RealSense D435 colour-like, depth aligned to colour", "fx_px": gi.fx_px,
                          "fy_px": gi.fy_px, "cx_px": gi.cx_px, "cy_px": gi.cy_px, "width_px": gi.width_px,
                          "height_px": gi.height_px, "height_above_ground_m": CAMERA_HEIGHT_M,
                          "frame": "camera yaw = vehicle heading + pan, pitch 0, roll 0"},
        "ground_depth": {"depth_scale_m": 0.001, "invalid": 0, "max_range_m": DEPTH_MAX_M,
                         "noise": "sigma_m = z^2 * 0.08 / (fx * 0.05)", "sigma_at_5m_m": float(depth_sigma_m(5.0)),
                         "dropout_fraction": 0.02},
        "imu_ground": {"rate_hz": BASE_RATE_HZ, "frame": "FRD of the camera head (x along the boresight)",
                       "accel_sigma_mps2": imu.noise.accel_sigma_mps2, "gyro_sigma_rad_s": imu.noise.gyro_sigma_rad_s,
                       "accel_bias_mps2": imu.accel_bias_mps2.tolist(),
                       "gyro_bias_rad_s": imu.gyro_bias_rad_s.tolist()},
        "imu_autopilots": {"note": "uav.tlog / ground.tlog SCALED_IMU and HIGHRES_IMU: body-frame IMU with white "
                           "noise (accel 0.01 m/s^2, gyro 0.001 rad/s per sample) and constant biases "
                           "(1-sigma 0.02 m/s^2, 0.001 rad/s)"},
        "uav_camera": {"fx_px": uav_intr.fx_px, "fy_px": uav_intr.fy_px, "cx_px": uav_intr.cx_px,
                       "cy_px": uav_intr.cy_px, "width_px": uav_intr.width_px, "height_px": uav_intr.height_px,
                       "hfov_deg": math.degrees(uav_intr.hfov_rad), "mount": "at the UAV centre, on the gimbal"},
        "ground_vehicle_marker": {"aruco_dict": "DICT_4X4_50", "id": 7, "size_m": 1.52,
                                  "roof_height_m": VEHICLE_HEIGHT_M},
    }


def _pose_cols(pose: CameraPose, origin: GeodeticOrigin) -> list[str]:
    lat, lon, alt = geodetic_from_enu(np.asarray(pose.position_enu_m), origin)
    p = pose.position_enu_m
    return [f"{float(lat):.9f}", f"{float(lon):.9f}", f"{float(alt):.3f}", f"{p[0]:.4f}", f"{p[1]:.4f}", f"{p[2]:.4f}",
            f"{pose.yaw_rad % (2 * math.pi):.6f}", f"{pose.pitch_rad:.6f}", f"{pose.roll_rad:.6f}"]


def _write_index(path: Path, rows) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["frame", "t_s", "time_usec", "cam_lat_deg", "cam_lon_deg", "cam_alt_m", "cam_e_m", "cam_n_m",
                    "cam_u_m", "cam_yaw_rad", "cam_pitch_rad", "cam_roll_rad"])
        w.writerows(rows)


def _write_label(out: Path, stem: str, png: bytes, lines: list[str], fi: int, cfg: ScenarioConfig) -> int:
    split = "val" if (fi // cfg.label_every) % 5 == 4 else "train"
    (out / "labels/images" / split / f"{stem}.jpg").write_bytes(png)
    (out / "labels/labels" / split / f"{stem}.txt").write_text("".join(line + "\n" for line in lines))
    return 1


TRUTH_COLUMNS = (
    "t_s", "time_usec",
    "ground_lat_deg", "ground_lon_deg", "ground_alt_m", "ground_e_m", "ground_n_m", "ground_u_m",
    "ground_ve_mps", "ground_vn_mps", "ground_vu_mps", "ground_roll_rad", "ground_pitch_rad", "ground_yaw_rad",
    "ground_cam_yaw_rad", "ground_pan_rad", "ground_stopped",
    "uav_lat_deg", "uav_lon_deg", "uav_alt_m", "uav_e_m", "uav_n_m", "uav_u_m",
    "uav_ve_mps", "uav_vn_mps", "uav_vu_mps", "uav_roll_rad", "uav_pitch_rad", "uav_yaw_rad",
    "gimbal_roll_rad", "gimbal_pitch_rad", "gimbal_yaw_rad", "gimbal_yaw_body_rad",
)


def write_truth_csv(path: Path, truth: Truth, origin: GeodeticOrigin, every: int = 2) -> None:
    """``truth.csv`` at 100 Hz (every 2nd 200 Hz sample). Columns :data:`TRUTH_COLUMNS`; alt_m is
    AMSL (origin alt + ENU up); ground_* is the vehicle's reference point on the ground (its camera
    is 1.6 m above); yaw clockwise from North in [0, 2 pi); gimbal angles earth-frame except
    ``gimbal_yaw_body_rad`` (relative to the UAV heading)."""
    idx = np.arange(0, len(truth.t_s), every)
    glat, glon, galt = geodetic_from_enu(truth.ground_pos_enu[idx], origin)
    ulat, ulon, ualt = geodetic_from_enu(truth.uav_pos_enu[idx], origin)
    buf = io.StringIO()
    buf.write(",".join(TRUTH_COLUMNS) + "\n")
    gp, gv, up, uv = truth.ground_pos_enu, truth.ground_vel_enu, truth.uav_pos_enu, truth.uav_vel_enu
    cam_yaw = truth.ground_cam_yaw_rad  # a computed array: once, not per row (that was O(n^2))
    for j, k in enumerate(idx):
        t = float(truth.t_s[k])
        buf.write(
            f"{t:.3f},{telemetry.time_usec(t)},{glat[j]:.9f},{glon[j]:.9f},{galt[j]:.4f},{gp[k, 0]:.4f},{gp[k, 1]:.4f},"
            f"{gp[k, 2]:.4f},{gv[k, 0]:.4f},{gv[k, 1]:.4f},{gv[k, 2]:.4f},0.000000,0.000000,"
            f"{truth.ground_yaw_rad[k]:.6f},"
            f"{cam_yaw[k]:.6f},{truth.ground_pan_rad[k]:.6f},{int(truth.ground_stopped[k])},"
            f"{ulat[j]:.9f},{ulon[j]:.9f},{ualt[j]:.4f},{up[k, 0]:.4f},{up[k, 1]:.4f},{up[k, 2]:.4f},"
            f"{uv[k, 0]:.4f},{uv[k, 1]:.4f},{uv[k, 2]:.4f},{truth.uav_roll_rad[k]:.6f},{truth.uav_pitch_rad[k]:.6f},"
            f"{truth.uav_yaw_rad[k] % (2 * math.pi):.6f},{truth.gimbal_roll_rad[k]:.6f},"
            f"{truth.gimbal_pitch_rad[k]:.6f},"
            f"{truth.gimbal_yaw_rad[k]:.6f},{truth.gimbal_yaw_body_rad[k]:.6f}\n")
    path.write_text(buf.getvalue())


def write_imu_csv(path: Path, imu) -> None:
    """``imu_ground.csv``: 200 Hz, ``t_s,time_usec,gyro_x_rad_s,gyro_y_rad_s,gyro_z_rad_s,accel_x_mps2,
    accel_y_mps2,accel_z_mps2`` in the camera head's FRD frame (specific force: -9.81 on z at rest)."""
    buf = io.StringIO()
    buf.write("t_s,time_usec,gyro_x_rad_s,gyro_y_rad_s,gyro_z_rad_s,accel_x_mps2,accel_y_mps2,accel_z_mps2\n")
    for t, g, a in zip(imu.t_s, imu.gyro_rad_s, imu.accel_mps2, strict=True):
        buf.write(f"{t:.3f},{telemetry.time_usec(float(t))},{g[0]:.6f},{g[1]:.6f},{g[2]:.6f},"
                  f"{a[0]:.5f},{a[1]:.5f},{a[2]:.5f}\n")
    path.write_text(buf.getvalue())


def write_tlogs(out: Path, truth: Truth, world: World, windows, seed: int) -> tuple[int, int]:
    """``uav.tlog`` (sysid 1, ArduCopter-like with a gimbal) and ``ground.tlog`` (sysid 2,
    ArduRover-like), streams of :data:`telemetry.STREAMS_COPTER` / ``STREAMS_ROVER``. Position,
    velocity and attitude messages carry the truth (a perfect estimator, quantised as MAVLink
    carries it); SCALED_IMU / HIGHRES_IMU carry a noisy IMU (white noise + constant bias)."""
    from sitl.fake_autopilot import gimbal_from_truth, ground_state, uav_state

    counts = []
    for fname, sysid, kind, streams in (("uav.tlog", 1, "copter", telemetry.STREAMS_COPTER),
                                        ("ground.tlog", 2, "rover", telemetry.STREAMS_ROVER)):
        tel = telemetry.VehicleTelemetry(world.origin, kind, windows, np.random.default_rng([int(seed), 31, sysid]))
        mav = telemetry.new_encoder(sysid, 1)
        periods = [(name, max(int(round(BASE_RATE_HZ / hz)), 1)) for name, hz in streams]
        states = [uav_state(truth, k) if kind == "copter" else ground_state(truth, k) for k in range(len(truth.t_s))]
        # The autopilot's own IMU (body frame; for the rover its chassis, not the panning camera).
        imu = simulate_imu(truth.t_s, np.array([st.omega_body_rad_s for st in states]),
                           np.array([st.f_body_mps2 for st in states]), np.random.default_rng([int(seed), 32, sysid]),
                           ImuNoise(0.01, 0.001, 0.02, 0.001))
        with telemetry.TlogWriter(out / fname) as w:
            for k in range(len(truth.t_s)):
                t = float(truth.t_s[k])
                s = states[k]
                s_imu = dataclasses.replace(s, omega_body_rad_s=imu.gyro_rad_s[k], f_body_mps2=imu.accel_mps2[k])
                gimbal = gimbal_from_truth(truth, k) if kind == "copter" else None
                if k == 0 and kind == "copter":
                    w.write(t, telemetry.encode(mav, telemetry.build_stream_message(
                        tel, "GIMBAL_MANAGER_INFORMATION", s, gimbal)))
                for name, per in periods:
                    if k % per == 0:
                        st = s_imu if name in ("SCALED_IMU", "HIGHRES_IMU") else s
                        w.write(t, telemetry.encode(mav, telemetry.build_stream_message(tel, name, st, gimbal)))
            counts.append(w.count)
    return counts[0], counts[1]


def write_map(path: Path, world: World, truth: Truth) -> None:
    """``map.png``: buildings, streets, signs (by kind; chain signs starred), trees, scenes, and
    both trajectories (ground blue, UAV red)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    fig, ax = plt.subplots(figsize=(9, 9), dpi=100)
    x0, x1, y0, y1 = world.extent_m
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="#dfe9d8", zorder=0))
    hw = world.street_half_width_m
    for s in world.streets:
        (ax_, ay), (bx, by) = s["a_en_m"], s["b_en_m"]
        if ax_ == bx:
            ax.add_patch(Rectangle((ax_ - hw, min(ay, by)), 2 * hw, abs(by - ay), color="#9a9a9a", zorder=1))
        else:
            ax.add_patch(Rectangle((min(ax_, bx), ay - hw), abs(bx - ax_), 2 * hw, color="#9a9a9a", zorder=1))
    for b in world.buildings:
        (ex0, ny0), (ex1, ny1) = b["footprint_en_m"]
        shade = 0.85 - 0.5 * b["height_m"] / 30.0
        ax.add_patch(Rectangle((ex0, ny0), ex1 - ex0, ny1 - ny0, facecolor=(shade, shade, min(shade * 1.05, 1.0)),
                               edgecolor="#555555", lw=0.4, zorder=2))
    for t in world.trees:
        ax.plot(*t["base_en_m"], "o", color="#2e7d32", ms=5, zorder=3)
    for s in world.signs:
        c = s["centre_enu_m"]
        if s["chain"]:
            marker, colour = "*", "#ff9800"
        else:
            marker, colour = ("s", "#1565c0") if s["kind"] == "road_sign" else ("D", "#c62828")
        ax.plot(c[0], c[1], marker, color=colour, ms=6, zorder=5)
    for sc in world.scenes:
        ax.text(sc["node_en_m"][0] + 2, sc["node_en_m"][1] + 2, sc["scene_id"], fontsize=7, zorder=6)
    g, u = truth.ground_pos_enu, truth.uav_pos_enu
    ax.plot(g[:, 0], g[:, 1], "-", color="#0d47a1", lw=1.8, label="ground vehicle", zorder=7)
    ax.plot(u[:, 0], u[:, 1], "-", color="#d50000", lw=1.0, label=f"UAV ({u[:, 2].mean():.0f} m AGL)", zorder=8)
    ax.plot(g[0, 0], g[0, 1], "o", color="#0d47a1", ms=8, zorder=9)
    ax.plot(u[0, 0], u[0, 1], "^", color="#d50000", ms=8, zorder=9)
    ax.plot([], [], "D", color="#c62828", label="shop sign")
    ax.plot([], [], "s", color="#1565c0", label="road sign")
    ax.plot([], [], "*", color="#ff9800", label="chain sign (repeated)")
    ax.plot([], [], "o", color="#2e7d32", label="tree")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("East (m)")
    ax.set_ylabel("North (m)")
    ax.set_title(f"scenefix-sitl world seed {world.seed} ({world.preset}), origin "
                 f"{world.origin.lat_deg:.5f}, {world.origin.lon_deg:.5f}")
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
