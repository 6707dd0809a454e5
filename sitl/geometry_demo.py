"""The built-in UAV/target scenario of ``scenefix-sitl demo``: the geometry core (Eq. 8, 13-18)
run against an analytic ground truth, with the telemetry quantised exactly as MAVLink carries it
(degE7, mm, float32 quaternions) and, optionally, gimbal-angle noise.

Truth (local NED around a WGS84 origin, flat ground at the origin's altitude):
- the ground vehicle drives North at 3 m/s weaving +/- 15 m East-West;
- the UAV flies ~50 m above ground, lagging 30 m behind and then overtaking, offset to the West,
  yawing with its velocity; its gimbal is locked on the ground vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TextIO

import numpy as np

from shared.estimation.relative_filter import propagate_relative_position
from shared.geometry import units
from shared.geometry.camera import CameraIntrinsics, pixel_from_ned_point, yaw_pitch_from_ned
from shared.geometry.conversion import (
    G_NED_MPS2,
    accel_ned_from_imu,
    eq16_sensitivity_table,
    ground_point_from_pixel,
    height_above_ground_m,
    relative_position_ned_from_look,
    target_geodetic_from_uav,
    uav_geodetic_from_target,
)
from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_ned, ned_from_geodetic
from shared.geometry.rotations import R_ned_from_body_euler, euler_from_quat, quat_from_euler
from shared.geometry.scene_geometry import camera_position_from_landmark, camera_position_quadrant_table

ORIGIN = GeodeticOrigin(-35.3632621, 149.1652374, 584.0)  # ArduPilot SITL's CMAC home
UAV_CAMERA = CameraIntrinsics.from_hfov(1280, 720, math.radians(70.0))


# --- analytic truth -----------------------------------------------------------------------------

def ground_truth_ned(t_s):
    """Ground vehicle position (N, E, D) in m at times ``t_s`` (s)."""
    t = np.asarray(t_s, dtype=float)
    return np.stack([3.0 * t, 15.0 * np.sin(0.08 * t), np.zeros_like(t)], axis=-1)


def ground_accel_ned(t_s):
    t = np.asarray(t_s, dtype=float)
    return np.stack([np.zeros_like(t), -15.0 * 0.0064 * np.sin(0.08 * t), np.zeros_like(t)], axis=-1)


def ground_vel_ned(t_s):
    t = np.asarray(t_s, dtype=float)
    return np.stack([np.full_like(t, 3.0), 15.0 * 0.08 * np.cos(0.08 * t), np.zeros_like(t)], axis=-1)


def uav_truth_ned(t_s):
    """UAV position (N, E, D) in m: lagging 30 m then overtaking, ~50 m above the ground."""
    t = np.asarray(t_s, dtype=float)
    return np.stack([3.0 * t - 30.0 + 45.0 * np.sin(0.05 * t), -20.0 + 10.0 * np.cos(0.07 * t),
                     -(50.0 + 2.0 * np.sin(0.1 * t))], axis=-1)


def uav_vel_ned(t_s):
    t = np.asarray(t_s, dtype=float)
    return np.stack([3.0 + 45.0 * 0.05 * np.cos(0.05 * t), -10.0 * 0.07 * np.sin(0.07 * t),
                     -2.0 * 0.1 * np.cos(0.1 * t)], axis=-1)


def uav_accel_ned(t_s):
    t = np.asarray(t_s, dtype=float)
    return np.stack([-45.0 * 0.0025 * np.sin(0.05 * t), -10.0 * 0.0049 * np.cos(0.07 * t),
                     2.0 * 0.01 * np.sin(0.1 * t)], axis=-1)


def uav_yaw_rad(t_s: float) -> float:
    v = uav_vel_ned(np.array([t_s]))[0]
    return math.atan2(v[1], v[0])


# --- MAVLink-quantised telemetry ------------------------------------------------------------------

@dataclass(frozen=True)
class Telemetry:
    """What the companion decodes at one look, already converted at the link boundary."""

    lat_deg: float
    lon_deg: float
    relative_alt_m: float
    gimbal_yaw_earth_rad: float
    gimbal_pitch_rad: float


def quantised_telemetry(t_s: float, rng: np.random.Generator, gimbal_noise_rad: float) -> Telemetry:
    """UAV position as GLOBAL_POSITION_INT (degE7, mm relative to home) and the gimbal as
    ArduPilot's GIMBAL_DEVICE_ATTITUDE_STATUS (float32 quaternion, yaw in the vehicle frame)."""
    uav = uav_truth_ned(np.array([t_s]))[0]
    tgt = ground_truth_ned(np.array([t_s]))[0]
    yaw_e, pitch = yaw_pitch_from_ned(tgt - uav)
    yaw_e += rng.normal(0.0, gimbal_noise_rad) if gimbal_noise_rad else 0.0
    pitch += rng.normal(0.0, gimbal_noise_rad) if gimbal_noise_rad else 0.0
    vehicle_yaw = uav_yaw_rad(t_s)
    q = quat_from_euler(0.0, pitch, units.wrap_pi(yaw_e - vehicle_yaw)).astype(np.float32)
    lat, lon, alt = geodetic_from_ned(uav, ORIGIN)
    lat_e7, lon_e7 = units.degE7_from_deg(lat), units.degE7_from_deg(lon)
    rel_alt_mm = units.mm_from_m(alt - ORIGIN.alt_m)
    # --- decode, as the companion's link adapter does ---
    _, g_pitch, g_yaw_vehicle = euler_from_quat(q.astype(float))
    return Telemetry(units.deg_from_degE7(lat_e7), units.deg_from_degE7(lon_e7), units.m_from_mm(rel_alt_mm),
                     units.wrap_2pi(g_yaw_vehicle + vehicle_yaw), g_pitch)


