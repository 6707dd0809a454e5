"""The synthetic street world: streets, building facades, signs, trees and scenes.

Frames: local ENU (x East, y North, z Up, metres) anchored at ``World.origin`` (WGS84). A world is
a pure function of ``(seed, preset, origin)``: :func:`generate_world` builds it in milliseconds (no
textures), so scenario arguments can be validated against it (e.g. the tallest building) before
any rendering starts.

Geometry conventions for every textured quad (facades, signs, trees, vehicle faces): four ENU
corners ``[TL, TR, BR, BL]`` as seen from the quad's front side; the texture's pixel (0, 0) lies at
TL, its columns run TL -> TR and its rows TL -> BL. The front normal is ``(BL - TL) x (TR - TL)``
normalised.

Layout: a grid of streets at multiples of the block pitch ``block_m`` (5 x 5 streets, indices
-1..3); the vehicles drive the inner 3 x 3 intersections ("nodes"), and every inner node is one
scene of the scene database with 1-5 signs around it (shop signs on the corner facades, a road
sign on a pole at the corner) in priority order: unique shop signs first (larger first), then road
signs, then chain-store signs (repeated across scenes: the paper's "convenience store chain").
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from shared.geometry.geodesy import GeodeticOrigin, geodetic_from_enu

PRESETS = ("street", "occluded", "dark")
"""Scenario presets: ``street`` (daylight, decorative trees away from the signs), ``occluded``
(trees between the ground camera's stops and some signs, Fig. 14), ``dark`` (night lighting,
Tables 1-2)."""

DEFAULT_ORIGIN = GeodeticOrigin(32.0603, 118.7969, 10.0)
"""Default WGS84 anchor of the local ENU frame (alt_m is AMSL of the street level)."""

STREET_HALF_WIDTH_M = 6.0
SIDEWALK_M = 3.0
LANE_OFFSET_M = 2.0
"""The ground vehicle drives 2 m right of the street centreline."""
STOP_BEFORE_NODE_M = 18.0
"""The ground vehicle stops this far before each intersection centre and pans its camera."""
MAX_BUILDING_HEIGHT_M = 30.0

_SHOP_WORDS = ("NOODLE", "BAKERY", "PHARMA", "TEA", "BOOKS", "FLORA", "OPTIK", "SUSHI", "CAFE", "SHOES",
               "PIZZA", "DENTAL", "PHONE", "HOTEL", "BANK", "GYM", "TOYS", "MUSIC", "DUMPLING", "JEWEL",
               "TAILOR", "BIKES", "SALON", "KEBAB", "LAUNDRY", "PAPER", "CLOCKS", "BURGER", "RAMEN", "PETS",
               "GAMES", "WOK", "CANDY", "LAMPS", "MARKET", "FISH", "VISION", "PRINT", "RADIO", "DELI")
_ADJ = ("GOLDEN", "BLUE", "LUCKY", "ROYAL", "HAPPY", "GREEN", "SUNNY", "STAR", "JADE", "RED", "NEW", "OLD",
        "CITY", "EAST", "WEST", "MOON", "PEARL", "RIVER", "SILK", "TIGER")
_STREET_NAMES = ("ELM", "OAK", "PINE", "CEDAR", "MAPLE", "BIRCH", "ASH", "WILLOW", "LOTUS", "PLUM")
_PATTERNS = ("plain", "stripes", "checker", "dots")
_LOGOS = ("circle", "triangle", "diamond", "star")
CHAIN_SPEC = {"text": "QUIKMART", "subtext": "24H  OPEN", "bg_bgr": [40, 150, 30], "fg_bgr": [250, 250, 250],
              "accent_bgr": [0, 140, 255], "pattern": "stripes", "logo": "star", "font": 1,
              "width_m": 3.2, "height_m": 0.9, "texture_seed": 424242}
"""The repeated chain-store sign: identical texture wherever it appears."""


def quad_normal(corners_enu) -> np.ndarray:
    """Front normal (unit, ENU) of a ``[TL, TR, BR, BL]`` quad."""
    c = np.asarray(corners_enu, float)
    n = np.cross(c[3] - c[0], c[1] - c[0])
    return n / np.linalg.norm(n)


def vertical_quad(centre_enu, right_enu, width_m: float, height_m: float) -> np.ndarray:
    """``[TL, TR, BR, BL]`` of an upright rectangle centred at ``centre_enu`` whose horizontal
    'right' direction (as seen from the front) is ``right_enu``."""
    c = np.asarray(centre_enu, float)
    r = np.asarray(right_enu, float)
    r = r / np.linalg.norm(r)
    up = np.array([0.0, 0.0, 1.0])
    hw, hh = width_m / 2.0, height_m / 2.0
    return np.array([c - hw * r + hh * up, c + hw * r + hh * up, c + hw * r - hh * up, c - hw * r - hh * up])


@dataclass
class World:
    """A generated world. Lists hold plain dicts (JSON-ready); arrays are ENU metres."""

    seed: int
    preset: str
    origin: GeodeticOrigin
    block_m: float
    street_half_width_m: float = STREET_HALF_WIDTH_M
    sidewalk_m: float = SIDEWALK_M
    streets: list = field(default_factory=list)
    nodes_en_m: list = field(default_factory=list)
    inner_nodes: list = field(default_factory=list)
    buildings: list = field(default_factory=list)
    facades: list = field(default_factory=list)
    signs: list = field(default_factory=list)
    trees: list = field(default_factory=list)
    scenes: list = field(default_factory=list)
    route_nodes_en_m: list = field(default_factory=list)
    extent_m: tuple = (0.0, 0.0, 0.0, 0.0)

    @property
    def tallest_building_m(self) -> float:
        return max(b["height_m"] for b in self.buildings)

    def sign_by_id(self, sign_id: str) -> dict:
        for s in self.signs:
            if s["sign_id"] == sign_id:
                return s
        raise KeyError(sign_id)

    def to_json_dict(self) -> dict:
        """The ``world.json`` content (see ``sitl/README.md``)."""
        signs = []
        for s in self.signs:
            corners = np.asarray(s["corners_enu_m"])
            lat, lon, alt = geodetic_from_enu(corners, self.origin)
            clat, clon, calt = geodetic_from_enu(np.asarray(s["centre_enu_m"]), self.origin)
            d = {k: v for k, v in s.items()}
            d["corners_wgs84"] = [[round(float(a), 9), round(float(b), 9), round(float(c), 4)]
                                  for a, b, c in zip(lat, lon, alt, strict=True)]
            d["centre_wgs84"] = [round(float(clat), 9), round(float(clon), 9), round(float(calt), 4)]
            signs.append(d)
        scenes = []
        for sc in self.scenes:
            lat, lon, _ = geodetic_from_enu(np.array([*sc["node_en_m"], 0.0]), self.origin)
            scenes.append({**sc, "node_lat_deg": round(float(lat), 9), "node_lon_deg": round(float(lon), 9)})
        return {
            "schema": "scenefix-sitl-world/1",
            "seed": self.seed,
            "preset": self.preset,
            "origin": {"lat_deg": self.origin.lat_deg, "lon_deg": self.origin.lon_deg,
                       "alt_m": self.origin.alt_m, "frame": "ENU x East y North z Up, metres"},
            "block_m": self.block_m,
            "street_half_width_m": self.street_half_width_m,
            "sidewalk_m": self.sidewalk_m,
            "extent_en_m": list(self.extent_m),
            "tallest_building_m": self.tallest_building_m,
            "streets": self.streets,
            "nodes_en_m": self.nodes_en_m,
            "route_nodes_en_m": self.route_nodes_en_m,
            "buildings": self.buildings,
            "signs": signs,
            "trees": self.trees,
            "scenes": scenes,
        }

    def dumps(self, extra: dict | None = None) -> str:
        d = self.to_json_dict()
        if extra:
            d.update(extra)
        return json.dumps(_round_floats(d), indent=1, sort_keys=False)


def _round_floats(x, nd: int = 6):
    if isinstance(x, float):
        return round(x, nd)
    if isinstance(x, dict):
        return {k: (v if k.endswith("_wgs84") else _round_floats(v, nd)) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_round_floats(v, nd) for v in x]
    if isinstance(x, np.ndarray):
        return _round_floats(x.tolist(), nd)
    if isinstance(x, (np.floating,)):
        return round(float(x), nd)
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


def _sign_spec(rng: np.random.Generator, text: str, subtext: str, kind: str, width_m: float,
               height_m: float) -> dict:
    bg = [int(v) for v in rng.integers(0, 256, 3)]
    lum = 0.114 * bg[0] + 0.587 * bg[1] + 0.299 * bg[2]
    fg = [20, 20, 20] if lum > 128 else [245, 245, 245]
    accent = [int(v) for v in rng.integers(0, 256, 3)]
    return {"text": text, "subtext": subtext, "bg_bgr": bg, "fg_bgr": fg, "accent_bgr": accent,
            "pattern": str(rng.choice(_PATTERNS)), "logo": str(rng.choice(_LOGOS)),
            "font": int(rng.integers(0, 4)), "kind": kind, "width_m": round(float(width_m), 3),
            "height_m": round(float(height_m), 3), "texture_seed": int(rng.integers(0, 2**31 - 1))}


ROUTES = (
    [(0, 0), (1, 0), (2, 0), (2, 1), (2, 2), (1, 2), (0, 2), (0, 1)],
    [(0, 0), (1, 0), (1, 1), (2, 1), (2, 2), (1, 2), (0, 2), (0, 1)],
    [(0, 0), (0, 1), (1, 1), (1, 2), (2, 2), (2, 1), (2, 0), (1, 0)],
)
"""Candidate closed loops over the inner 3 x 3 nodes (i, j) -> ENU (i * block_m, j * block_m)."""


def generate_world(seed: int, preset: str = "street", origin: GeodeticOrigin = DEFAULT_ORIGIN) -> World:
    """Build the world for ``seed`` and ``preset`` (one of :data:`PRESETS`); deterministic.

    Raises ``ValueError`` for an unknown preset.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: choose one of {', '.join(PRESETS)}")
    rng = np.random.default_rng([int(seed), 3])
    B = float(rng.choice([64.0, 68.0, 72.0, 76.0]))
    half, walk = STREET_HALF_WIDTH_M, SIDEWALK_M
    edge = half + walk
    w = World(seed=int(seed), preset=preset, origin=origin, block_m=B)
    ks = range(-1, 4)
    lo, hi = -B - 25.0, 3 * B + 25.0
    w.extent_m = (lo, hi, lo, hi)
    for k in ks:
        w.streets.append({"name": f"{_STREET_NAMES[k + 1]} AVE", "a_en_m": [k * B, lo], "b_en_m": [k * B, hi]})
        w.streets.append({"name": f"{_STREET_NAMES[k + 6]} ST", "a_en_m": [lo, k * B], "b_en_m": [hi, k * B]})
    w.nodes_en_m = [[i * B, j * B] for i in ks for j in ks]
    w.inner_nodes = [[i * B, j * B] for i in range(3) for j in range(3)]

    # Buildings: every block split into nx x ny boxes; facades only on the block perimeter.
    bid = 0
    for bi in range(-1, 3):
        for bj in range(-1, 3):
            x0, x1 = bi * B + edge, (bi + 1) * B - edge
            y0, y1 = bj * B + edge, (bj + 1) * B - edge
            nx, ny = int(rng.integers(2, 4)), int(rng.integers(2, 4))
            xs = np.sort(np.concatenate([[x0, x1], rng.uniform(x0 + 12, x1 - 12, nx - 1)]))
            ys = np.sort(np.concatenate([[y0, y1], rng.uniform(y0 + 12, y1 - 12, ny - 1)]))
            for a in range(nx):
                for b in range(ny):
                    bx0, bx1, by0, by1 = float(xs[a]), float(xs[a + 1]), float(ys[b]), float(ys[b + 1])
                    h = float(rng.uniform(8.0, MAX_BUILDING_HEIGHT_M))
                    roof = [int(v) for v in rng.integers(60, 200, 3)]
                    bld = {"building_id": f"B{bid:03d}", "footprint_en_m": [[bx0, by0], [bx1, by1]],
                           "height_m": round(h, 3), "roof_bgr": roof, "facade_ids": []}
                    sides = []
                    if b == 0:  # south face, normal -y: right dir (as seen from south) = +x
                        sides.append(("S", [bx0, by0], [bx1, by0]))
                    if b == ny - 1:  # north face, seen from north: right = -x
                        sides.append(("N", [bx1, by1], [bx0, by1]))
                    if a == 0:  # west face, seen from west: right = -y
                        sides.append(("W", [bx0, by1], [bx0, by0]))
                    if a == nx - 1:  # east face, seen from east: right = +y
                        sides.append(("E", [bx1, by0], [bx1, by1]))
                    for side, pl, pr in sides:
                        fid = f"F{len(w.facades):04d}"
                        corners = [[pl[0], pl[1], h], [pr[0], pr[1], h], [pr[0], pr[1], 0.0], [pl[0], pl[1], 0.0]]
                        w.facades.append({"facade_id": fid, "building_id": bld["building_id"], "side": side,
                                          "corners_enu_m": corners,
                                          "width_m": round(math.hypot(pr[0] - pl[0], pr[1] - pl[1]), 4),
                                          "height_m": round(h, 4),
                                          "texture_seed": int(rng.integers(0, 2**31 - 1))})
                        bld["facade_ids"].append(fid)
                    w.buildings.append(bld)
                    bid += 1

    route = ROUTES[int(rng.integers(0, len(ROUTES)))]
    if rng.random() < 0.5:
        route = [route[0]] + list(reversed(route[1:]))
    w.route_nodes_en_m = [[i * B, j * B] for i, j in route]

    # Signs around every inner node.
    words = list(rng.permutation(len(_SHOP_WORDS)))
    adjs = list(rng.permutation(len(_ADJ)))
    chain_nodes = set(int(v) for v in rng.choice(9, size=3, replace=False))
    sign_count = 0
    for ni, (nx_, ny_) in enumerate(w.inner_nodes):
        scene_id = f"SC{ni:02d}"
        # 8 slots: (block quadrant sx, sy) x (facade facing the N-S street or the E-W street).
        slots = []
        for sx in (-1, 1):
            for sy in (-1, 1):
                slots.append((sx, sy, "ns"))
                slots.append((sx, sy, "ew"))
        order = rng.permutation(len(slots))
        n_shop = int(rng.integers(1, 4))
        has_chain = ni in chain_nodes
        n_road = int(rng.random() < 0.7)
        chosen = [slots[k] for k in order[:n_shop + int(has_chain)]]
        scene_signs = []
        for si, (sx, sy, street) in enumerate(chosen):
            is_chain = has_chain and si == len(chosen) - 1
            if is_chain:
                spec = {k: (list(v) if isinstance(v, list) else v) for k, v in CHAIN_SPEC.items()}
                spec["kind"] = "shop_sign"
            else:
                word = _SHOP_WORDS[words.pop() % len(_SHOP_WORDS)] if words else f"SHOP{sign_count}"
                adj = _ADJ[adjs.pop() % len(_ADJ)] if adjs else ""
                spec = _sign_spec(rng, f"{adj} {word}".strip(), f"No.{int(rng.integers(10, 999))}",
                                  "shop_sign", rng.uniform(2.6, 4.0), rng.uniform(0.7, 1.1))
            along = float(rng.uniform(2.0, 5.0)) + spec["width_m"] / 2.0
            zc = float(rng.uniform(3.4, 4.4))
            if street == "ns":
                # facade parallel to the N-S street x = nx_, of the block in quadrant (sx, sy)
                centre = [nx_ + sx * (edge - 0.06), ny_ + sy * (edge + along), zc]
                normal = np.array([-sx, 0.0, 0.0])
            else:
                centre = [nx_ + sx * (edge + along), ny_ + sy * (edge - 0.06), zc]
                normal = np.array([0.0, -sy, 0.0])
            right = np.cross(np.array([0.0, 0.0, 1.0]), normal)  # right as seen from the front
            corners = vertical_quad(centre, right, spec["width_m"], spec["height_m"])
            sid = f"S{sign_count:03d}"
            sign_count += 1
            scene_signs.append({"sign_id": sid, **spec, "chain": bool(is_chain), "scene_id": scene_id,
                                "centre_enu_m": [round(float(v), 4) for v in centre],
                                "normal_enu": [float(v) for v in normal],
                                "corners_enu_m": np.round(corners, 4).tolist()})
        for _ in range(n_road):
            # Road sign on a pole at a corner, facing traffic approaching along one street.
            sx, sy = int(rng.choice([-1, 1])), int(rng.choice([-1, 1]))
            along_ns = bool(rng.random() < 0.5)
            if along_ns:  # traffic on the N-S street approaching from side sy, driving on its right
                approach_dir = np.array([0.0, -sy, 0.0])  # direction of travel
                right_of_travel = np.array([-approach_dir[1], approach_dir[0], 0.0]) * -1
                pos_xy = np.array([nx_, ny_ + sy * edge]) + right_of_travel[:2] * (half + 0.6)
            else:
                approach_dir = np.array([-sx, 0.0, 0.0])
                right_of_travel = np.array([-approach_dir[1], approach_dir[0], 0.0]) * -1
                pos_xy = np.array([nx_ + sx * edge, ny_]) + right_of_travel[:2] * (half + 0.6)
            normal = -approach_dir
            right = np.cross(np.array([0.0, 0.0, 1.0]), normal)
            name = _STREET_NAMES[int(rng.integers(0, len(_STREET_NAMES)))]
            spec = _sign_spec(rng, f"{name} {int(rng.integers(1, 99))}", f"{int(rng.integers(100, 999))}m",
                              "road_sign", 1.2, 0.6)
            centre = [float(pos_xy[0]), float(pos_xy[1]), 2.6]
            corners = vertical_quad(centre, right, spec["width_m"], spec["height_m"])
            sid = f"S{sign_count:03d}"
            sign_count += 1
            scene_signs.append({"sign_id": sid, **spec, "chain": False, "scene_id": scene_id,
                                "centre_enu_m": [round(float(v), 4) for v in centre],
                                "normal_enu": [float(v) for v in normal],
                                "corners_enu_m": np.round(corners, 4).tolist()})
        # Priority: unique shop signs by area, then road signs, then chain signs.
        def prio(s):
            return (2 if s["chain"] else (1 if s["kind"] == "road_sign" else 0), -s["width_m"] * s["height_m"])
        scene_signs.sort(key=prio)
        scene_signs = scene_signs[:5]
        for p, s in enumerate(scene_signs):
            s["priority"] = p + 1
        w.signs.extend(scene_signs)
        w.scenes.append({"scene_id": scene_id, "node_en_m": [nx_, ny_],
                         "sign_ids": [s["sign_id"] for s in scene_signs]})

    _place_trees(w, rng)
    return w


