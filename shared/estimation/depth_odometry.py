"""Forward speed from two consecutive RGB-D frames and the gyro's rotation between them: the D435i as
its own wheel odometer. A ground vehicle moves (almost) only along its boresight (the no-side-slip
constraint), so between two frames the scene's points are the previous frame's points (depth ->
3-D), rotated by the camera's rotation (gyro) and shifted by d along the optical axis. The depth
at a pixel alone cannot see that motion in a street (the road and the facades are parallel to it),
the texture can: :func:`forward_motion_photometric` searches the d whose reprojection of the
previous frame's textured points best matches the current grey image (a 1-D direct method).

Camera optical frame: x right, y down, z forward (the depth image's frame). Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.geometry.validation import require_positive


@dataclass(frozen=True)
class ForwardMotion:
    """Translation along the boresight ``d_m`` (positive = forward) between the frames, its
    1-sigma ``sigma_m`` (from the spread of the per-point estimates), the ``n_points`` used; the
    sideways translation ``lateral_m`` (positive = right) with its ``sigma_lateral_m`` where the
    method measures it (:func:`forward_motion_photometric`; NaN / infinite where it does not)."""

    d_m: float
    sigma_m: float
    n_points: int
    lateral_m: float = math.nan
    sigma_lateral_m: float = math.inf


def rotation_from_gyro_frd(omega_frd_rad_s, dt_s) -> np.ndarray:
    """The camera's rotation over a sequence of gyro samples (FRD, rad/s; ``dt_s`` each) as the 3x3
    matrix R with X_now = R X_before for static points in the *optical* frame (x right, y down,
    z forward)."""
    w = np.asarray(omega_frd_rad_s, dtype=float).reshape(-1, 3)
    dts = np.broadcast_to(np.asarray(dt_s, dtype=float), (w.shape[0],))
    R_cam = np.eye(3)  # orientation of the camera now relative to before (optical axes)
    for (wx, wy, wz), dt in zip(w, dts, strict=True):
        R_cam = R_cam @ _rotation_from_rotvec(np.array([wy, wz, wx]) * dt)  # FRD -> optical (right, down, forward)
    return R_cam.T


def _rotation_from_rotvec(theta_rad) -> np.ndarray:
    """The rotation by the vector ``theta_rad`` (its axis, its norm the angle; Rodrigues)."""
    theta = np.asarray(theta_rad, dtype=float)
    a = float(np.linalg.norm(theta))
    if a < 1e-12:
        return np.eye(3)
    k = theta / a
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * Kx + (1 - math.cos(a)) * Kx @ Kx


def forward_motion_from_depth(depth_before_m, depth_now_m, fx_px: float, fy_px: float, cx_px: float, cy_px: float,
                              R_now_from_before, step_px: int = 8, min_depth_m: float = 0.5,
                              max_depth_m: float = 12.0, min_points: int = 200) -> ForwardMotion | None:
    """Translation along the optical axis between two depth images (m, 0 / NaN = invalid) given
    the camera rotation ``R_now_from_before``; None when too few points agree."""
    require_positive(fx_px=fx_px, fy_px=fy_px, step_px=step_px)
    z0 = np.asarray(depth_before_m, dtype=float)
    z1 = np.asarray(depth_now_m, dtype=float)
    if z0.shape != z1.shape or z0.ndim != 2:
        raise ValueError("depth images must be 2-D and of equal shape")
    h, w = z0.shape
    vv, uu = np.mgrid[step_px // 2:h:step_px, step_px // 2:w:step_px]
    z = z0[vv, uu]
    ok = np.isfinite(z) & (z >= min_depth_m) & (z <= max_depth_m)
    if int(ok.sum()) < min_points:
        return None
    u, v, z = uu[ok].astype(float), vv[ok].astype(float), z[ok]
    X = np.stack([(u - cx_px) / fx_px * z, (v - cy_px) / fy_px * z, z])
    Xr = np.asarray(R_now_from_before, dtype=float) @ X
    d = 0.0
    est = None
    for _ in range(3):
        Xc = Xr - np.array([[0.0], [0.0], [d]])
        front = Xc[2] > min_depth_m
        uc = np.round(fx_px * Xc[0, front] / Xc[2, front] + cx_px).astype(int)
        vc = np.round(fy_px * Xc[1, front] / Xc[2, front] + cy_px).astype(int)
        inside = (uc >= 0) & (uc < w) & (vc >= 0) & (vc < h)
        zc = z1[vc[inside], uc[inside]]
        zr = Xr[2, front][inside]
        good = np.isfinite(zc) & (zc >= min_depth_m) & (zc <= max_depth_m)
        diff = zr[good] - zc[good]
        # depth noise grows as z^2: weight the near points (median of the near half)
        near = zr[good] <= np.median(zr[good]) if diff.size else np.zeros(0, bool)
        diff = diff[near]
        if diff.size < min_points // 2:
            return None
        med = float(np.median(diff))
        mad = float(np.median(np.abs(diff - med))) * 1.4826
        inl = np.abs(diff - med) <= 3.0 * max(mad, 0.01)
        if int(inl.sum()) < min_points // 2:
            return None
        d = float(np.median(diff[inl]))
        est = ForwardMotion(d, 1.253 * max(mad, 0.005) / math.sqrt(inl.sum()) + 0.01, int(inl.sum()))
    return est


GN_STARTS = 4
"""Grid minima (at distinct motions) that :func:`forward_motion_photometric` refines besides the standing
point: a road striped every 1 m under a weak irregular texture (the test's) read its 0.5 m motion as 1.5 m
from 2 of them; on the street scenario's driving frames (60 s) 2.1 % of the readings were more than 0.5 m/s
off against 2.6 % from 2, for 10 % more time."""
MOTION_COST_RATIO = 1.8
"""A motion is read only where it explains the images this many times better than standing (the median
absolute residual): on the street scenario's frames (60 s, 5 frames/s) the readings that were right had
2.8x (below 1 m/s) and 3.4x (from 1 m/s) at their 5th percentile, the 12 more than 0.5 m/s off 1.45-7.6x,
5 of them under 2x (the test was 1 / 0.9, and skipped for a sideways-only motion)."""
AMBIGUOUS_COST_RATIO = 1.3
"""... and none of the other fits, at a motion 0.1 m (and 3 sigma) apart, within this of its cost (the
facades' repeated windows, the lane's dashes): with the ratio above, 4-5 % of the readings more than
0.5 m/s off became 2.1-2.5 % (60 s runs, gyro biases 0.002 and 0.01 rad/s), 2-4 of 280 right ones refused."""
GRID_PITCH_SIGMAS = 1.0
"""With the rotation corrected, the grid is also searched at +-this many sigmas of the gyro's pitch: a
driving camera's true minimum is narrow and, with the pitch 1 sigma off, the grid at the gyro's own pitch
missed it (a 0.01 rad/s bias: 34 % of the readings at >= 1 m/s more than 0.5 m/s low, 3.5 % so)."""


def _grid_minima(costs: np.ndarray) -> list[tuple[int, int]]:
    """The local minima (no lower 8-neighbour) of a 2-D cost grid (inf = no value), lowest first."""
    h, w = costs.shape
    padded = np.pad(costs, 1, constant_values=np.inf)
    minima = []
    for i in range(h):
        for j in range(w):
            c = costs[i, j]
            if np.isfinite(c) and c <= padded[i:i + 3, j:j + 3].min():
                minima.append((float(c), i, j))
    return [(i, j) for _, i, j in sorted(minima)]


def _sample(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of a 2-D float image at (u, v) (caller keeps them inside)."""
    u0 = np.floor(u).astype(int)
    v0 = np.floor(v).astype(int)
    a, b = u - u0, v - v0
    return ((1 - a) * (1 - b) * img[v0, u0] + a * (1 - b) * img[v0, u0 + 1] + (1 - a) * b * img[v0 + 1, u0]
            + a * b * img[v0 + 1, u0 + 1])


def forward_motion_photometric(gray_before, depth_before_m, gray_now, fx_px: float, fy_px: float, cx_px: float,
                               cy_px: float, R_now_from_before, d_max_m: float, d_min_m: float = -0.2,
                               step_m: float = 0.01, min_gradient: float = 12.0, max_depth_m: float = 15.0,
                               min_points: int = 150, sigma_rotation_rad: float = 0.0,
                               depth_sigma_at_1m_m: float = 0.0) -> ForwardMotion | None:
    """Translation d along the optical axis between two frames (a 1-D direct method with a lateral
    nuisance term): the previous frame's textured points (gradient >= ``min_gradient``, valid depth)
    are moved by the gyro's rotation and by t = (l, 0, d) (l: the small sideways shift of a turning
    vehicle, which the image cannot tell from forward motion otherwise) and compared with the
    current grey image. A coarse grid over d in [d_min_m, d_max_m] and l in +-15 % of d_max, then
    Gauss-Newton with Huber weights from the standing point and the grid's best minima, the lowest
    cost wins. ``sigma_rotation_rad`` > 0: the gyro's rotation is known to that (1-sigma, about the
    image's x and y axes: its bias over the interval) and the fit also corrects it, with that prior: a
    tilt of 0.001 rad left uncorrected moves the ground's image as forward motion would (a camera
    backing 0.12 m read 0.065 m). ``depth_sigma_at_1m_m`` > 0: each point's depth is taken as noisy
    (1-sigma this times z^2, the D435's) and weighted by what that noise does to its residual: the
    points are chosen on their measured depth (<= ``max_depth_m``), so near the cut those whose depth
    reads short are kept and those reading long dropped, and unweighted their short depths read a camera
    driving 0.8 m per frame on the simulator's street 0.84 % short (0.03 % chosen on the true depth;
    weighted, 0.19 % long). ``sigma_m`` from the Gauss-Newton covariance (d's marginal, at least ``step_m``);
    None when the fit does not converge, is not clearly better than no motion
    (:data:`MOTION_COST_RATIO`) or another fit is nearly as good (:data:`AMBIGUOUS_COST_RATIO`)."""
    require_positive(fx_px=fx_px, fy_px=fy_px, step_m=step_m)
    for name, value in (("sigma_rotation_rad", sigma_rotation_rad), ("depth_sigma_at_1m_m", depth_sigma_at_1m_m)):
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"{name} must be >= 0")
    g0 = np.asarray(gray_before, dtype=float)
    g1 = np.asarray(gray_now, dtype=float)
    z0 = np.asarray(depth_before_m, dtype=float)
    if not (g0.shape == g1.shape == z0.shape) or g0.ndim != 2:
        raise ValueError("grey and depth images must be 2-D and of equal shape")
    h, w = g0.shape
    gx0 = np.zeros_like(g0)
    gy0 = np.zeros_like(g0)
    gx0[:, 1:-1] = 0.5 * (g0[:, 2:] - g0[:, :-2])
    gy0[1:-1, :] = 0.5 * (g0[2:, :] - g0[:-2, :])
    gx1 = np.zeros_like(g1)
    gy1 = np.zeros_like(g1)
    gx1[:, 1:-1] = 0.5 * (g1[:, 2:] - g1[:, :-2])
    gy1[1:-1, :] = 0.5 * (g1[2:, :] - g1[:-2, :])
    vv, uu = np.mgrid[2:h - 2:3, 2:w - 2:3]
    z = z0[vv, uu]
    ok = np.isfinite(z) & (z > 0.5) & (z <= max_depth_m) & (np.hypot(gx0, gy0)[vv, uu] >= min_gradient)
    if int(ok.sum()) < min_points:
        return None
    u, v, z = uu[ok].astype(float), vv[ok].astype(float), z[ok]
    ref = g0[vv[ok], uu[ok]]
    X = np.asarray(R_now_from_before, dtype=float) @ np.stack([(u - cx_px) / fx_px * z, (v - cy_px) / fy_px * z, z])
    n_par = 4 if sigma_rotation_rad > 0.0 else 2  # (d, l) or (d, l, theta_x, theta_y)

    def residuals(p, with_jac: bool = False):
        Xr = X if n_par == 2 or (p[2] == 0.0 and p[3] == 0.0) else _rotation_from_rotvec((p[2], p[3], 0.0)) @ X
        xc, yc, zc = Xr[0] - p[1], Xr[1], Xr[2] - p[0]
        front = zc > 0.3
        uc = fx_px * xc / np.where(front, zc, 1.0) + cx_px
        vc = fy_px * yc / np.where(front, zc, 1.0) + cy_px
        inside = front & (uc >= 0) & (uc < w - 1) & (vc >= 0) & (vc < h - 1)
        if int(inside.sum()) < min_points:
            return None
        uc, vc = uc[inside], vc[inside]
        r = _sample(g1, uc, vc) - ref[inside]
        if not with_jac:
            return r
        xi, yi, zi = xc[inside], yc[inside], zc[inside]
        iz = 1.0 / zi
        gu, gv = _sample(gx1, uc, vc), _sample(gy1, uc, vc)

        def image_jacobian(dx, dy, dz):  # d(grey)/d(parameter) for the camera-frame point moving by (dx, dy, dz)
            return gu * fx_px * (dx - xi * iz * dz) * iz + gv * fy_px * (dy - yi * iz * dz) * iz

        cols = [image_jacobian(0.0, 0.0, -1.0), image_jacobian(-1.0, 0.0, 0.0)]
        xr, yr, zr = Xr[0][inside], Xr[1][inside], Xr[2][inside]
        if n_par == 4:  # a further rotation e_k x X of the rotated point
            cols += [image_jacobian(0.0, -zr, yr), image_jacobian(zr, 0.0, -xr)]
        if depth_sigma_at_1m_m <= 0.0:
            return r, np.stack(cols, axis=1), None
        # each point's grey as its measured depth moves (the point moves along its ray): its depth noise
        # enters the residual through this; depth-independent without translation
        z_in = z[inside]
        j_depth = image_jacobian(xr / z_in, yr / z_in, zr / z_in)
        return r, np.stack(cols, axis=1), j_depth * depth_sigma_at_1m_m * z_in * z_in

    def cost(r) -> float:
        return float(np.median(np.abs(r)))

    span_l = 0.15 * max(d_max_m, 0.05)
    d_grid, l_grid = np.linspace(d_min_m, d_max_m, 17), np.linspace(-span_l, span_l, 5)
    pitches_rad = (0.0,) if n_par == 2 else tuple(k * GRID_PITCH_SIGMAS * sigma_rotation_rad for k in (0, -1, 1))
    D, L = (a.reshape(-1, 1) for a in np.meshgrid(d_grid, l_grid, indexing="ij"))

    def grid_costs(pitch_rad: float) -> np.ndarray:
        """``cost`` at every (d, l) node at once (the loop's numbers: one array call instead of 85)."""
        Xr = X if pitch_rad == 0.0 else _rotation_from_rotvec((pitch_rad, 0.0, 0.0)) @ X
        xc, zc = Xr[0][None, :] - L, Xr[2][None, :] - D
        front = zc > 0.3
        uc = fx_px * xc / np.where(front, zc, 1.0) + cx_px
        vc = fy_px * np.broadcast_to(Xr[1], zc.shape) / np.where(front, zc, 1.0) + cy_px
        inside = front & (uc >= 0) & (uc < w - 1) & (vc >= 0) & (vc < h - 1)
        r = np.full(inside.shape, np.nan)
        r[inside] = _sample(g1, uc[inside], vc[inside]) - np.broadcast_to(ref, inside.shape)[inside]
        ok_nodes = inside.sum(axis=1) >= min_points
        out = np.full(inside.shape[0], np.inf)
        if ok_nodes.any():
            out[ok_nodes] = np.nanmedian(np.abs(r[ok_nodes]), axis=1)
        return out.reshape(d_grid.size, l_grid.size)

    grids = [(pitch, grid_costs(pitch)) for pitch in pitches_rad]
    if not any(np.isfinite(c).any() for _, c in grids):
        return None
    r0 = residuals((0.0, 0.0, 0.0, 0.0))
    c_still = cost(r0) if r0 is not None else math.inf
    # the rotation's prior (information per unit of the residuals' variance, set each iteration)
    prior_info = np.zeros(n_par)
    if n_par == 4:
        prior_info[2:] = 1.0 / sigma_rotation_rad ** 2

    def gauss_newton(d: float, lat: float, pitch: float = 0.0):
        p = np.array([d, lat, pitch, 0.0][:n_par])
        cov = None
        for _ in range(8):
            out = residuals(np.append(p, [0.0, 0.0])[:4], with_jac=True)
            if out is None:
                return None
            r, J, depth_part = out
            k = 1.345 * max(1.4826 * float(np.median(np.abs(r))), 1.0)
            wts = np.where(np.abs(r) <= k, 1.0, k / np.maximum(np.abs(r), 1e-9))
            s2 = max(float(np.sum(wts * r * r) / max(r.size - n_par, 1)), 1e-9)
            if depth_part is not None:  # a point's variance: the image's plus what its depth noise adds
                wts = wts * s2 / (s2 + depth_part * depth_part)
            A = J.T @ (J * wts[:, None]) / s2 + np.diag(prior_info)
            b = J.T @ (wts * r) / s2 + prior_info * p
            try:
                step = -np.linalg.solve(A + np.eye(n_par) * 1e-6 * np.trace(A) / n_par, b)
                cov = np.linalg.inv(A)
            except np.linalg.LinAlgError:
                return None
            p = p + step
            if abs(step[0]) < 1e-4 and abs(step[1]) < 1e-4 and (n_par == 2 or np.all(np.abs(step[2:]) < 1e-5)):
                break
        d, lat = float(p[0]), float(p[1])
        if cov is None or not (d_min_m - 0.1 <= d <= d_max_m + 0.1) or abs(lat) > 2 * span_l + 0.1:
            return None
        r = residuals(np.append(p, [0.0, 0.0])[:4])
        return None if r is None else (cost(r), d, lat, cov)

    # the cost has valleys (forward and sideways motion trade off against a facade to one side) and, with
    # repeated texture (windows, crossing stripes), more than one minimum: Gauss-Newton from the standing
    # point and from the grid's best local minima, the lowest cost wins (from the grid's best node alone it
    # converged 0.3 m sideways while the camera backed 0.08 m: ArduRover reversing onto its waypoint, at
    # twice the cost of the true motion). The minima of all the grids at different motions: a texture that a
    # sideways shift leaves alike (stripes across the road) has a row of equal minima at one d
    minima = sorted((float(c[i, j]), i, j, pitch) for pitch, c in grids for i, j in _grid_minima(c))
    chosen: list = []
    for _, i, j, pitch in minima:
        if len(chosen) < GN_STARTS and all(abs(i - i0) > 1 for i0, _, _ in chosen):
            chosen.append((i, j, pitch))
    starts = [(0.0, 0.0, 0.0)] + [(float(d_grid[i]), float(l_grid[j]), pitch) for i, j, pitch in chosen]
    fits = [f for f in (gauss_newton(*start) for start in starts) if f is not None]
    if not fits:
        return None
    c_fit, d, lat, cov = min(fits, key=lambda f: f[0])
    if math.hypot(d, lat) > 2 * step_m and not c_fit * MOTION_COST_RATIO < c_still:
        return None  # motion not clearly better than standing still: no texture to tell
    sigma_d = math.sqrt(max(cov[0, 0], 0.0))
    if any(abs(f[1] - d) > max(0.1, 3.0 * sigma_d) and f[0] < AMBIGUOUS_COST_RATIO * c_fit for f in fits):
        return None  # another motion explains the images nearly as well: which one is not known
    sigma = max(step_m, 3.0 * sigma_d)
    sigma_lat = max(step_m, 3.0 * math.sqrt(max(cov[1, 1], 0.0)))
    return ForwardMotion(d, sigma, int(ok.sum()), lat, sigma_lat)