def _horizontal_error_m(lat_deg: float, lon_deg: float, truth_ned) -> float:
    p = ned_from_geodetic(lat_deg, lon_deg, ORIGIN.alt_m, ORIGIN)
    return float(math.hypot(p[0] - truth_ned[0], p[1] - truth_ned[1]))


def _rows_static(rng: np.random.Generator, look_times_s) -> list[tuple]:
    rows = []
    for t in look_times_s:
        tgt = ground_truth_ned(np.array([t]))[0]
        uav = uav_truth_ned(np.array([t]))[0]
        for label, noise in (("Eq.16 target<-UAV, exact gimbal", 0.0),
                             ("Eq.16 target<-UAV, gimbal 0.2 deg", math.radians(0.2))):
            tel = quantised_telemetry(t, rng, noise)
            # one datum: AMSL; the ground is the home altitude, the UAV home + relative_alt
            h = height_above_ground_m(tel.relative_alt_m, 0.0)
            lat, lon, _ = target_geodetic_from_uav(tel.lat_deg, tel.lon_deg, ORIGIN.alt_m + h, ORIGIN.alt_m,
                                                   tel.gimbal_yaw_earth_rad, tel.gimbal_pitch_rad)
            est = ned_from_geodetic(lat, lon, ORIGIN.alt_m, ORIGIN)
            rows.append((t, label, tgt[0], tgt[1], est[0], est[1], _horizontal_error_m(lat, lon, tgt)))
        tel = quantised_telemetry(t, rng, 0.0)
        tlat, tlon, _ = geodetic_from_ned(tgt, ORIGIN)
        ulat, ulon, _ = uav_geodetic_from_target(float(tlat), float(tlon), ORIGIN.alt_m,
                                                 ORIGIN.alt_m + tel.relative_alt_m, tel.gimbal_yaw_earth_rad,
                                                 tel.gimbal_pitch_rad)
        est = ned_from_geodetic(ulat, ulon, ORIGIN.alt_m, ORIGIN)
        rows.append((t, "Eq.16 UAV<-target (ground fix)", uav[0], uav[1], est[0], est[1],
                     _horizontal_error_m(ulat, ulon, uav)))
    return rows


