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
