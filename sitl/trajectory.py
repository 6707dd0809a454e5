"""Vehicle motion: the ground vehicle along the route (stops, turns, camera pans) and the UAV
following it (lagging and overtaking), sampled on one 200 Hz time grid.

Ground vehicle: a closed loop through the route's intersections, 2 m right of the centreline,
corners rounded with 6 m arcs; it stops 18 m before every intersection for ``dwell_s`` while its
camera pans left then right (a smooth +-``pan_amplitude`` sweep), then accelerates (trapezoidal
speed profile) to the next stop. Position, velocity, acceleration, heading and yaw rate are
analytic (exact derivatives), so the simulated IMU is consistent with the truth to integration
error. Flat ground: roll = pitch = 0 for the vehicle; the camera head (D435i, IMU inside) is at
``CAMERA_HEIGHT_M`` above the vehicle's reference point and yaws by the pan angle.

UAV: a critically damped second-order follower of a point that moves along the same path
``lead_m(t)`` ahead of the ground vehicle (negative = lagging; it oscillates so the UAV lags and
overtakes), with a lateral swing, at ``altitude_m`` (+- 1 m) above the ground; its yaw turns
towards its velocity (rate-limited) and its roll/pitch are those of a multicopter producing the
required acceleration (thrust along body -z).

Frames: ENU positions/velocities; attitudes as ZYX Euler angles of body (FRD) -> NED; yaw clockwise
from North.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from shared.geometry.rotations import euler_from_R
from shared.geometry.units import GRAVITY_MPS2, wrap_pi
from sitl.world import LANE_OFFSET_M, STOP_BEFORE_NODE_M, World

DT_S = 0.005
"""Base simulation step (200 Hz = the IMU rate); truth.csv is every second sample (100 Hz)."""
TURN_RADIUS_M = 6.0
CRUISE_MPS = 4.0
ACCEL_MPS2 = 0.8
DWELL_S = 7.0
PAN_AMPLITUDE_RAD = math.radians(60.0)
CAMERA_HEIGHT_M = 1.6


@dataclass
class _Prim:
    kind: str  # "line" | "arc"
    s0: float
    length: float
    p0: np.ndarray
    heading0: float
    curvature: float  # 1/m, positive = turning clockwise (right)
    centre: np.ndarray | None = None


class RoutePath:
    """Arc-length parametrised closed path through ``route_nodes_en_m`` (lines + arcs)."""

    def __init__(self, route_nodes_en_m, lane_offset_m: float = LANE_OFFSET_M, radius_m: float = TURN_RADIUS_M):
        nodes = np.asarray(route_nodes_en_m, float)
        n = len(nodes)
        dirs = np.array([(nodes[(i + 1) % n] - nodes[i]) / np.linalg.norm(nodes[(i + 1) % n] - nodes[i])
                         for i in range(n)])
        rights = np.stack([dirs[:, 1], -dirs[:, 0]], axis=1)
        self.nodes = nodes
        self.dirs = dirs
        verts, tan_len, turn = [], [], []
        for i in range(n):
            d_in, d_out = dirs[i - 1], dirs[i]
            cross = d_in[0] * d_out[1] - d_in[1] * d_out[0]  # > 0: left turn (counter-clockwise)
            if abs(cross) < 1e-9:
                verts.append(nodes[i] + lane_offset_m * rights[i])
                tan_len.append(0.0)
                turn.append(0)
            else:
                verts.append(nodes[i] + lane_offset_m * rights[i - 1] + lane_offset_m * rights[i])
                ang = math.acos(float(np.clip(np.dot(d_in, d_out), -1, 1)))
                tan_len.append(radius_m * math.tan(ang / 2))
                turn.append(-1 if cross > 0 else 1)
        self.prims: list[_Prim] = []
        s = 0.0
        self.node_s = np.zeros(n)
        for i in range(n):
            j = (i + 1) % n
            b = verts[i] + tan_len[i] * dirs[i]
            a = verts[j] - tan_len[j] * dirs[i]
            h = math.atan2(dirs[i][0], dirs[i][1])
            L = float(np.linalg.norm(a - b))
            self.prims.append(_Prim("line", s, L, b, h, 0.0))
            s += L
            self.node_s[j] = s  # arc-length where the vehicle enters node j's corner / passes it
            if turn[j]:
                ang = math.acos(float(np.clip(np.dot(dirs[i], dirs[j]), -1, 1)))
                k = turn[j] / radius_m
                centre = a + radius_m * (rights[i] if turn[j] > 0 else -rights[i])
                self.prims.append(_Prim("arc", s, radius_m * ang, a, h, k, centre))
                s += radius_m * ang
        self.length_m = s
        # Stop points: 18 m before each node centre on the incoming street.
        self.stop_s = np.zeros(n)
        for j in range(n):
            i = (j - 1) % n
            line = next(p for p in self.prims if p.kind == "line" and abs(p.s0 + p.length - self.node_s[j]) < 1e-6)
            stop_pt = nodes[j] - STOP_BEFORE_NODE_M * dirs[i] + lane_offset_m * rights[i]
            self.stop_s[j] = line.s0 + float(np.dot(stop_pt - line.p0, dirs[i]))

    def eval(self, s_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions (N, 2) EN m, headings (N,) rad, curvatures (N,) 1/m) at arc lengths ``s_m``
        (wrapped modulo the loop length)."""
        s = np.mod(np.atleast_1d(np.asarray(s_m, float)), self.length_m)
        pos = np.zeros((s.size, 2))
        hdg = np.zeros(s.size)
        kap = np.zeros(s.size)
        for p in self.prims:
            m = (s >= p.s0) & (s < p.s0 + p.length + (1e-9 if p is self.prims[-1] else 0.0))
            if not m.any():
                continue
            ds = s[m] - p.s0
            if p.kind == "line":
                pos[m] = p.p0 + ds[:, None] * np.array([math.sin(p.heading0), math.cos(p.heading0)])
                hdg[m] = p.heading0
            else:
                h = p.heading0 + p.curvature * ds
                R = 1.0 / abs(p.curvature)
                if p.curvature > 0:  # right turn, centre to the right
                    pos[m] = p.centre + R * np.stack([-np.cos(h), np.sin(h)], axis=1)
                else:
                    pos[m] = p.centre + R * np.stack([np.cos(h), -np.sin(h)], axis=1)
                hdg[m] = h
                kap[m] = p.curvature
        return pos, hdg, kap


