"""Procedural textures for the synthetic world: signs, facades, trees, the ground orthophoto and the
ArUco roof marker of the ground vehicle.

Every texture is a pure function of its spec and a seed (numpy ``Generator``), so a world renders
byte-identically for a given seed. Images are BGR ``uint8`` (OpenCV order); tree textures carry an
extra alpha channel (BGRA).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

SIGN_PX_PER_M = 128
"""Sign texture resolution (pixels per metre): 1 cm texels at 2-3 m range are sharper than the
ground camera's pixels, so the texture never limits the rendered detail."""

FACADE_PX_PER_M = 10
ORTHO_M_PER_PX = 0.1
"""Ground orthophoto resolution (m per pixel)."""

ARUCO_DICT = cv2.aruco.DICT_4X4_50
ARUCO_ID = 7
"""The ground vehicle's roof marker: DICT_4X4_50, id 7."""

_FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX,
          cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_SCRIPT_SIMPLEX)


def _noise(rng: np.random.Generator, h: int, w: int, cell_px: int, octaves: int = 3) -> np.ndarray:
    """Smooth value noise in [0, 1], shape (h, w), float32: sum of upsampled random grids."""
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    cell = max(int(cell_px), 1)
    for _ in range(octaves):
        gh, gw = max(h // cell + 2, 2), max(w // cell + 2, 2)
        grid = rng.random((gh, gw), dtype=np.float32)
        up = cv2.resize(grid, (gw * cell, gh * cell), interpolation=cv2.INTER_CUBIC)[:h, :w]
        out += amp * up
        total += amp
        amp *= 0.5
        cell = max(cell // 2, 1)
    out /= total
    return np.clip(out, 0.0, 1.0)


def _rand_colour(rng: np.random.Generator, lo: int = 0, hi: int = 256) -> tuple[int, int, int]:
    c = rng.integers(lo, hi, size=3)
    return int(c[0]), int(c[1]), int(c[2])


def sign_texture(spec: dict, seed: int) -> np.ndarray:
    """BGR texture of a sign from its spec (``text``, ``bg_bgr``, ``fg_bgr``, ``pattern``,
    ``logo``, ``width_m``, ``height_m``, ``kind``). Deterministic in (spec, seed).

    The texture is rich in corners (text strokes, border, logo, pattern), so SIFT finds many
    keypoints; two specs with the same fields give the same image (a chain store's signs).
    """
    rng = np.random.default_rng(seed)
    w = max(int(round(spec["width_m"] * SIGN_PX_PER_M)), 32)
    h = max(int(round(spec["height_m"] * SIGN_PX_PER_M)), 32)
    bg = tuple(int(c) for c in spec["bg_bgr"])
    fg = tuple(int(c) for c in spec["fg_bgr"])
    img = np.empty((h, w, 3), np.uint8)
    img[:] = bg
    pattern = spec.get("pattern", "plain")
    if pattern == "stripes":
        step = max(h // 6, 4)
        for k in range(-h, w, 2 * step):
            pts = np.array([[k, h], [k + step, h], [k + step + h, 0], [k + h, 0]], np.int32)
            cv2.fillConvexPoly(img, pts, tuple(int(0.75 * c + 0.25 * f) for c, f in zip(bg, fg, strict=True)))
    elif pattern == "checker":
        step = max(h // 5, 4)
        for r in range(0, h, step):
            for c in range(0, w, step):
                if ((r // step) + (c // step)) % 2 == 0:
                    img[r:r + step, c:c + step] = tuple(int(0.8 * b + 0.2 * f) for b, f in zip(bg, fg, strict=True))
    elif pattern == "dots":
        step = max(h // 5, 6)
        for r in range(step // 2, h, step):
            for c in range(step // 2, w, step):
                dot = tuple(int(0.7 * b + 0.3 * f) for b, f in zip(bg, fg, strict=True))
                cv2.circle(img, (c, r), max(step // 5, 1), dot, -1, cv2.LINE_AA)
    border = max(h // 14, 2)
    cv2.rectangle(img, (border // 2, border // 2), (w - 1 - border // 2, h - 1 - border // 2), fg, border)
    # Logo on the left: a shape with a contrasting inner mark.
    logo = spec.get("logo", "circle")
    lx, ly, lr = int(h * 0.55), h // 2, int(h * 0.3)
    accent = tuple(int(c) for c in spec.get("accent_bgr", fg))
    if logo == "circle":
        cv2.circle(img, (lx, ly), lr, accent, -1, cv2.LINE_AA)
        cv2.circle(img, (lx, ly), lr // 2, bg, -1, cv2.LINE_AA)
        cv2.line(img, (lx - lr, ly), (lx + lr, ly), fg, max(lr // 5, 1), cv2.LINE_AA)
    elif logo == "triangle":
        pts = np.array([[lx, ly - lr], [lx + lr, ly + lr], [lx - lr, ly + lr]], np.int32)
        cv2.fillConvexPoly(img, pts, accent, cv2.LINE_AA)
        cv2.circle(img, (lx, ly + lr // 3), lr // 3, bg, -1, cv2.LINE_AA)
    elif logo == "diamond":
        pts = np.array([[lx, ly - lr], [lx + lr, ly], [lx, ly + lr], [lx - lr, ly]], np.int32)
        cv2.fillConvexPoly(img, pts, accent, cv2.LINE_AA)
        cv2.rectangle(img, (lx - lr // 3, ly - lr // 3), (lx + lr // 3, ly + lr // 3), bg, -1)
    else:  # star
        pts = []
        for k in range(10):
            rad = lr if k % 2 == 0 else lr // 2
            a = -math.pi / 2 + k * math.pi / 5
            pts.append([lx + rad * math.cos(a), ly + rad * math.sin(a)])
        cv2.fillPoly(img, [np.array(pts, np.int32)], accent, cv2.LINE_AA)
    # Text, fitted to the remaining width.
    text = spec["text"]
    font = _FONTS[int(spec.get("font", 0)) % len(_FONTS)]
    x0 = int(h * 1.0)
    avail_w, avail_h = w - x0 - 2 * border, int(h * 0.55)
    scale, thick = 1.0, 2
    (tw, th), _ = cv2.getTextSize(text, font, scale, thick)
    scale = min(avail_w / max(tw, 1), avail_h / max(th, 1))
    thick = max(int(round(scale * 2.2)), 1)
    (tw, th), base = cv2.getTextSize(text, font, scale, thick)
    org = (x0 + max((avail_w - tw) // 2, 0), (h + th) // 2)
    cv2.putText(img, text, org, font, scale, fg, thick, cv2.LINE_AA)
    # A small serial / phone line under the text: more corners, unique per sign.
    sub = spec.get("subtext", "")
    if sub:
        s2 = scale * 0.28
        cv2.putText(img, sub, (x0 + border, h - border - 3), cv2.FONT_HERSHEY_SIMPLEX, s2, fg,
                    max(int(s2 * 2), 1), cv2.LINE_AA)
    # Slight print grain so flat areas are not perfectly uniform.
    grain = (rng.normal(0.0, 3.0, size=(h, w, 1))).astype(np.float32)
    return np.clip(img.astype(np.float32) + grain, 0, 255).astype(np.uint8)


def facade_texture(width_m: float, height_m: float, seed: int) -> np.ndarray:
    """BGR facade: wall colour with noise, a grid of windows, a ground-floor band with doors."""
    rng = np.random.default_rng(seed)
    w = max(int(round(width_m * FACADE_PX_PER_M)), 8)
    h = max(int(round(height_m * FACADE_PX_PER_M)), 8)
    wall = np.array(_rand_colour(rng, 90, 220), np.float32)
    n = _noise(rng, h, w, 12)[..., None]
    img = wall[None, None, :] * (0.8 + 0.35 * n)
    win_w = int(rng.uniform(1.0, 1.8) * FACADE_PX_PER_M)
    win_h = int(rng.uniform(1.2, 1.8) * FACADE_PX_PER_M)
    pitch_x = win_w + int(rng.uniform(1.0, 2.5) * FACADE_PX_PER_M)
    pitch_y = int(3.2 * FACADE_PX_PER_M)
    glass = np.array(_rand_colour(rng, 30, 110), np.float32)
    ground_floor = int(3.2 * FACADE_PX_PER_M)
    for top in range(h - ground_floor - pitch_y + (pitch_y - win_h) // 2, 0, -pitch_y):
        for left in range(pitch_x // 2, w - win_w, pitch_x):
            shade = 0.7 + 0.6 * rng.random()
            img[top:top + win_h, left:left + win_w] = glass * shade
            img[top + win_h // 2, left:left + win_w] = 40
            img[top:top + win_h, left + win_w // 2] = 40
    band = np.array(_rand_colour(rng, 40, 160), np.float32)
    img[h - ground_floor:, :] = band * (0.85 + 0.3 * n[h - ground_floor:])
    for left in range(int(rng.uniform(0.5, 3) * FACADE_PX_PER_M), w - FACADE_PX_PER_M, 6 * FACADE_PX_PER_M):
        img[h - int(2.2 * FACADE_PX_PER_M):, left:left + int(1.2 * FACADE_PX_PER_M)] = 35
    return np.clip(img, 0, 255).astype(np.uint8)


def tree_texture(width_m: float, height_m: float, seed: int) -> np.ndarray:
    """BGRA billboard of a tree: trunk plus a blobby canopy; alpha 0 outside the tree."""
    rng = np.random.default_rng(seed)
    px = 24
    w, h = int(width_m * px), int(height_m * px)
    img = np.zeros((h, w, 4), np.uint8)
    trunk_w = max(int(0.3 * px), 2)
    cv2.rectangle(img, (w // 2 - trunk_w // 2, int(h * 0.45)), (w // 2 + trunk_w // 2, h - 1), (30, 55, 85, 255), -1)
    for _ in range(60):
        cx = int(rng.normal(w / 2, w / 6))
        cy = int(rng.normal(h * 0.35, h / 8))
        r = int(rng.uniform(0.12, 0.22) * w)
        g = int(rng.integers(70, 160))
        cv2.circle(img, (cx, cy), r, (int(rng.integers(20, 60)), g, int(rng.integers(10, 50)), 255), -1)
    return img


def aruco_roof_texture(size_px: int = 256) -> np.ndarray:
    """BGR image of the roof marker (white quiet zone around a DICT_4X4_50 id 7 marker)."""
    d = cv2.aruco.getPredefinedDictionary(ARUCO_DICT)
    inner = int(size_px * 0.8)
    m = cv2.aruco.generateImageMarker(d, ARUCO_ID, inner)
    img = np.full((size_px, size_px), 255, np.uint8)
    o = (size_px - inner) // 2
    img[o:o + inner, o:o + inner] = m
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)


def ground_orthophoto(world, seed: int) -> tuple[np.ndarray, tuple[float, float]]:
    """Top-down BGR image of the ground plane at :data:`ORTHO_M_PER_PX`.

    Returns ``(image, (x0_e_m, y1_n_m))``: pixel (col c, row r) centre is at ENU
    ``x = x0 + (c + 0.5) * res``, ``y = y1 - (r + 0.5) * res`` (row 0 is the northern edge).
    Roads (asphalt, lane marks, zebra crossings), sidewalks, roofs (flat, painted on the ground
    plane: the UAV view is a flat-city model) and lawns.
    """
    rng = np.random.default_rng(seed)
    res = ORTHO_M_PER_PX
    x0, x1, y0, y1 = world.extent_m
    W = int(math.ceil((x1 - x0) / res))
    H = int(math.ceil((y1 - y0) / res))

    def to_px(x, y):
        return int(round((x - x0) / res)), int(round((y1 - y) / res))

    n = _noise(rng, H, W, 40)
    lawn = np.stack([40 + 30 * n, 110 + 60 * n, 50 + 30 * n], axis=-1)
    img = lawn.astype(np.float32)
    fine = _noise(rng, H, W, 3, octaves=2)
    half = world.street_half_width_m
    walk = world.sidewalk_m
    # Sidewalks then asphalt along every street.
    for street in world.streets:
        (ax, ay), (bx, by) = street["a_en_m"], street["b_en_m"]
        for width, colour in ((half + walk, (170, 175, 178)), (half, (70, 72, 75))):
            if ax == bx:
                p, q = to_px(ax - width, max(ay, by)), to_px(ax + width, min(ay, by))
            else:
                p, q = to_px(min(ax, bx), ay + width), to_px(max(ax, bx), ay - width)
            img[max(p[1], 0):q[1], max(p[0], 0):q[0]] = colour
    # Roofs on building footprints.
    for b in world.buildings:
        colour = np.array(b["roof_bgr"], np.float32)
        (ex0, ny0), (ex1, ny1) = b["footprint_en_m"]
        p, q = to_px(ex0, ny1), to_px(ex1, ny0)
        img[p[1]:q[1], p[0]:q[0]] = colour
        # Roof furniture: AC units / skylights, good keypoints from above.
        for _ in range(int(rng.integers(2, 7))):
            cx = int(rng.integers(p[0], max(q[0] - 12, p[0] + 1)))
            cy = int(rng.integers(p[1], max(q[1] - 12, p[1] + 1)))
            s = int(rng.integers(6, 25))
            cv2.rectangle(img, (cx, cy), (cx + s, cy + s), tuple(float(c) for c in _rand_colour(rng, 60, 230)), -1)
        cv2.rectangle(img, p, (q[0] - 1, q[1] - 1), tuple(float(0.6 * c) for c in colour), 3)
    img *= (0.85 + 0.3 * fine)[..., None]
    # Lane markings and zebra crossings.
    for street in world.streets:
        (ax, ay), (bx, by) = street["a_en_m"], street["b_en_m"]
        length = math.hypot(bx - ax, by - ay)
        ux, uy = (bx - ax) / length, (by - ay) / length
        s = 0.0
        while s < length:
            cx, cy = ax + ux * s, ay + uy * s
            near_node = min(math.hypot(cx - nx, cy - ny) for nx, ny in world.nodes_en_m)
            if near_node > half + walk + 4:
                p = to_px(cx, cy)
                q = to_px(cx + ux * 3.0, cy + uy * 3.0)
                cv2.line(img, p, q, (235, 235, 235), max(int(0.15 / res), 1))
            s += 6.0
    for nx, ny in world.nodes_en_m:
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            cx, cy = nx + dx * (half + 1.5), ny + dy * (half + 1.5)
            for k in range(-int(half) + 1, int(half), 1):
                if k % 2:
                    continue
                ox, oy = (-dy * k, dx * k)
                p = to_px(cx + ox - 0.25 * abs(dy) - 1.0 * abs(dx), cy + oy - 0.25 * abs(dx) - 1.0 * abs(dy))
                q = to_px(cx + ox + 0.25 * abs(dy) + 1.0 * abs(dx), cy + oy + 0.25 * abs(dx) + 1.0 * abs(dy))
                cv2.rectangle(img, (min(p[0], q[0]), min(p[1], q[1])), (max(p[0], q[0]), max(p[1], q[1])),
                              (225, 225, 225), -1)
    # Tree canopies seen from above.
    for t in world.trees:
        p = to_px(*t["base_en_m"])
        r = int(t["width_m"] / 2 / res)
        cv2.circle(img, p, r, (35, 100, 40), -1, cv2.LINE_AA)
        cv2.circle(img, (p[0] - r // 4, p[1] - r // 4), r // 2, (45, 130, 55), -1, cv2.LINE_AA)
    return np.clip(img, 0, 255).astype(np.uint8), (x0, y1)
