"""Stage: build. A manifest of geotagged photos -> one SQLite scene database.

Manifest (CSV, header row, UTF-8):

* ``image`` (required): photo path, relative to ``--images-root`` (default: the manifest's folder);
* ``lat_deg``, ``lon_deg``: WGS84 scene coordinate. Without these columns (or with an empty
  cell) the photo's EXIF GPS is used; neither -> error naming the row;
* ``heading_deg`` (optional): camera heading, clockwise from North;
* ``scene_id`` (optional): photos with the same id form one scene (default: the image path);
* ``features`` (optional): priority-ordered feature boxes in the photo's pixels, either compact
  ``"x0 y0 x1 y1 [lat lon]; x0 y0 x1 y1; ..."`` or JSON
  ``[{"box": [x0, y0, x1, y1], "lat_deg": .., "lon_deg": ..}, ...]``. Without boxes the whole photo
  is the scene's single feature. JSON objects may also carry (schema 2, all optional):
  ``feature_id`` (or ``sign_id``: the same sign in every photo that shows it), ``alt_m`` (AMSL),
  ``width_m`` / ``height_m`` (the sign's physical size, m), ``normal_enu`` (its front normal) and
  ``corners_px`` (its outline in this photo, ``[[u, v]] * 4``: TL, TR, BR, BL from the front);
* ``depth`` (optional): a 16-bit depth image aligned with the photo (the survey camera's depth,
  ``depth_scale_m`` per unit, default 0.001; 0 = invalid) with the camera's ``fx_px``, ``fy_px``,
  ``cx_px``, ``cy_px`` columns; the camera must be level (a ground survey). Each feature with an id
  then gets its size by Eq. 9 (S = z_ground * p_ground / f_depth, median over the photos that see
  it whole) and its normal from the depth (:func:`shared.geometry.aerial_ranging.sign_size_from_depth`);
  ``size_source`` records ``depth``, or ``manifest`` where only the manifest's size was available.

``sizes_from`` (``scenefix-db build --aerial --sizes-from GROUND.sqlite``): the ids, coordinates,
altitudes, sizes and normals of the features come from a ground database, by feature id: an
aerial database built from UAV survey photos shares them with the ground one.

Every row is validated before any image is processed; errors name the manifest line and column.
The database is written to a temporary file beside ``out`` and renamed when complete
(:class:`~shared.scenedb.store.DatabaseWriter`), so a failed build leaves no file behind.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import logging
import math
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from tqdm import tqdm

import shared
from shared.scenedb.errors import ImageError, ManifestError
from shared.scenedb.exif import read_exif_gps
from shared.scenedb.features import FeatureConfig, LocalFeatures, extract_boxes, extract_gray
from shared.scenedb.images import load_gray
from shared.scenedb.retrieval import RetrievalConfig, fit_pca, project, train_vocabulary, vlad
from shared.scenedb.store import DatabaseSummary, DatabaseWriter, FeatureRecord, SceneDatabase, SceneRecord

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FeatureSpec:
    """A feature box (photo pixels, x0 < x1, y0 < y1) with an optional WGS84 coordinate and the
    optional schema-2 data (see :class:`~shared.scenedb.store.FeatureRecord`)."""

    box_px: tuple[float, float, float, float]
    lat_deg: float | None = None
    lon_deg: float | None = None
    feature_id: str | None = None
    alt_m: float | None = None
    width_m: float | None = None
    height_m: float | None = None
    normal_enu: tuple[float, float, float] | None = None
    corners_px: tuple[tuple[float, float], ...] | None = None


@dataclass(frozen=True)
class DepthSpec:
    """A photo's aligned depth image (path or array, ``depth_scale_m`` per unit) and its camera's
    intrinsics (px). The camera is level."""

    image: object
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    depth_scale_m: float = 0.001


@dataclass(frozen=True)
class PhotoSpec:
    """One reference photo to put into the database: a path, an image array, or a callable
    returning an array (rendered on demand, so large synthetic databases need not sit in memory)."""

    image: object
    scene_id: str
    lat_deg: float
    lon_deg: float
    heading_deg: float | None = None
    features: tuple[FeatureSpec, ...] = ()
    name: str | None = None
    depth: DepthSpec | None = None

    @property
    def label(self) -> str:
        return self.name or (str(self.image) if isinstance(self.image, (str, Path)) else self.scene_id)


@dataclass(frozen=True)
class BuildConfig:
    features: FeatureConfig = field(default_factory=FeatureConfig)
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    max_side_px: int = 4096
    """Photos are decoded and downscaled to at most this many pixels on the longest side."""
    box_features: bool = True
    """Photos with feature boxes: the stored keypoints are SIFT run inside each box at full (or
    upsampled) resolution (:func:`~shared.scenedb.features.extract_boxes`); the whole-photo
    keypoints (``features.detect_max_side_px``) only feed the vocabulary and the global
    descriptor. False: the whole-photo keypoints falling in the boxes are the features (schema 1
    behaviour, loses small signs)."""


def _check_latlon(lat: float, lon: float, where: str) -> None:
    if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
        raise ManifestError(f"{where}: lat_deg {lat} is outside [-90, 90]")
    if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
        raise ManifestError(f"{where}: lon_deg {lon} is outside [-180, 180]")


def _float(text: str, what: str, where: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ManifestError(f"{where}: {what} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise ManifestError(f"{where}: {what} {text!r} is not finite")
    return v


def parse_features(cell: str, where: str) -> tuple[FeatureSpec, ...]:
    """Parse a manifest ``features`` cell (compact or JSON form, see the module docstring)."""
    cell = (cell or "").strip()
    if not cell:
        return ()
    items: list[list[float]] = []
    extras: list[dict] = []
    if cell.startswith("["):
        try:
            data = json.loads(cell)
        except json.JSONDecodeError as exc:
            raise ManifestError(f"{where}: features is not valid JSON ({exc})") from None
        for k, item in enumerate(data if isinstance(data, list) else [None]):
            if isinstance(item, dict) and "box" in item:
                vals = list(item["box"])
                if item.get("lat_deg") is not None or item.get("lon_deg") is not None:
                    vals += [item.get("lat_deg"), item.get("lon_deg")]
                extras.append(_feature_extras(item, f"{where}: feature {k + 1}"))
            elif isinstance(item, list):
                vals = list(item)
                extras.append({})
            else:
                raise ManifestError(f"{where}: feature {k + 1} must be a box list or an object with 'box'")
            try:
                items.append([float(v) for v in vals])
            except (TypeError, ValueError):
                raise ManifestError(f"{where}: feature {k + 1} has a non-numeric value: {vals!r}") from None
    else:
        for k, part in enumerate(p for p in cell.split(";") if p.strip()):
            vals = part.replace(",", " ").split()
            items.append([_float(v, f"feature {k + 1} value", where) for v in vals])
            extras.append({})
    feats = []
    for k, vals in enumerate(items):
        fw = f"{where}: feature {k + 1}"
        if len(vals) not in (4, 6):
            raise ManifestError(f"{fw}: expected x0 y0 x1 y1 [lat_deg lon_deg], got {len(vals)} values")
        if not all(math.isfinite(v) for v in vals):
            raise ManifestError(f"{fw}: values must be finite")
        x0, y0, x1, y1 = vals[:4]
        if not (x1 > x0 and y1 > y0):
            raise ManifestError(f"{fw}: box needs x0 < x1 and y0 < y1, got {vals[:4]}")
        lat = lon = None
        if len(vals) == 6:
            lat, lon = vals[4], vals[5]
            _check_latlon(lat, lon, fw)
        feats.append(FeatureSpec((x0, y0, x1, y1), lat, lon, **extras[k]))
    return tuple(feats)


def _feature_extras(item: dict, where: str) -> dict:
    """The optional schema-2 keys of a JSON feature object, validated."""
    out: dict = {}
    fid = item.get("feature_id", item.get("sign_id"))
    if fid is not None:
        if not isinstance(fid, (str, int)) or str(fid).strip() == "":
            raise ManifestError(f"{where}: feature_id must be a non-empty string, got {fid!r}")
        out["feature_id"] = str(fid).strip()
    for key in ("alt_m", "width_m", "height_m"):
        if item.get(key) is not None:
            try:
                v = float(item[key])
            except (TypeError, ValueError):
                raise ManifestError(f"{where}: {key} {item[key]!r} is not a number") from None
            if not math.isfinite(v) or (key != "alt_m" and v <= 0):
                raise ManifestError(f"{where}: {key} must be finite{'' if key == 'alt_m' else ' and > 0'}, got {v}")
            out[key] = v
    if ("width_m" in out) != ("height_m" in out):
        raise ManifestError(f"{where}: width_m and height_m go together")
    if item.get("normal_enu") is not None:
        try:
            n = np.asarray(item["normal_enu"], float).reshape(3)
        except (TypeError, ValueError):
            raise ManifestError(f"{where}: normal_enu must be 3 numbers, got {item['normal_enu']!r}") from None
        if not np.all(np.isfinite(n)) or np.linalg.norm(n) < 1e-6:
            raise ManifestError(f"{where}: normal_enu must be a finite non-zero vector, got {n.tolist()}")
        out["normal_enu"] = tuple(float(v) for v in n / np.linalg.norm(n))
    if item.get("corners_px") is not None:
        try:
            c = np.asarray(item["corners_px"], float).reshape(4, 2)
        except (TypeError, ValueError):
            raise ManifestError(f"{where}: corners_px must be 4 [u, v] pairs, got {item['corners_px']!r}") from None
        if not np.all(np.isfinite(c)):
            raise ManifestError(f"{where}: corners_px must be finite")
        out["corners_px"] = tuple((float(a), float(b)) for a, b in c)
    return out


MANIFEST_COLUMNS = ("image", "lat_deg", "lon_deg", "heading_deg", "scene_id", "features", "depth", "fx_px", "fy_px",
                    "cx_px", "cy_px", "depth_scale_m")
# the names people write for our columns: refused with the right name (a silently ignored "lat" would
# let the EXIF GPS win)
MANIFEST_ALIASES = {"lat": "lat_deg", "latitude": "lat_deg", "lon": "lon_deg", "lng": "lon_deg", "long": "lon_deg",
                    "longitude": "lon_deg", "heading": "heading_deg", "yaw": "heading_deg", "yaw_deg": "heading_deg",
                    "bearing": "heading_deg", "file": "image", "filename": "image", "path": "image",
                    "scene": "scene_id"}


def _check_columns(cols: list[str], mpath: Path) -> None:
    """Refuse the usual misnamings of our columns naming the right one; warn about any other
    unknown column (it is ignored)."""
    import difflib

    for c in cols:
        if c in MANIFEST_COLUMNS:
            continue
        right = MANIFEST_ALIASES.get(c.lower())
        if right is not None and right not in cols:
            raise ManifestError(f"{mpath}: unknown column {c!r}: did you mean {right!r}? (columns: "
                                f"{', '.join(MANIFEST_COLUMNS)})")
        near = difflib.get_close_matches(c, MANIFEST_COLUMNS, n=1)
        log.warning("%s: column %r is not a manifest column and is ignored%s", mpath, c,
                    f" (did you mean {near[0]!r}?)" if near else "")


def parse_manifest(manifest: str | Path, images_root: str | Path | None = None) -> list[PhotoSpec]:
    """Read and validate a manifest; returns one :class:`PhotoSpec` per row."""
    mpath = Path(manifest)
    if not mpath.is_file():
        raise ManifestError(f"manifest not found: {mpath}")
    root = Path(images_root) if images_root is not None else mpath.resolve().parent
    if not root.is_dir():
        raise ManifestError(f"images root is not a folder: {root}")
    specs = []
    with open(mpath, newline="", encoding="utf-8-sig") as fh:
        reader = csv.DictReader(fh)
        cols = [c.strip() for c in (reader.fieldnames or [])]
        _check_columns(cols, mpath)
        if "image" not in cols:
            raise ManifestError(f"{mpath}: the header must have an 'image' column (got {cols})")
        if ("lat_deg" in cols) != ("lon_deg" in cols):
            raise ManifestError(f"{mpath}: lat_deg and lon_deg columns must come together")
        reader.fieldnames = cols
        for row in reader:
            where = f"{mpath}, line {reader.line_num}"
            image = (row.get("image") or "").strip()
            if not image:
                raise ManifestError(f"{where}: empty 'image'")
            path = Path(image) if Path(image).is_absolute() else root / image
            if not path.is_file():
                raise ManifestError(f"{where}: image file not found: {path}")
            lat_txt = (row.get("lat_deg") or "").strip()
            lon_txt = (row.get("lon_deg") or "").strip()
            if lat_txt or lon_txt:
                if not (lat_txt and lon_txt):
                    raise ManifestError(f"{where}: lat_deg and lon_deg must both be given (or neither)")
                lat, lon = _float(lat_txt, "lat_deg", where), _float(lon_txt, "lon_deg", where)
            else:
                gps = read_exif_gps(path)
                if gps is None:
                    raise ManifestError(f"{where}: no lat_deg/lon_deg and no EXIF GPS in {path}")
                lat, lon = gps.lat_deg, gps.lon_deg
            _check_latlon(lat, lon, where)
            heading = None
            htxt = (row.get("heading_deg") or "").strip()
            if htxt:
                heading = _float(htxt, "heading_deg", where) % 360.0
            scene_id = (row.get("scene_id") or "").strip() or image
            feats = parse_features(row.get("features") or "", where)
            depth = None
            dtxt = (row.get("depth") or "").strip()
            if dtxt:
                dpath = Path(dtxt) if Path(dtxt).is_absolute() else root / dtxt
                if not dpath.is_file():
                    raise ManifestError(f"{where}: depth image not found: {dpath}")
                intr = {}
                for key in ("fx_px", "fy_px", "cx_px", "cy_px"):
                    txt = (row.get(key) or "").strip()
                    if not txt:
                        raise ManifestError(f"{where}: a depth image needs the camera's {key} column")
                    intr[key] = _float(txt, key, where)
                if intr["fx_px"] <= 0 or intr["fy_px"] <= 0:
                    raise ManifestError(f"{where}: fx_px and fy_px must be > 0")
                stxt = (row.get("depth_scale_m") or "").strip()
                scale = _float(stxt, "depth_scale_m", where) if stxt else 0.001
                if scale <= 0:
                    raise ManifestError(f"{where}: depth_scale_m must be > 0")
                if heading is None:
                    raise ManifestError(f"{where}: a depth image needs heading_deg (the normal is turned into ENU)")
                depth = DepthSpec(str(dpath), depth_scale_m=scale, **intr)
            specs.append(PhotoSpec(str(path), scene_id, lat, lon, heading, feats, name=image, depth=depth))
    return specs


def _assign_features(
    local: LocalFeatures, feats: tuple[FeatureSpec, ...], label: str
) -> tuple[np.ndarray, list[FeatureRecord]]:
    w, h = local.width_px, local.height_px
    if not feats:
        feats = (FeatureSpec((0.0, 0.0, float(w), float(h))),)
    owner = np.full(len(local), -1, np.int8)
    records = []
    for j, f in enumerate(feats):
        x0, y0, x1, y1 = f.box_px
        if x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h:
            raise ManifestError(f"{label}: feature {j + 1} box {f.box_px} lies outside the {w}x{h} photo")
        x, y = local.xy_px[:, 0], local.xy_px[:, 1]
        inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1) & (owner < 0)
        owner[inside] = j
        records.append(FeatureRecord(j + 1, (x0, y0, x1, y1), f.lat_deg, f.lon_deg, int(inside.sum()),
                                     f.feature_id, f.alt_m, f.width_m, f.height_m,
                                     "manifest" if f.width_m is not None else None, f.normal_enu, f.corners_px))
    if len(feats) > 127:
        raise ManifestError(f"{label}: at most 127 features per photo")
    return owner, records


@dataclass
class SizeReport:
    """What :func:`resolve_feature_data` found: feature ids sized from depth (Eq. 9), from the
    manifest, from a ground database, and the ids left without a size."""

    depth: int = 0
    manifest: int = 0
    ground_db: int = 0
    unsized: list = field(default_factory=list)
    depth_rejected: int = 0


def _load_depth_m(spec: DepthSpec, label: str) -> np.ndarray:
    import cv2

    if isinstance(spec.image, np.ndarray):
        raw = spec.image
    else:
        raw = cv2.imread(str(spec.image), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise ImageError(f"photo {label}: cannot read depth image {spec.image}")
    raw = np.asarray(raw)
    if raw.ndim != 2:
        raise ImageError(f"photo {label}: depth image must be single-channel, got shape {raw.shape}")
    return raw.astype(np.float64) * spec.depth_scale_m


def resolve_feature_data(photos: list[PhotoSpec], sizes_from: str | Path | None = None
                         ) -> tuple[dict[str, dict], SizeReport]:
    """Per feature id, the id-level data every photo's record of it gets: ``width_m``,
    ``height_m``, ``size_source``, ``normal_enu`` (and from a ground database also ``lat_deg``,
    ``lon_deg``, ``alt_m``).

    Order of preference: a ground database (``sizes_from``, by id); else Eq. 9 on the photos'
    depth (median over the photos that show the sign whole: boxes touching the image border are
    skipped, and photos showing much less of it than the others), with the normal from the same
    depth; else the manifest's size and normal.
    """
    from shared.geometry.aerial_ranging import NoAerialSolution, normal_enu_from_level_camera, sign_size_from_depth
    from shared.geometry.camera import CameraIntrinsics

    rep = SizeReport()
    ids = {f.feature_id for p in photos for f in p.features if f.feature_id is not None}
    out: dict[str, dict] = {}
    if sizes_from is not None:
        with SceneDatabase(sizes_from, cache_photos=0) as gdb:
            ground = gdb.features_by_id()
        for fid in sorted(ids):
            g = ground.get(fid)
            if g is None:
                continue
            d = {"lat_deg": g.lat_deg, "lon_deg": g.lon_deg, "alt_m": g.alt_m, "normal_enu": g.normal_enu}
            if g.has_size:
                d.update(width_m=g.width_m, height_m=g.height_m, size_source=g.size_source)
                rep.ground_db += 1
            out[fid] = {k: v for k, v in d.items() if v is not None}
    sizes: dict[str, list] = {}
    for p in photos:
        if p.depth is None or not any(f.feature_id for f in p.features):
            continue
        depth = _load_depth_m(p.depth, p.label)
        h, w = depth.shape
        intr = CameraIntrinsics(p.depth.fx_px, p.depth.fy_px, p.depth.cx_px, p.depth.cy_px, w, h)
        for f in p.features:
            if f.feature_id is None or "width_m" in out.get(f.feature_id, {}):
                continue
            x0, y0, x1, y1 = f.box_px
            if x0 <= 0 or y0 <= 0 or x1 >= w or y1 >= h:
                continue  # cut by the image border: its size in pixels is not the sign's
            try:
                ds = sign_size_from_depth(depth, f.box_px, intr)
            except NoAerialSolution as exc:
                rep.depth_rejected += 1
                log.debug("photo %s, feature %s: no Eq. 9 size (%s)", p.label, f.feature_id, exc)
                continue
            n = normal_enu_from_level_camera(ds.normal_cam, math.radians(p.heading_deg))
            sizes.setdefault(f.feature_id, []).append((ds.width_m, ds.height_m, n))
    for fid, vals in sizes.items():
        arr = np.array([[v[0], v[1]] for v in vals])
        # A sign partly hidden (a tree, a corner) only ever looks smaller: the median is taken over
        # the photos that see most of it (area >= 70 % of the 90th percentile's).
        area = arr[:, 0] * arr[:, 1]
        whole = area >= 0.7 * np.percentile(area, 90)
        arr = arr[whole]
        vals = [v for v, k in zip(vals, whole, strict=True) if k]
        normals = np.array([v[2] for v in vals])
        # depth cannot tell a sign's front from its back: align the normals on their main axis
        _, _, vt = np.linalg.svd(normals)
        axis = vt[0] * (1.0 if (normals @ vt[0]).sum() >= 0 else -1.0)
        aligned = normals * np.sign(normals @ axis + 1e-12)[:, None]
        nm = np.median(aligned, axis=0)
        nm = nm / np.linalg.norm(nm)
        d = out.setdefault(fid, {})
        d.update(width_m=float(np.median(arr[:, 0])), height_m=float(np.median(arr[:, 1])), size_source="depth")
        d.setdefault("normal_enu", tuple(float(v) for v in nm))
        rep.depth += 1
    for p in photos:
        for f in p.features:
            if f.feature_id is None:
                continue
            d = out.setdefault(f.feature_id, {})
            if "width_m" not in d and f.width_m is not None:
                d.update(width_m=f.width_m, height_m=f.height_m, size_source="manifest")
                rep.manifest += 1
            if "normal_enu" not in d and f.normal_enu is not None:
                d["normal_enu"] = f.normal_enu
    rep.unsized = sorted(fid for fid in ids if "width_m" not in out.get(fid, {}))
    return out, rep


def _with_feature_data(records: list[FeatureRecord], data: dict[str, dict]) -> list[FeatureRecord]:
    out = []
    for r in records:
        d = data.get(r.feature_id) if r.feature_id is not None else None
        if d:
            kw = {k: v for k, v in d.items() if k in ("width_m", "height_m", "size_source", "normal_enu", "alt_m")}
            if d.get("lat_deg") is not None:
                kw.update(lat_deg=d["lat_deg"], lon_deg=d["lon_deg"])
            if "width_m" not in d:
                kw.update(width_m=None, height_m=None, size_source=None)
            r = dataclasses.replace(r, **kw)
        out.append(r)
    return out


@dataclass(frozen=True)
class PhotoExtract:
    """The per-photo work of a build (decode, SIFT, feature boxes): what one worker returns.
    ``stored`` are the keypoints the database keeps (the feature boxes' own SIFT, or the whole
    photo's), ``owner`` the feature of each, ``retrieval`` the whole-photo keypoints for the
    vocabulary and the global descriptor when they differ from ``stored`` (else None)."""

    label: str
    stored: LocalFeatures
    owner: np.ndarray
    features: tuple[FeatureRecord, ...]
    retrieval: LocalFeatures | None = None

    @property
    def whole(self) -> LocalFeatures:
        return self.stored if self.retrieval is None else self.retrieval


def extract_photo(p: PhotoSpec, config: BuildConfig) -> PhotoExtract:
    """Decode one photo and extract what the database stores of it (no I/O besides reading it).
    Raises :class:`ImageError` naming the photo and its scene."""
    try:
        source = p.image() if callable(p.image) else p.image
        img = load_gray(source, max_side_px=config.max_side_px, name=p.label)
    except (ImageError, FileNotFoundError) as exc:
        raise ImageError(f"photo {p.label} (scene {p.scene_id!r}): {exc}") from exc
    local = extract_gray(img, config.features)
    owner, feats = _assign_features(local, p.features, p.label)
    if p.features and config.box_features:
        stored, owner = extract_boxes(img, [f.box_px for f in p.features], config.features, clip_to_box=True)
        counts = np.bincount(owner.astype(np.int64), minlength=len(feats)) if len(owner) else None
        feats = [dataclasses.replace(f, n_keypoints=0 if counts is None else int(counts[j]))
                 for j, f in enumerate(feats)]
        return PhotoExtract(p.label, stored, owner, tuple(feats), local)
    return PhotoExtract(p.label, local, owner, tuple(feats), None)


class VocabularySampler:
    """The RootSIFT sample the vocabulary is trained on, drawn photo by photo (bounded memory):
    up to ``kmeans_sample`` descriptors spread evenly over ``n_photos`` photos, seeded, so the same
    photos added in the same order give the same sample whichever process extracted them."""

    def __init__(self, n_photos: int, config: BuildConfig) -> None:
        self.config = config
        self.rng = np.random.default_rng(config.retrieval.seed)
        self.per_photo = max(32, math.ceil(config.retrieval.kmeans_sample / max(1, n_photos)))
        self.parts: list[np.ndarray] = []

    def add(self, local: LocalFeatures) -> None:
        if len(local):
            k = min(self.per_photo, len(local))
            self.parts.append(local.subset(self.rng.choice(len(local), k, replace=False)).root_sift())

    def vocabulary(self) -> np.ndarray:
        """The k-means vocabulary of the sample (a single zero word without descriptors)."""
        r = self.config.retrieval
        if not self.parts:
            return np.zeros((1, 128), np.float32)
        desc = np.concatenate(self.parts)
        if desc.shape[0] > r.kmeans_sample:
            desc = desc[self.rng.choice(desc.shape[0], r.kmeans_sample, replace=False)]
        return train_vocabulary(desc, r.vocabulary_words, r.kmeans_iterations, r.seed)


def fit_pca_if_large(vlads: list[np.ndarray], config: BuildConfig) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The whitened PCA of the photos' VLADs from ``pca_min_photos`` photos on, else (None, None)."""
    r = config.retrieval
    if len(vlads) < r.pca_min_photos:
        return None, None
    return fit_pca(np.stack(vlads), r.pca_dim, r.pca_fit_photos, r.seed, r.pca_whiten)


@dataclass(frozen=True)
class RetrievalModel:
    """A build's global-descriptor model: the vocabulary and the optional PCA (mean, components).
    Shared by every tile of a tiled database so that their global descriptors compare."""

    vocabulary: np.ndarray
    pca_mean: np.ndarray | None = None
    pca_components: np.ndarray | None = None


def model_digest(model: RetrievalModel) -> str:
    """SHA-256 (hex) of a retrieval model's arrays (dtype, shape and bytes of the vocabulary and the
    PCA): what a tile records of the shared model it was built with."""
    h = hashlib.sha256()
    for name in ("vocabulary", "pca_mean", "pca_components"):
        a = getattr(model, name)
        h.update(name.encode())
        if a is not None:
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()


def fit_retrieval_model(wholes: list[LocalFeatures], config: BuildConfig) -> RetrievalModel:
    """The model a single-file build of these photos (in this order) would fit: the vocabulary of
    their :class:`VocabularySampler` sample and the PCA of their VLADs (:func:`fit_pca_if_large`)."""
    sampler = VocabularySampler(len(wholes), config)
    for w in wholes:
        sampler.add(w)
    vocab = sampler.vocabulary()
    mean, comps = fit_pca_if_large([vlad(w.root_sift(), vocab) for w in wholes], config)
    return RetrievalModel(vocab, mean, comps)


def build_database(
    photos: list[PhotoSpec], out: str | Path, config: BuildConfig | None = None, progress: bool = True,
    sizes_from: str | Path | None = None, view: str = "ground", extracts: list[PhotoExtract] | None = None,
    retrieval_model: RetrievalModel | None = None, shared_model: tuple[str, str] | None = None,
) -> DatabaseSummary:
    """Extract, index and write ``photos`` into a new database at ``out`` (replaced atomically).

    Scene coordinate: the mean of its photos' coordinates (a warning when they spread > 50 m).
    Feature sizes, normals (and with ``sizes_from``, a ground database, coordinates):
    :func:`resolve_feature_data`. ``view``: ``ground`` or ``aerial`` (UAV survey photos; recorded in
    the database for the companion's aerial ranging). ``shared_model`` = (file, sha256) with a
    ``retrieval_model``: a tile (schema 3) that refers to that shared model instead of storing it.
    """
    if view not in ("ground", "aerial"):
        raise ValueError(f"view must be 'ground' or 'aerial', got {view!r}")
    config = config or BuildConfig()
    out = Path(out)
    feature_data, size_report = resolve_feature_data(photos, sizes_from)
    if size_report.unsized:
        log.warning("%d feature ids have no size (aerial ranging will skip them): %s", len(size_report.unsized),
                    ", ".join(size_report.unsized[:10]) + (" ..." if len(size_report.unsized) > 10 else ""))
    if shared_model is not None and retrieval_model is None:
        raise ValueError("shared_model needs the retrieval_model it refers to")
    if extracts is not None and len(extracts) != len(photos):
        raise ValueError("extracts must have one entry per photo")
    by_photo = {id(p): (extracts[k] if extracts is not None else None) for k, p in enumerate(photos)}
    scenes: dict[str, list[PhotoSpec]] = {}
    for p in photos:
        scenes.setdefault(p.scene_id, []).append(p)
    sampler = VocabularySampler(len(photos), config)
    with DatabaseWriter(out) as writer:
        for sid, group in scenes.items():
            lat = float(np.mean([g.lat_deg for g in group]))
            lon = float(np.mean([g.lon_deg for g in group]))
            spread = max(
                abs(g.lat_deg - lat) * 111e3 + abs(g.lon_deg - lon) * 111e3 * math.cos(math.radians(lat))
                for g in group
            )
            if spread > 50.0:
                log.warning("scene %r: its photos' coordinates spread over ~%.0f m", sid, spread)
            heading = next((g.heading_deg for g in group if g.heading_deg is not None), None)
            writer.add_scene(SceneRecord(sid, lat, lon, heading))
        bar = tqdm(total=len(photos), desc="extracting", unit="photo", disable=not progress)
        for sid, group in scenes.items():
            for p in group:
                ex = by_photo[id(p)] or extract_photo(p, config)
                if len(ex.stored) == 0:
                    log.warning("photo %s: no keypoints (blank or featureless image)", p.label)
                pk = writer.add_photo(sid, p.label, ex.stored, ex.owner,
                                      _with_feature_data(list(ex.features), feature_data))
                if ex.retrieval is not None:
                    writer.add_retrieval_descriptors(pk, ex.retrieval.sift_u8)
                if retrieval_model is None:
                    sampler.add(ex.whole)
                bar.update(1)
        bar.close()
        vocab = sampler.vocabulary() if retrieval_model is None else retrieval_model.vocabulary
        pks, vlads = [], []
        for pk, d in tqdm(
            writer.iter_photo_descriptors(),
            total=len(photos),
            desc="indexing",
            unit="photo",
            disable=not progress,
        ):
            pks.append(pk)
            vlads.append(vlad(d, vocab))
        if retrieval_model is None:
            mean, comps = fit_pca_if_large(vlads, config)
        else:
            mean, comps = retrieval_model.pca_mean, retrieval_model.pca_components
        if shared_model is not None:
            writer.refer_to_shared_model(*shared_model)
        elif mean is not None and comps is not None:
            writer.set_meta("pca_mean", mean)
            writer.set_meta("pca_components", comps)
        for pk, v in zip(pks, vlads, strict=True):
            writer.set_global(pk, project(v, mean, comps))
        if shared_model is None:
            writer.set_meta("vocabulary", vocab)
        writer.set_meta("feature_config", dataclasses.asdict(config.features))
        writer.set_meta("box_features", bool(config.box_features and any(p.features for p in photos)))
        writer.set_meta("retrieval_config", dataclasses.asdict(config.retrieval))
        writer.set_meta("created_utc", datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))
        writer.set_meta("builder", f"scenefix {shared.__version__}")
        writer.set_meta("view", view)
        writer.set_meta("size_report", dataclasses.asdict(size_report))
        writer.publish()
    with SceneDatabase(out, cache_photos=0, retrieval_model=retrieval_model,
                       retrieval_sha256=None if shared_model is None else shared_model[1]) as db:
        return db.summary()


def build_from_manifest(
    manifest: str | Path,
    out: str | Path,
    images_root: str | Path | None = None,
    config: BuildConfig | None = None,
    progress: bool = True,
    sizes_from: str | Path | None = None,
    view: str = "ground",
) -> DatabaseSummary:
    """``scenefix-db build``: parse and validate the manifest, then :func:`build_database`."""
    return build_database(parse_manifest(manifest, images_root), out, config, progress, sizes_from, view)