def _rows_pixel(look_times_s, lag_s: float = 0.5) -> list[tuple]:
    """The gimbal points where the target was ``lag_s`` ago; the target is off-centre in the
    image, and the general pixel ray (Eq. 13-15) onto the ground plane still finds it."""
    rows = []
    for t in look_times_s:
        tgt = ground_truth_ned(np.array([t]))[0]
        uav = uav_truth_ned(np.array([t]))[0]
        old = ground_truth_ned(np.array([t - lag_s]))[0]
        yaw, pitch = yaw_pitch_from_ned(old - uav)
        uv, valid = pixel_from_ned_point(tgt, uav, UAV_CAMERA, yaw, pitch)
        u, v = np.round(uv, 1)  # a tracker's sub-pixel centroid
        est = ground_point_from_pixel(u, v, UAV_CAMERA, uav, yaw, pitch, 0.0, 0.0)
        rows.append((t, f"Eq.13-16 pixel ({u:.0f},{v:.0f}), lag {lag_s}s", tgt[0], tgt[1], est[0], est[1],
                     float(math.hypot(est[0] - tgt[0], est[1] - tgt[1]))))
    return rows


def _rows_dynamic(rng: np.random.Generator, look_times_s, horizon_s: float = 2.5,
                  accel_noise_mps2: float = 0.05) -> list[tuple]:
    """Eq. 17-18: from each look, propagate the relative position with both IMUs at 100 Hz."""
    rows = []
    for t0 in look_times_s:
        t = t0 + np.arange(0.0, horizon_s + 1e-9, 0.01)
        uav_path, tgt_path = uav_truth_ned(t), ground_truth_ned(t)
        rel_true0 = tgt_path[0] - uav_path[0]
        yaw, pitch = yaw_pitch_from_ned(rel_true0)
        r0 = relative_position_ned_from_look(yaw, pitch, rel_true0[2])
        v0 = ground_vel_ned(np.array([t0]))[0] - uav_vel_ned(np.array([t0]))[0]
        R_g = R_ned_from_body_euler(0.0, 0.0, 0.3)
        R_u = R_ned_from_body_euler(0.05, -0.08, uav_yaw_rad(t0))
        f_g = (ground_accel_ned(t) - G_NED_MPS2) @ R_g + rng.normal(0, accel_noise_mps2, (t.size, 3))
        f_u = (uav_accel_ned(t) - G_NED_MPS2) @ R_u + rng.normal(0, accel_noise_mps2, (t.size, 3))
        a_rel = accel_ned_from_imu(f_g, R_g) - accel_ned_from_imu(f_u, R_u)
        r, _ = propagate_relative_position(r0, v0, t, a_rel)
        est = uav_path[-1] + r[-1]
        stale = uav_path[-1] + r0
        truth = tgt_path[-1]
        rows.append((t[-1], f"Eq.18 propagated {horizon_s}s from look", truth[0], truth[1], est[0], est[1],
                     float(math.hypot(*(est[:2] - truth[:2])))))
        rows.append((t[-1], f"  (stale Eq.16 look, {horizon_s}s old)", truth[0], truth[1], stale[0],
                     stale[1], float(math.hypot(*(stale[:2] - truth[:2])))))
    return rows


def _rows_ground_fix(look_times_s) -> list[tuple]:
    """Eq. 8: the ground camera sees a sign 8 m ahead, 2 m right; depth quantised to 1 mm."""
    rows = []
    for t in look_times_s:
        cam = ground_truth_ned(np.array([t]))[0]
        v = ground_vel_ned(np.array([t]))[0]
        heading = math.atan2(v[1], v[0]) % (2 * math.pi)
        fwd_en = np.array([math.sin(heading), math.cos(heading)])
        right_en = np.array([math.cos(heading), -math.sin(heading)])
        cam_en = np.array([cam[1], cam[0]])
        landmark_en = cam_en + 8.0 * fwd_en + 2.0 * right_en
        z_m, xb_m = round(8.0, 3), round(2.0, 3)
        est = camera_position_from_landmark(landmark_en, z_m, xb_m, heading)
        quad = camera_position_quadrant_table(landmark_en, z_m, xb_m, heading)
        rows.append((t, f"Eq.8 exact, heading {math.degrees(heading):5.1f} deg", cam[0], cam[1], est[1], est[0],
                     float(np.hypot(*(est - cam_en)))))
        rows.append((t, "  (paper's quadrant table)", cam[0], cam[1], quad[1], quad[0],
                     float(np.hypot(*(quad - cam_en)))))
    return rows


