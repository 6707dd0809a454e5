"""The covariance of a ground scene fix (Eq. 6-8) and the first heading from a scene match.

A scene fix puts the camera at ``landmark - R(heading) [x_b, z]`` (Eq. 8, exact form, for each
ranged feature; the frame's fix is the mean over the scene's features, as the paper averages its
ranges). Its error comes from the depth (RealSense RMS error grows as z^2, Eq. 6: dz = z^2 dd /
(f b)), the lateral offset (x_b = z (u - cx) / fx scales with z), the heading (an error dtheta
moves the fix by range * dtheta across the line of sight) and a floor for everything else
(feature centre vs the surveyed point, survey error). Local ENU / NED metres, heading clockwise
from North in rad. Pure numpy, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from shared.geometry.scene_geometry import heading_change_from_homography
from shared.geometry.units import wrap_2pi
from shared.geometry.validation import require_finite, require_positive


def _R_en_from_cam(heading_rad: float) -> np.ndarray:
    """(right, forward) camera axes -> (E, N) for a level camera at ``heading_rad``."""
    s, c = math.sin(heading_rad), math.cos(heading_rad)
    # columns: right = (cos, -sin), forward = (sin, cos) in (E, N)
    return np.array([[c, s], [-s, c]])


def eq8_fix_covariance_ne(ranges_m, laterals_m, heading_rad: float, sigma_heading_rad: float,
                          depth_sigma_at_1m_m: float, sigma_floor_m: float, range_sigmas_m=None) -> np.ndarray:
    """2x2 (N, E) covariance (m^2) of the mean Eq. 8 fix over features with forward depths
    ``ranges_m`` and lateral offsets ``laterals_m`` (right positive), at ``heading_rad``.

    Per feature: sigma_z = k z^2 (k = ``depth_sigma_at_1m_m``), sigma_x = sigma_z |x_b| / z (x_b is
    computed from z), both independent between features (averaged: / n); the floor and the heading
    error are common to all features (not averaged). Heading: d(camera)/d(theta) = -dR/dtheta m
    with m the mean camera-frame offset. ``range_sigmas_m``: per-feature sigma_z (m) instead of k z^2
    (ranges from the sign's size, Eq. 10)."""
    z = np.atleast_1d(np.asarray(ranges_m, dtype=float))
    xb = np.atleast_1d(np.asarray(laterals_m, dtype=float))
    if z.shape != xb.shape or z.ndim != 1 or z.size == 0:
        raise ValueError("ranges_m and laterals_m must be equal-length, non-empty 1-D")
    require_finite(ranges_m=z, laterals_m=xb, heading_rad=heading_rad)
    require_positive(depth_sigma_at_1m_m=depth_sigma_at_1m_m, sigma_floor_m=sigma_floor_m)
    if not (math.isfinite(sigma_heading_rad) and sigma_heading_rad >= 0):
        raise ValueError(f"sigma_heading_rad must be finite and >= 0, got {sigma_heading_rad}")
    n = z.size
    sz = depth_sigma_at_1m_m * z * z
    if range_sigmas_m is not None:
        sz = np.atleast_1d(np.asarray(range_sigmas_m, dtype=float))
        if sz.shape != z.shape or not np.all(np.isfinite(sz)) or np.any(sz <= 0):
            raise ValueError("range_sigmas_m must be positive, finite and match ranges_m")
    sx = sz * np.abs(xb) / np.maximum(z, 1e-6)
    # rho = corr(x_b, z) = 1 for each feature (x_b = z (u - cx) / fx)
    cov_cam = np.zeros((2, 2))
    for i in range(n):
        cxz = np.sign(xb[i]) * sx[i] * sz[i]
        cov_cam += np.array([[sx[i] ** 2, cxz], [cxz, sz[i] ** 2]])
    cov_cam /= n * n
    R = _R_en_from_cam(heading_rad)
    cov_en = R @ cov_cam @ R.T + np.eye(2) * sigma_floor_m ** 2
    m = np.array([float(np.mean(xb)), float(np.mean(z))])
    h = 1e-6
    dR = (_R_en_from_cam(heading_rad + h) - _R_en_from_cam(heading_rad - h)) / (2 * h)
    j = -(dR @ m)
    cov_en += np.outer(j, j) * sigma_heading_rad ** 2
    P = np.array([[0.0, 1.0], [1.0, 0.0]])  # (E, N) -> (N, E)
    return P @ cov_en @ P.T


def mean_eq8_position_en(landmarks_en_m, ranges_m, laterals_m, heading_rad: float) -> np.ndarray:
    """Eq. 8 for each feature (camera = landmark - R(heading) [x_b, z]) averaged over the
    features: (E, N) m. For one or two features this is Eq. 8 applied to the Eq. 5 centroid with
    the mean range and lateral offset (the paper's form); for more it stays exact where the
    polygon centroid with mean ranges would not."""
    L = np.asarray(landmarks_en_m, dtype=float).reshape(-1, 2)
    z = np.asarray(ranges_m, dtype=float).reshape(-1)
    xb = np.asarray(laterals_m, dtype=float).reshape(-1)
    if L.shape[0] != z.size or z.size != xb.size or z.size == 0:
        raise ValueError("need as many landmarks as ranges and lateral offsets (>= 1)")
    require_finite(landmarks_en_m=L, ranges_m=z, laterals_m=xb, heading_rad=heading_rad)
    R = _R_en_from_cam(heading_rad)
    cams = L - (R @ np.stack([xb, z], axis=0)).T
    return cams.mean(axis=0)


def resection_covariance_ne(rms_residual_m: float, spread_m: float, range_m: float, n_features: int,
                            depth_sigma_at_1m_m: float, sigma_floor_m: float) -> tuple[np.ndarray, float]:
    """(2x2 NE covariance m^2, heading sigma rad) of a 2-D resection (position and heading from
    >= 2 ranged features, :func:`shared.geometry.scene_geometry.camera_pose_from_landmarks`): each point's
    error sigma_p = max(residual, floor, k z^2); heading sigma ~ sqrt(2) sigma_p / spread; the
    position error adds range x heading sigma."""
    require_positive(spread_m=spread_m, range_m=range_m, n_features=n_features,
                     depth_sigma_at_1m_m=depth_sigma_at_1m_m, sigma_floor_m=sigma_floor_m)
    sigma_p = max(float(rms_residual_m), sigma_floor_m, depth_sigma_at_1m_m * range_m * range_m)
    sigma_hdg = math.sqrt(2.0) * sigma_p / spread_m
    s2 = sigma_p ** 2 / n_features + (range_m * sigma_hdg) ** 2 / 2.0 + sigma_floor_m ** 2 / 2.0
    return np.eye(2) * s2, sigma_hdg


def _level_yaw_change(R: np.ndarray) -> tuple[float, float]:
    """(heading change rad, tilt residual rad) of a camera rotation R (live = R ref, optical axes)
    read as a turn about the camera's vertical (y) axis; the residual measures how far R is from
    a pure turn (a level camera turns only about its vertical)."""
    yaw = -math.atan2(R[0, 2], R[2, 2])
    c, s = math.cos(-yaw), math.sin(-yaw)
    Ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    D = R @ Ry.T
    resid = math.acos(max(-1.0, min(1.0, (np.trace(D) - 1.0) / 2.0)))
    return yaw, resid


def heading_from_reference(reference_heading_rad: float, H_query_from_ref, K) -> float:
    """The live camera's heading from the matched reference photo's heading plus the rotation
    about the vertical between the two views, in [0, 2 pi).

    The homography of a plane (a sign) seen from two places is H = K (R - t n^T / d) K^-1: its
    decomposition (up to four (R, t, n) solutions) separates the rotation from the baseline. Kept:
    solutions with the plane in front of the reference camera (n_z < 0); chosen: the one closest to
    a pure turn about the vertical (both cameras are level). Falls back to the rotation-only
    reading (:func:`shared.geometry.scene_geometry.heading_change_from_homography`) when the decomposition
    gives nothing usable."""
    require_finite(reference_heading_rad=reference_heading_rad)
    Hm = np.asarray(H_query_from_ref, dtype=float)
    Km = np.asarray(K, dtype=float)
    best = None
    try:
        import cv2

        n_sol, Rs, _ts, ns = cv2.decomposeHomographyMat(Hm, Km)
        for i in range(n_sol):
            if float(ns[i][2, 0]) >= 0.0:
                continue
            yaw, resid = _level_yaw_change(np.asarray(Rs[i]))
            if best is None or resid < best[1]:
                best = (yaw, resid)
    except Exception:  # noqa: BLE001 - a degenerate homography: fall back below
        best = None
    if best is not None and best[1] < math.radians(10.0):
        return wrap_2pi(reference_heading_rad + best[0])
    return wrap_2pi(reference_heading_rad + heading_change_from_homography(Hm, Km))
