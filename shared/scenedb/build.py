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
  is the scene's single feature.

Every row is validated before any image is processed; errors name the manifest line and column.
The database is written to a temporary file beside ``out`` and renamed when complete
(:class:`~shared.scenedb.store.DatabaseWriter`), so a failed build leaves no file behind.
"""

from __future__ import annotations

import csv
import dataclasses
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
    """A feature box (photo pixels, x0 < x1, y0 < y1) with an optional WGS84 coordinate."""

    box_px: tuple[float, float, float, float]
    lat_deg: float | None = None
    lon_deg: float | None = None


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
            elif isinstance(item, list):
                vals = list(item)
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
        feats.append(FeatureSpec((x0, y0, x1, y1), lat, lon))
    return tuple(feats)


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
            specs.append(PhotoSpec(str(path), scene_id, lat, lon, heading, feats, name=image))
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
        records.append(FeatureRecord(j + 1, (x0, y0, x1, y1), f.lat_deg, f.lon_deg, int(inside.sum())))
    if len(feats) > 127:
        raise ManifestError(f"{label}: at most 127 features per photo")
    return owner, records


def build_database(
    photos: list[PhotoSpec], out: str | Path, config: BuildConfig | None = None, progress: bool = True
) -> DatabaseSummary:
    """Extract, index and write ``photos`` into a new database at ``out`` (replaced atomically).

    Scene coordinate: the mean of its photos' coordinates (a warning when they spread > 50 m).
    """
    config = config or BuildConfig()
    out = Path(out)
    rng = np.random.default_rng(config.retrieval.seed)
    scenes: dict[str, list[PhotoSpec]] = {}
    for p in photos:
        scenes.setdefault(p.scene_id, []).append(p)
    per_photo_sample = max(32, math.ceil(config.retrieval.kmeans_sample / max(1, len(photos))))
    sample: list[np.ndarray] = []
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
                try:
                    source = p.image() if callable(p.image) else p.image
                    img = load_gray(source, max_side_px=config.max_side_px, name=p.label)
                except (ImageError, FileNotFoundError) as exc:
                    raise ImageError(f"photo {p.label} (scene {sid!r}): {exc}") from exc
                local = extract_gray(img, config.features)
                owner, feats = _assign_features(local, p.features, p.label)
                if p.features and config.box_features:
                    boxes = [f.box_px for f in p.features]
                    stored, owner = extract_boxes(img, boxes, config.features, clip_to_box=True)
                    counts = np.bincount(owner.astype(np.int64), minlength=len(feats)) if len(owner) else None
                    feats = [
                        dataclasses.replace(f, n_keypoints=0 if counts is None else int(counts[j]))
                        for j, f in enumerate(feats)
                    ]
                else:
                    stored = local
                if len(stored) == 0:
                    log.warning("photo %s: no keypoints (blank or featureless image)", p.label)
                pk = writer.add_photo(sid, p.label, stored, owner, feats)
                if stored is not local:
                    writer.add_retrieval_descriptors(pk, local.sift_u8)
                if len(local):
                    k = min(per_photo_sample, len(local))
                    idx = rng.choice(len(local), k, replace=False)
                    sample.append(local.subset(idx).root_sift())
                bar.update(1)
        bar.close()
        if sample:
            desc = np.concatenate(sample)
            if desc.shape[0] > config.retrieval.kmeans_sample:
                desc = desc[rng.choice(desc.shape[0], config.retrieval.kmeans_sample, replace=False)]
            vocab = train_vocabulary(
                desc,
                config.retrieval.vocabulary_words,
                config.retrieval.kmeans_iterations,
                config.retrieval.seed,
            )
        else:
            vocab = np.zeros((1, 128), np.float32)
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
        mean = comps = None
        if len(vlads) >= config.retrieval.pca_min_photos:
            mean, comps = fit_pca(
                np.stack(vlads),
                config.retrieval.pca_dim,
                config.retrieval.pca_fit_photos,
                config.retrieval.seed,
                config.retrieval.pca_whiten,
            )
            writer.set_meta("pca_mean", mean)
            writer.set_meta("pca_components", comps)
        for pk, v in zip(pks, vlads, strict=True):
            writer.set_global(pk, project(v, mean, comps))
        writer.set_meta("vocabulary", vocab)
        writer.set_meta("feature_config", dataclasses.asdict(config.features))
        writer.set_meta("box_features", bool(config.box_features and any(p.features for p in photos)))
        writer.set_meta("retrieval_config", dataclasses.asdict(config.retrieval))
        writer.set_meta("created_utc", datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))
        writer.set_meta("builder", f"scenefix {shared.__version__}")
        writer.publish()
    with SceneDatabase(out, cache_photos=0) as db:
        return db.summary()


def build_from_manifest(
    manifest: str | Path,
    out: str | Path,
    images_root: str | Path | None = None,
    config: BuildConfig | None = None,
    progress: bool = True,
) -> DatabaseSummary:
    """``scenefix-db build``: parse and validate the manifest, then :func:`build_database`."""
    return build_database(parse_manifest(manifest, images_root), out, config, progress)