def stop_points(world: World, node_en_m, approach_dir_en) -> np.ndarray:
    """Camera stop position (E, N) for a vehicle approaching ``node_en_m`` along unit
    ``approach_dir_en`` (its direction of travel): 18 m before the node, 2 m right of centre."""
    d = np.asarray(approach_dir_en, float)
    right = np.array([d[1], -d[0]])
    return np.asarray(node_en_m, float) - STOP_BEFORE_NODE_M * d + LANE_OFFSET_M * right


def _place_trees(w: World, rng: np.random.Generator) -> None:
    half = w.street_half_width_m
    tid = 0
    if w.preset == "occluded":
        # A tree at the curb on the line of sight from a stop point to about half the shop signs.
        for s in w.signs:
            if s["kind"] != "shop_sign" or rng.random() < 0.45:
                continue
            c = np.array(s["centre_enu_m"][:2])
            nrm = np.array(s["normal_enu"][:2])
            node = np.array(next(sc["node_en_m"] for sc in w.scenes if sc["scene_id"] == s["scene_id"]))
            # The sign faces the street it is on; the vehicle on that street approaches the node
            # along the street direction towards the node from the sign's side.
            street_dir = np.array([-nrm[1], nrm[0]])
            if np.dot(c - node, street_dir) > 0:
                street_dir = -street_dir  # points from the sign's side towards the node
            cam = stop_points(w, node, street_dir)
            cam_dist = abs(float(np.dot(c - cam, nrm)))  # camera -> sign plane, along the normal
            # The curb line (trees) is half + 0.8 m from the centreline on the sign's side.
            sign_to_centreline = abs(float(np.dot(node - c, nrm)))
            frac = (sign_to_centreline - (half + 0.8)) / max(cam_dist, 1e-6)
            frac = float(np.clip(frac, 0.05, 0.95))
            base = c + frac * (cam - c)
            tw, th = float(rng.uniform(3.5, 4.5)), float(rng.uniform(5.5, 7.0))
            w.trees.append({"tree_id": f"T{tid:03d}", "base_en_m": [round(float(base[0]), 3), round(float(base[1]), 3)],
                            "width_m": round(tw, 3), "height_m": round(th, 3),
                            "facing_en": [round(float(v), 6) for v in (cam - base) / np.linalg.norm(cam - base)],
                            "texture_seed": int(rng.integers(0, 2**31 - 1)), "occludes": s["sign_id"]})
            tid += 1
    # Decorative trees mid-block (away from the scenes) in every preset.
    B = w.block_m
    for i in range(0, 3):
        for j in range(0, 3):
            for horizontal in (True, False):
                if rng.random() < 0.5:
                    continue
                mid = (i + 0.5) * B
                side = float(rng.choice([-1, 1])) * (half + 0.8)
                base = np.array([mid, j * B + side]) if horizontal else np.array([i * B + side, mid])
                facing = np.array([0.0, -np.sign(side)]) if horizontal else np.array([-np.sign(side), 0.0])
                w.trees.append({"tree_id": f"T{tid:03d}",
                                "base_en_m": [round(float(base[0]), 3), round(float(base[1]), 3)],
                                "width_m": round(float(rng.uniform(3.5, 4.5)), 3),
                                "height_m": round(float(rng.uniform(5.5, 7.0)), 3),
                                "facing_en": [float(facing[0]), float(facing[1])],
                                "texture_seed": int(rng.integers(0, 2**31 - 1)), "occludes": None})
                tid += 1


def tree_quad(tree: dict) -> np.ndarray:
    """``[TL, TR, BR, BL]`` of a tree billboard (facing ``facing_en``)."""
    f = np.array([*tree["facing_en"], 0.0])
    right = np.cross(np.array([0.0, 0.0, 1.0]), f)
    c = np.array([*tree["base_en_m"], tree["height_m"] / 2.0])
    return vertical_quad(c, right, tree["width_m"], tree["height_m"])
