"""Textures and renderable planes of a :class:`~sitl.world.World`, and the ground vehicle's box.

Plane ids in the renderer's id buffer: 0 ground, 1.. facades, ``SIGN_ID0 + k`` for ``world.signs[k]``,
``TREE_ID0 + k`` for trees, ``VEHICLE_ID0 + face`` for the ground vehicle (face 0 = roof with the
ArUco marker).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from sitl import textures
from sitl.render import KIND_FACADE, KIND_GROUND, KIND_SIGN, KIND_TREE, KIND_VEHICLE, Plane, Renderer, build_mips
from sitl.world import World, tree_quad, vertical_quad

log = logging.getLogger(__name__)

SIGN_ID0 = 1000
TREE_ID0 = 2000
VEHICLE_ID0 = 3000

VEHICLE_LENGTH_M = 4.4
VEHICLE_WIDTH_M = 1.9
VEHICLE_HEIGHT_M = 1.5
MARKER_SIZE_M = 1.52
"""Side of the ArUco roof marker's black square (0.8 of its 1.9 m white quiet-zone square)."""


class WorldAssets:
    """Builds (once) every texture of ``world`` and two renderers: ``ground_renderer`` (facades,
    signs, trees, ground) for the ground camera and ``uav_renderer`` (ground orthophoto with painted
    roofs, signs) for the UAV camera, a flat-city model from above."""

    def __init__(self, world: World):
        self.world = world
        seed = world.seed
        log.debug("building textures for world seed %d", seed)
        self.ortho, (ox0, oy1) = textures.ground_orthophoto(world, seed * 7919 + 1)
        res = textures.ORTHO_M_PER_PX
        h, w = self.ortho.shape[:2]
        x1, y0 = ox0 + w * res, oy1 - h * res
        ground_corners = np.array([[ox0, oy1, 0.0], [x1, oy1, 0.0], [x1, y0, 0.0], [ox0, y0, 0.0]])
        ground = Plane(ground_corners, self.ortho, 0, KIND_GROUND, mips=[self.ortho])
        self.id_info: dict[int, tuple[str, str]] = {0: ("ground", "ground")}
        facades = []
        for k, f in enumerate(world.facades):
            tex = textures.facade_texture(f["width_m"], f["height_m"], f["texture_seed"])
            facades.append(Plane(np.array(f["corners_enu_m"]), tex, 1 + k, KIND_FACADE))
            self.id_info[1 + k] = ("facade", f["facade_id"])
        self.sign_textures: dict[str, np.ndarray] = {}
        signs = []
        chain_mips = None
        for k, s in enumerate(world.signs):
            if s["chain"] and chain_mips is not None:
                tex, mips = chain_mips[0], chain_mips
            else:
                tex = textures.sign_texture(s, s["texture_seed"])
                mips = build_mips(tex)
                if s["chain"]:
                    chain_mips = mips
            self.sign_textures[s["sign_id"]] = tex
            signs.append(Plane(np.array(s["corners_enu_m"]), tex, SIGN_ID0 + k, KIND_SIGN, mips=mips))
            self.id_info[SIGN_ID0 + k] = (s["kind"], s["sign_id"])
        trees = []
        for k, t in enumerate(world.trees):
            tex = textures.tree_texture(t["width_m"], t["height_m"], t["texture_seed"])
            trees.append(Plane(tree_quad(t), tex, TREE_ID0 + k, KIND_TREE, two_sided=True))
            self.id_info[TREE_ID0 + k] = ("tree", t["tree_id"])
        self.sign_planes = signs
        self.ground_renderer = Renderer([ground, *facades, *signs, *trees])
        self.uav_renderer = Renderer([ground, *signs])
        self._roof = _roof_texture()
        self._side = _side_texture()
        self._roof_mips = build_mips(self._roof)
        self._side_mips = build_mips(self._side)
        for face in range(5):
            self.id_info[VEHICLE_ID0 + face] = ("ground_vehicle", "GV")

    def vehicle_planes(self, position_enu_m, heading_rad: float) -> list[Plane]:
        """The ground vehicle's box (roof with the ArUco marker + 4 sides) at ``position_enu_m``
        (centre of its footprint on the ground) with ``heading_rad`` (clockwise from North)."""
        return vehicle_planes(position_enu_m, heading_rad, self._roof, self._side, self._roof_mips,
                              self._side_mips)


