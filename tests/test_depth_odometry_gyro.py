"""The depth odometer (:func:`shared.estimation.depth_odometry.forward_motion_photometric`) against a
scene ray-cast here, independently of ``sitl.render``: a textured road and a facade beside it, seen by a
pinhole camera 1.6 m up, the second frame's pose known exactly. What is checked is what the real
firmware showed: the gyro's rotation between two frames is not exact (a D435i's BMI055 specifies a zero-rate
offset of +-1 deg/s uncalibrated; the simulator's IMU draws 0.002 rad/s), and a pitch error of 1 mrad moves
the road's image as forward motion would. ArduRover backing 0.12 m onto its waypoint then read 0.065 m, and
standing frames read 0.05-0.2 m/s of false motion; with the rotation corrected by the image
(``sigma_rotation_rad``) both read true. Then the same on the simulator's street, where the grid's best node
alone led the fit 0.3 m sideways (the reading ArduRover's suite run failed on, 2026-12-21)."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from shared.estimation.depth_odometry import forward_motion_photometric

FX = FY = 615.0
CX, CY = 320.0, 240.0
W, H = 640, 480
HEIGHT_M = 1.6
WALL_X_M = -3.0  # the facade: 3 m to the camera's left, along the road


def _texture(a: np.ndarray, b: np.ndarray, seed: int) -> np.ndarray:
    """A grey texture (0-255) of two surface coordinates (m): sines of random wavelengths 0.15-1.5 m."""
    rng = np.random.default_rng(seed)
    g = np.full(a.shape, 128.0)
    for _ in range(12):
        wl = rng.uniform(0.15, 1.5)
        th = rng.uniform(0, math.pi)
        g += rng.uniform(8, 22) * np.sin(2 * math.pi / wl * (a * math.cos(th) + b * math.sin(th)) + rng.uniform(0, 6.3))
    return np.clip(g, 0, 255)


def _render(c_m, R_world_from_cam) -> tuple[np.ndarray, np.ndarray]:
    """(grey, depth m) of the scene from a camera at ``c_m`` (world = the first camera's optical frame:
    x right, y down, z forward), oriented ``R_world_from_cam``: the road y = HEIGHT_M, the facade x = WALL_X_M;
    nothing beyond 40 m (depth 0 there: invalid)."""
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays_cam = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u)])
    rays = np.tensordot(np.asarray(R_world_from_cam, float), rays_cam, axes=1)
    c = np.asarray(c_m, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_road = np.where(rays[1] > 1e-9, (HEIGHT_M - c[1]) / rays[1], np.inf)
        t_wall = np.where(rays[0] < -1e-9, (WALL_X_M - c[0]) / rays[0], np.inf)
    t = np.minimum(t_road, t_wall)
    p = c[:, None, None] + rays * np.where(np.isfinite(t), t, 0.0)
    grey = np.where(t_road <= t_wall, _texture(p[0], p[2], 1), _texture(p[1], p[2], 2))
    depth = t * 1.0  # the ray's z in the camera is 1: t is the depth
    far = ~np.isfinite(t) | (t > 40.0)
    return np.where(far, 200.0, grey), np.where(far, 0.0, depth)


def _rot_x(a: float) -> np.ndarray:
    return Rotation.from_rotvec([a, 0.0, 0.0]).as_matrix()


def _rot_y(a: float) -> np.ndarray:
    return Rotation.from_rotvec([0.0, a, 0.0]).as_matrix()


def _pair(d_m: float, lateral_m: float, R_true) -> tuple:
    """The two frames: the camera moved by (lateral, 0, d) in the *second* camera's axes and turned by
    ``R_true`` (world from the second camera); returns (grey0, depth0, grey1, R_now_from_before_true)."""
    g0, z0 = _render((0.0, 0.0, 0.0), np.eye(3))
    R = np.asarray(R_true, float)
    c = R @ np.array([lateral_m, 0.0, d_m])
    g1, _ = _render(c, R)
    return g0, z0, g1, R.T


def _fit(g0, z0, g1, R_gyro, sigma_rotation_rad):
    return forward_motion_photometric(g0, z0, g1, FX, FY, CX, CY, R_gyro, 2.0, d_min_m=-0.6, step_m=0.025,
                                      sigma_rotation_rad=sigma_rotation_rad)


@pytest.mark.parametrize("d_m", [-0.118, 0.0, 0.4])
def test_a_gyro_pitch_error_is_corrected_by_the_image(d_m):
    """Backing 0.118 m (0.35 m/s over 0.33 s), standing, driving 0.4 m, the camera turning 2 deg of yaw
    meanwhile; the gyro's rotation 1 mrad off in pitch and 0.5 mrad in yaw. Corrected (the prior 3 mrad):
    within 1 cm (and within twice its sigma); trusted, the same pair reads the pitch as motion (measured
    2.5 cm off in each, the old odometer's too)."""
    R_true = _rot_y(math.radians(2.0))
    g0, z0, g1, R_now = _pair(d_m, 0.0, R_true)
    R_gyro = _rot_x(0.001) @ _rot_y(0.0005) @ R_now
    exact = _fit(g0, z0, g1, R_now, 0.0)
    assert exact is not None and abs(exact.d_m - d_m) < 0.01, exact  # the scene and the method agree
    got = _fit(g0, z0, g1, R_gyro, 0.003)
    assert got is not None and abs(got.d_m - d_m) < 0.01 and abs(got.d_m - d_m) < 2 * got.sigma_m, got
    assert abs(got.lateral_m) < 0.02, got
    trusted = _fit(g0, z0, g1, R_gyro, 0.0)
    assert trusted is None or abs(trusted.d_m - d_m) > 0.02, trusted


def test_the_rotation_prior_is_checked():
    g0, z0, g1, R_now = _pair(0.1, 0.0, np.eye(3))
    for bad in (-0.001, math.nan, math.inf):
        with pytest.raises(ValueError, match="sigma_rotation_rad"):
            _fit(g0, z0, g1, R_now, bad)


def test_sideways_motion_is_still_measured_with_the_rotation_corrected():
    """A head panned across the motion (the case ``ground.speed_fusion`` reads sideways speeds for):
    0.07 m to the right, the gyro 1 mrad off in yaw, which alone shifts the image as about 1 cm of
    sideways motion at the facade's 3-10 m would: within 2 cm, the forward reading ~0."""
    g0, z0, g1, R_now = _pair(0.0, 0.07, np.eye(3))
    got = _fit(g0, z0, g1, _rot_y(0.001) @ R_now, 0.003)
    assert got is not None and abs(got.lateral_m - 0.07) < 0.02 and abs(got.d_m) < 0.02, got


def test_the_odometer_reads_ardurover_reversing_on_the_street(tmp_path):
    """The simulator's street (seed 0, where ArduRover's suite run reversed 1.2 m at 0.35-0.45 m/s onto its
    waypoint after the stop, head straight ahead), two frames rendered 0.33 s apart at that place, the camera
    backing 0.118 m, the frames' lighting and depth noise, the gyro 1 mrad off in pitch (the simulated bias
    over the interval). The old odometer read d -0.19 m and 0.24 m sideways here (five noise draws; in the
    firmware run +0.05 m and 0.34 m: the grid's best node, then Gauss-Newton, into the wrong valley); the
    ground unit's odometer (:class:`ground.odometry.DepthOdometer`, its defaults) reads the backing (-0.118 m)
    and no sideways motion."""
    from ground.camera import Frame, ImuSample
    from ground.odometry import DepthOdometer
    from shared.geometry.geodesy import GeodeticOrigin
    from sitl.assets import WorldAssets
    from sitl.render import GROUND_INTRINSICS, CameraPose, apply_lighting, depth_to_z16
    from sitl.trajectory import CAMERA_HEIGHT_M
    from sitl.world import generate_world

    assets = WorldAssets(generate_world(0, "street", GeodeticOrigin(32.060281962, 118.797471844, 10.0)))
    yaw = math.radians(71.0)
    p0 = np.array([-1.49, 126.48, CAMERA_HEIGHT_M])  # ENU, the place of the reading
    back = 0.118
    p1 = p0 - back * np.array([math.sin(yaw), math.cos(yaw), 0.0])
    rng = np.random.default_rng(5)
    frames = []
    for k, p in enumerate((p0, p1)):
        res = assets.ground_renderer.render(CameraPose(p, yaw, 0.0, 0.0), GROUND_INTRINSICS)
        frames.append((apply_lighting(res.colour_bgr, "light", rng), depth_to_z16(res.depth_m, rng), 0.33 * k))
    odo = DepthOdometer()
    # the gyro: 1 mrad of pitch (FRD y) over the interval, 0.002 rad/s at 200 Hz
    gyro = tuple(ImuSample(0.005 * (i + 1), "gyro", (0.0, 0.001 / 0.33, 0.0)) for i in range(66))
    assert odo.process(Frame(0.0, frames[0][0], frames[0][1], 0.001, GROUND_INTRINSICS)) is None
    got = odo.process(Frame(0.33, frames[1][0], frames[1][1], 0.001, GROUND_INTRINSICS, gyro))
    assert got is not None
    assert got.speed_mps == pytest.approx(-back / 0.33, abs=0.06), got
    assert abs(got.lateral_mps) < 0.1, got


def test_depths_chosen_on_their_noisy_value_read_a_driving_camera_short_unless_weighted():
    """The simulator's street (seed 0) at 4 m/s, pairs of frames 0.2 s apart (0.8 m) on straight road, the
    D435-like depth noise (``sitl.render.depth_to_z16``), the gyro exact. The odometer keeps the points whose
    *measured* depth is within 15 m: near the cut those reading short stay and those reading long go, so the
    kept depths are short and the fit reads the motion short (measured over 54 pairs: -0.0069 m mean, -0.0007 m
    with the points chosen on the true depth). Weighted by what its depth noise does to each point
    (``depth_sigma_at_1m_m``, the D435's 0.0026): +0.0015 m (clean depths so weighted: +0.0010 m). Here
    over the first 30 such pairs."""
    import cv2

    from sitl.assets import WorldAssets
    from sitl.render import GROUND_INTRINSICS, depth_to_z16
    from sitl.scenario import ScenarioConfig, ground_camera_pose, validate_config
    from sitl.trajectory import simulate_truth

    world = validate_config(ScenarioConfig(out="unused", seed=0, duration_s=60.0))
    truth = simulate_truth(world, 60.0, ScenarioConfig.altitude_m, 0)
    assets, K = WorldAssets(world), GROUND_INTRINSICS
    errs: dict = {0.0: [], 0.0026: []}
    for k in range(int(12.2 * 200), int(25 * 200), 80):
        if abs(truth.ground_cam_yaw_rad[k + 40] - truth.ground_cam_yaw_rad[k]) > 0.01 or len(errs[0.0]) >= 30:
            continue
        r0 = assets.ground_renderer.render(ground_camera_pose(truth, k), K)
        r1 = assets.ground_renderer.render(ground_camera_pose(truth, k + 40), K)
        g0 = cv2.cvtColor(r0.colour_bgr, cv2.COLOR_BGR2GRAY).astype(float)
        g1 = cv2.cvtColor(r1.colour_bgr, cv2.COLOR_BGR2GRAY).astype(float)
        moved = float(np.hypot(*(truth.ground_pos_enu[k + 40, :2] - truth.ground_pos_enu[k, :2])))
        z0 = depth_to_z16(r0.depth_m, np.random.default_rng(k)) * 0.001
        for ds in errs:
            f = forward_motion_photometric(g0, z0, g1, K.fx_px, K.fy_px, K.cx_px, K.cy_px, np.eye(3), 2.0,
                                           d_min_m=-0.6, step_m=0.025, sigma_rotation_rad=0.003, depth_sigma_at_1m_m=ds)
            if f is not None and abs(f.d_m - moved) < 0.1:  # the readings that are right (gross ones apart)
                errs[ds].append(f.d_m - moved)
    assert len(errs[0.0]) >= 25 and len(errs[0.0026]) >= 25, {k: len(v) for k, v in errs.items()}
    assert np.mean(errs[0.0]) < -0.004, np.mean(errs[0.0])  # the cut's bias, unweighted
    assert abs(np.mean(errs[0.0026])) < 0.003, np.mean(errs[0.0026])


def test_a_motion_the_images_cannot_tell_from_another_is_refused(monkeypatch):
    """A road painted with stripes across it every 1.0 m and nothing else textured: driving 0.5 m, the
    images match as well at 0.5 - 1.0 and 0.5 + 1.0 m (both inside the search). Nothing is read (here no
    fit is clearly better than standing: ``MOTION_COST_RATIO``; the odometer before read 0.155 m, its
    0.9 let it through); the same road with its stripes 2.5 m apart reads the motion."""
    def striped(period_m):
        def texture(a, b, seed):
            return 128.0 + 60.0 * np.sin(2 * math.pi * b / period_m) if seed == 1 else np.full(a.shape, 90.0)
        return texture

    got = {}
    for period in (1.0, 2.5):
        monkeypatch.setattr(sys.modules[__name__], "_texture", striped(period))
        g0, z0, g1, R_now = _pair(0.5, 0.0, np.eye(3))
        got[period] = _fit(g0, z0, g1, R_now, 0.003)
    assert got[1.0] is None, got[1.0]
    assert got[2.5] is not None and abs(got[2.5].d_m - 0.5) < 0.02, got[2.5]


@pytest.mark.parametrize("irregular", [5.0, 2.0])
def test_a_repeated_texture_reads_the_motion_or_nothing(monkeypatch, irregular):
    """The same 1.0 m stripes with a weak irregular texture over them (``irregular`` grey levels against
    the stripes' 50): the true motion (0.5 m) is the best match, its aliases at -0.5 and 1.5 m nearly as
    good. At 5: from the standing point and the grid's two best minima (both at 1.5 m) the fit read 1.5 m;
    from four at distinct motions it reads the motion. At 2 an alias's cost is within 1.3x of the motion's:
    nothing is read (``AMBIGUOUS_COST_RATIO``; without that rule, 0.496 m: a right reading given up, not a
    wrong one given)."""
    base = _texture

    def texture(a, b, seed):
        if seed != 1:
            return np.full(a.shape, 90.0)
        return 128.0 + 50.0 * np.sin(2 * math.pi * b) + irregular * (base(a, b, 7) - 128.0) / 40.0

    monkeypatch.setattr(sys.modules[__name__], "_texture", texture)
    g0, z0, g1, R_now = _pair(0.5, 0.0, np.eye(3))
    got = _fit(g0, z0, g1, R_now, 0.003)
    if irregular >= 5.0:
        assert got is not None and abs(got.d_m - 0.5) < 0.02, got
    else:
        assert got is None, got