@dataclass
class Segment:
    t0: float
    t1: float
    kind: str  # "dwell" | "move"
    s0: float
    length: float = 0.0
    v: float = 0.0
    a: float = 0.0
    t_acc: float = 0.0
    t_cruise: float = 0.0


def ground_schedule(path: RoutePath, duration_s: float, start_node: int = 0, cruise_mps: float = CRUISE_MPS,
                    accel_mps2: float = ACCEL_MPS2, dwell_s: float = DWELL_S) -> list[Segment]:
    """Dwell / move segments covering [0, duration_s] (plus one extra)."""
    segs = []
    t = 0.0
    n = len(path.stop_s)
    k = start_node
    s_abs = float(path.stop_s[k])
    while t <= duration_s + dwell_s:
        segs.append(Segment(t, t + dwell_s, "dwell", s_abs))
        t += dwell_s
        nxt = (k + 1) % n
        L = float((path.stop_s[nxt] - path.stop_s[k]) % path.length_m)
        v, a = cruise_mps, accel_mps2
        if L < v * v / a:  # triangular profile
            v = math.sqrt(L * a)
        t_acc = v / a
        t_cruise = (L - v * t_acc) / v
        T = 2 * t_acc + t_cruise
        segs.append(Segment(t, t + T, "move", s_abs, L, v, a, t_acc, t_cruise))
        t += T
        s_abs += L
        k = nxt
    return segs


def pan_sweep(u):
    """The camera head's sweep at a stop, ``u`` = the dwell's fraction (0..1): (pan rad, d pan / d u).
    pan(u) = -k sin(2 pi u) sin^2(pi u): left (negative yaw) then right, smooth ends, its extremes
    +-``PAN_AMPLITUDE_RAD`` (max of sin(2 pi u) sin^2(pi u) = 0.6495...)."""
    k = PAN_AMPLITUDE_RAD / 0.649519052838329
    pan = -k * np.sin(2 * np.pi * u) * np.sin(np.pi * u) ** 2
    dpdu = -k * (2 * np.pi * np.cos(2 * np.pi * u) * np.sin(np.pi * u) ** 2
                 + np.sin(2 * np.pi * u) * 2 * np.sin(np.pi * u) * np.cos(np.pi * u) * np.pi)
    return pan, dpdu