def vehicle_box_corners(position_enu_m, heading_rad: float) -> dict:
    """ENU corners of the vehicle's faces: ``roof`` [front-left, front-right, rear-right, rear-left]
    at the roof height, and the 4 sides ``[TL, TR, BR, BL]`` as seen from outside."""
    p = np.asarray(position_enu_m, float).copy()
    p[2] = 0.0
    fwd = np.array([math.sin(heading_rad), math.cos(heading_rad), 0.0])
    right = np.array([math.cos(heading_rad), -math.sin(heading_rad), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    L2, W2, Hh = VEHICLE_LENGTH_M / 2, VEHICLE_WIDTH_M / 2, VEHICLE_HEIGHT_M
    top = p + Hh * up
    roof = np.array([top + L2 * fwd - W2 * right, top + L2 * fwd + W2 * right,
                     top - L2 * fwd + W2 * right, top - L2 * fwd - W2 * right])
    mid = p + Hh / 2 * up
    sides = {
        "front": vertical_quad(mid + L2 * fwd, right, VEHICLE_WIDTH_M, Hh),
        "rear": vertical_quad(mid - L2 * fwd, -right, VEHICLE_WIDTH_M, Hh),
        "right": vertical_quad(mid + W2 * right, -fwd, VEHICLE_LENGTH_M, Hh),
        "left": vertical_quad(mid - W2 * right, fwd, VEHICLE_LENGTH_M, Hh),
    }
    return {"roof": roof, **sides}


def marker_corners_enu(position_enu_m, heading_rad: float) -> np.ndarray:
    """ENU corners of the ArUco marker's black square on the roof, in ArUco's corner order
    (top-left, top-right, bottom-right, bottom-left of the marker image; image 'up' = vehicle
    forward)."""
    p = np.asarray(position_enu_m, float).copy()
    fwd = np.array([math.sin(heading_rad), math.cos(heading_rad), 0.0])
    right = np.array([math.cos(heading_rad), -math.sin(heading_rad), 0.0])
    top = np.array([p[0], p[1], VEHICLE_HEIGHT_M])
    h = MARKER_SIZE_M / 2
    return np.array([top + h * fwd - h * right, top + h * fwd + h * right,
                     top - h * fwd + h * right, top - h * fwd - h * right])


def _roof_texture() -> np.ndarray:
    px_per_m = 100
    w, h = int(VEHICLE_WIDTH_M * px_per_m), int(VEHICLE_LENGTH_M * px_per_m)
    img = np.empty((h, w, 3), np.uint8)
    img[:] = (40, 40, 200)
    marker = textures.aruco_roof_texture(w)
    o = (h - w) // 2
    img[o:o + w, :] = marker
    return img


def _side_texture() -> np.ndarray:
    img = np.empty((60, 176, 3), np.uint8)
    img[:] = (40, 40, 200)
    img[8:30, 10:166] = (60, 50, 40)
    img[48:, 20:50] = 20
    img[48:, 126:156] = 20
    return img


def vehicle_planes(position_enu_m, heading_rad, roof, side, roof_mips, side_mips) -> list[Plane]:
    c = vehicle_box_corners(position_enu_m, heading_rad)
    planes = [Plane(c["roof"], roof, VEHICLE_ID0, KIND_VEHICLE, mips=roof_mips)]
    for k, name in enumerate(("front", "rear", "right", "left")):
        planes.append(Plane(c[name], side, VEHICLE_ID0 + 1 + k, KIND_VEHICLE, mips=side_mips))
    return planes