def round_trip_max_error_m(n: int = 500, seed: int = 1) -> float:
    """Noise-free Eq. 16 on WGS84, target<-UAV then UAV<-target: worst horizontal error (m)."""
    rng = np.random.default_rng(seed)
    worst = 0.0
    for _ in range(n):
        yaw = rng.uniform(0, 2 * math.pi)
        pitch = -rng.uniform(math.radians(10), math.radians(89))
        h = rng.uniform(10, 150)
        lat, lon, _ = geodetic_from_ned([rng.uniform(-500, 500), rng.uniform(-500, 500), 0.0], ORIGIN)
        tlat, tlon, _ = target_geodetic_from_uav(lat, lon, ORIGIN.alt_m + h, ORIGIN.alt_m, yaw, pitch)
        ulat, ulon, _ = uav_geodetic_from_target(tlat, tlon, ORIGIN.alt_m, ORIGIN.alt_m + h, yaw, pitch)
        p = ned_from_geodetic(ulat, ulon, ORIGIN.alt_m, ORIGIN)
        q = ned_from_geodetic(lat, lon, ORIGIN.alt_m, ORIGIN)
        worst = max(worst, float(math.hypot(p[0] - q[0], p[1] - q[1])))
    return worst


def format_position_table(rows) -> str:
    head = (f"{'t_s':>6}  {'method':<38} {'true_N_m':>9} {'true_E_m':>9} {'calc_N_m':>9} {'calc_E_m':>9} "
            f"{'err_m':>8}")
    lines = [head, "-" * len(head)]
    for t, label, tn, te, cn, ce, err in rows:
        lines.append(f"{t:6.1f}  {label:<38} {tn:9.3f} {te:9.3f} {cn:9.3f} {ce:9.3f} {err:8.3f}")
    return "\n".join(lines)


def format_sensitivity_table(height_m: float = 50.0, pitch_err_deg: float = 1.0, yaw_err_deg: float = 1.0,
                             height_err_m: float = 0.5) -> str:
    rows = eq16_sensitivity_table(height_m, np.radians([90, 75, 60, 45, 30, 20, 15]), math.radians(pitch_err_deg),
                                  math.radians(yaw_err_deg), height_err_m)
    head = (f"{'depression_deg':>14} {'range_m':>8} {'pitch ' + str(pitch_err_deg) + 'deg_m':>13} "
            f"{'yaw ' + str(yaw_err_deg) + 'deg_m':>12} {'height ' + str(height_err_m) + 'm_m':>13} {'total_m':>8}")
    lines = [f"Eq. 16 sensitivity at h = {height_m:.0f} m (1-sigma input errors -> horizontal error)", head,
             "-" * len(head)]
    for r in rows:
        lines.append(f"{math.degrees(r['depression_rad']):14.0f} {r['range_m']:8.2f} {r['err_from_pitch_m']:13.2f} "
                     f"{r['err_from_yaw_m']:12.2f} {r['err_from_height_m']:13.2f} {r['total_m']:8.2f}")
    return "\n".join(lines)


def run(seed: int = 0, out: TextIO | None = None) -> int:
    """Print the true-vs-computed table and the sensitivity table. Returns 0."""
    import sys

    out = out or sys.stdout
    rng = np.random.default_rng(seed)
    looks = [5.0, 20.0, 35.0, 50.0]
    rows = _rows_static(rng, looks) + _rows_pixel(looks) + _rows_dynamic(rng, looks) + _rows_ground_fix(looks)
    print(f"scenefix geometry demo: origin {ORIGIN.lat_deg:.7f}, {ORIGIN.lon_deg:.7f}, "
          f"{ORIGIN.alt_m:.1f} m; UAV camera {UAV_CAMERA.width_px}x{UAV_CAMERA.height_px}, "
          f"HFOV {math.degrees(UAV_CAMERA.hfov_rad):.0f} deg; telemetry quantised as MAVLink (degE7, mm, "
          f"float32 quaternion, vehicle-frame gimbal yaw); seed {seed}", file=out)
    print("\nTrue vs computed positions (local NED around the origin)", file=out)
    print(format_position_table(rows), file=out)
    print(f"\nNoise-free Eq. 16 round trip (UAV -> target -> UAV on WGS84, 500 random geometries): "
          f"max {round_trip_max_error_m() * 1000:.4f} mm", file=out)
    print("", file=out)
    print(format_sensitivity_table(), file=out)
    return 0