def _eval_schedule(segs: list[Segment], t: np.ndarray):
    """(s, s_dot, s_ddot, pan, pan_rate, stop_index) at times t."""
    s = np.zeros_like(t)
    sd = np.zeros_like(t)
    sdd = np.zeros_like(t)
    pan = np.zeros_like(t)
    pand = np.zeros_like(t)
    seg_idx = np.zeros(t.shape, int)
    for i, g in enumerate(segs):
        m = (t >= g.t0) & (t < g.t1)
        if not m.any():
            continue
        seg_idx[m] = i
        tau = t[m] - g.t0
        if g.kind == "dwell":
            s[m] = g.s0
            u = tau / (g.t1 - g.t0)
            pan[m], dpdu = pan_sweep(u)
            pand[m] = dpdu / (g.t1 - g.t0)
        else:
            ta, tc, v, a = g.t_acc, g.t_cruise, g.v, g.a
            acc = tau < ta
            cru = (tau >= ta) & (tau < ta + tc)
            dec = tau >= ta + tc
            ss = np.zeros_like(tau)
            vv = np.zeros_like(tau)
            aa = np.zeros_like(tau)
            ss[acc] = 0.5 * a * tau[acc] ** 2
            vv[acc] = a * tau[acc]
            aa[acc] = a
            ss[cru] = 0.5 * a * ta ** 2 + v * (tau[cru] - ta)
            vv[cru] = v
            td = tau[dec] - ta - tc
            ss[dec] = 0.5 * a * ta ** 2 + v * tc + v * td - 0.5 * a * td ** 2
            vv[dec] = np.maximum(v - a * td, 0.0)
            aa[dec] = -a
            s[m] = g.s0 + ss
            sd[m] = vv
            sdd[m] = aa
    return s, sd, sdd, pan, pand, seg_idx


@dataclass
class Truth:
    """Ground truth on the 200 Hz grid ``t_s`` (N,). ENU metres / m/s / m/s^2; angles rad.

    ground_*: the ground vehicle's reference point on the ground (pos z = 0); its camera head is
    ``CAMERA_HEIGHT_M`` above it and yaws by ``ground_pan_rad`` relative to the vehicle heading.
    uav_*: the UAV (camera at its centre). gimbal_*: horizon-referenced roll/pitch, vehicle-frame
    yaw (``gimbal_yaw_body_rad``) and earth yaw (``gimbal_yaw_rad``). IMU inputs: ``*_omega_body``
    (N, 3) FRD body rates and ``*_f_body`` (N, 3) specific force, the camera head's for the ground.
    """

    t_s: np.ndarray
    ground_pos_enu: np.ndarray
    ground_vel_enu: np.ndarray
    ground_acc_enu: np.ndarray
    ground_yaw_rad: np.ndarray
    ground_yaw_rate_rad_s: np.ndarray
    ground_pan_rad: np.ndarray
    ground_pan_rate_rad_s: np.ndarray
    ground_omega_body: np.ndarray
    ground_f_body: np.ndarray
    ground_stopped: np.ndarray
    uav_pos_enu: np.ndarray
    uav_vel_enu: np.ndarray
    uav_acc_enu: np.ndarray
    uav_roll_rad: np.ndarray
    uav_pitch_rad: np.ndarray
    uav_yaw_rad: np.ndarray
    uav_omega_body: np.ndarray
    uav_f_body: np.ndarray
    gimbal_roll_rad: np.ndarray = field(default=None)
    gimbal_pitch_rad: np.ndarray = field(default=None)
    gimbal_yaw_body_rad: np.ndarray = field(default=None)
    gimbal_yaw_rad: np.ndarray = field(default=None)
    gimbal_flags: np.ndarray = field(default=None)

    @property
    def ground_cam_pos_enu(self) -> np.ndarray:
        p = self.ground_pos_enu.copy()
        p[:, 2] += CAMERA_HEIGHT_M
        return p

    @property
    def ground_cam_yaw_rad(self) -> np.ndarray:
        return np.mod(self.ground_yaw_rad + self.ground_pan_rad, 2 * np.pi)

    def index(self, t_s: float) -> int:
        """Index of the grid sample at (nearest to) ``t_s``."""
        return int(np.clip(round(t_s / DT_S), 0, len(self.t_s) - 1))


def lead_m(t_s):
    """UAV lead along the path (m): lagging and overtaking, period 50 s."""
    return -6.0 + 18.0 * np.sin(2 * np.pi * np.asarray(t_s) / 50.0)


def simulate_truth(world: World, duration_s: float, altitude_m: float, seed: int) -> Truth:
    """Sample both vehicles on the 200 Hz grid over [0, duration_s] (gimbal fields left None)."""
    path = RoutePath(world.route_nodes_en_m)
    rng = np.random.default_rng([int(seed), 11])
    start = int(rng.integers(0, len(path.stop_s)))
    segs = ground_schedule(path, duration_s, start)
    n = int(round(duration_s / DT_S)) + 1
    t = np.arange(n) * DT_S
    s, sd, sdd, pan, pand, seg_idx = _eval_schedule(segs, t)
    pos2, hdg, kap = path.eval(s)
    fwd = np.stack([np.sin(hdg), np.cos(hdg)], axis=1)
    right = np.stack([np.cos(hdg), -np.sin(hdg)], axis=1)
    vel2 = sd[:, None] * fwd
    acc2 = sdd[:, None] * fwd + (sd ** 2 * kap)[:, None] * right
    yaw_rate = kap * sd
    zeros = np.zeros(n)
    g_pos = np.column_stack([pos2, zeros])
    g_vel = np.column_stack([vel2, zeros])
    g_acc = np.column_stack([acc2, zeros])
    cam_yaw = hdg + pan
    # Camera head IMU: FRD body of the camera (x along the boresight), level.
    a_ned = np.column_stack([acc2[:, 1], acc2[:, 0], zeros])
    f_ned = a_ned - np.array([0.0, 0.0, GRAVITY_MPS2])
    c, sn = np.cos(cam_yaw), np.sin(cam_yaw)
    f_body = np.column_stack([c * f_ned[:, 0] + sn * f_ned[:, 1], -sn * f_ned[:, 0] + c * f_ned[:, 1], f_ned[:, 2]])
    g_omega = np.column_stack([zeros, zeros, yaw_rate + pand])
    stopped = np.array([segs[i].kind == "dwell" for i in seg_idx])

    # UAV follower.
    s_lead = s + lead_m(t)
    tgt2, thdg, _ = path.eval(s_lead)
    lat = 4.0 * np.sin(2 * np.pi * t / 41.0)
    tgt2 = tgt2 + lat[:, None] * np.stack([np.cos(thdg), -np.sin(thdg)], axis=1)
    omega, zeta, a_max, v_max = 1.2, 1.0, 3.0, 10.0
    x = tgt2[0].copy()
    v = np.zeros(2)
    u_pos = np.zeros((n, 2))
    u_vel = np.zeros((n, 2))
    u_acc = np.zeros((n, 2))
    for k in range(n):
        a = omega ** 2 * (tgt2[k] - x) - 2 * zeta * omega * v
        na = np.linalg.norm(a)
        if na > a_max:
            a *= a_max / na
        nv = np.linalg.norm(v + a * DT_S)
        if nv > v_max:
            a = ((v + a * DT_S) * (v_max / nv) - v) / DT_S
        u_pos[k], u_vel[k], u_acc[k] = x, v, a
        x = x + v * DT_S + 0.5 * a * DT_S ** 2
        v = v + a * DT_S
    h_amp, h_per = 1.0, 47.0
    wz = 2 * np.pi / h_per
    up = altitude_m + h_amp * np.sin(wz * t)
    upd = h_amp * wz * np.cos(wz * t)
    updd = -h_amp * wz ** 2 * np.sin(wz * t)
    uav_pos = np.column_stack([u_pos, up])
    uav_vel = np.column_stack([u_vel, upd])
    uav_acc = np.column_stack([u_acc, updd])
    # Yaw towards the velocity, rate limited (first order, tau 1.5 s, 40 deg/s).
    yaw = np.zeros(n)
    yaw_rate_u = np.zeros(n)
    psi = float(thdg[0])
    for k in range(n):
        sp = math.hypot(u_vel[k, 0], u_vel[k, 1])
        des = math.atan2(u_vel[k, 0], u_vel[k, 1]) if sp > 1.5 else psi
        r = max(min(wrap_pi(des - psi) / 1.5, math.radians(40)), -math.radians(40))
        yaw[k] = psi
        yaw_rate_u[k] = r
        psi = wrap_pi(psi + r * DT_S)
    # Tilt from the acceleration: body z along -(a - g) in NED.
    a_ned_u = np.column_stack([uav_acc[:, 1], uav_acc[:, 0], -uav_acc[:, 2]])
    f_ned_u = a_ned_u - np.array([0.0, 0.0, GRAVITY_MPS2])
    Rs = np.zeros((n, 3, 3))
    for k in range(n):
        zb = -f_ned_u[k] / np.linalg.norm(f_ned_u[k])
        xc = np.array([math.cos(yaw[k]), math.sin(yaw[k]), 0.0])
        yb = np.cross(zb, xc)
        yb /= np.linalg.norm(yb)
        xb = np.cross(yb, zb)
        Rs[k] = np.column_stack([xb, yb, zb])
    eul = np.array([euler_from_R(R) for R in Rs])
    dR = np.einsum("nji,njk->nik", Rs[:-1], Rs[1:])  # R_k^T R_{k+1}
    w_b = np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]],
                   axis=1) / (2 * DT_S)
    w_b = np.vstack([w_b, w_b[-1:]])
    f_body_u = np.einsum("nji,nj->ni", Rs, f_ned_u)
    return Truth(t, g_pos, g_vel, g_acc, np.mod(hdg, 2 * np.pi), yaw_rate, pan, pand, g_omega, f_body, stopped,
                 uav_pos, uav_vel, uav_acc, eul[:, 0], eul[:, 1], eul[:, 2], w_b, f_body_u)
