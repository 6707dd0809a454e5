"""Stage: geographic tiles. A city's scene database as a folder of tiles with a small catalogue.

Layout of a tiled database (a folder)::

    catalogue.json        schema, tile size, the shared model's file and SHA-256, one entry per tile
                          (grid row and column, file, counts, build time)
    retrieval.npz         the shared retrieval model: vocabulary and optional PCA, stored once
    tiles/<TILE>.sqlite   one scene database per tile, without the model (store.TILE_SCHEMA_VERSION:
                          it records the model's SHA-256 and opens only with it)

Versions: catalogue schema 2 (this one) and its tiles of store schema 3. Catalogue schema 1 (the
first tiled builds, 2026-12-20) had tiles that each stored the whole model (8 MB with the PCA):
they are still read, and a tile rebuilt in such a folder is written the new way (the folder's
catalogue becomes schema 2; its old tiles keep working). A newer catalogue, or a tile opened on its
own, is refused with a message that says so.

Tiles are cells of a fixed latitude / longitude grid, ``tile_deg`` on a side (default 0.01 deg:
1.1 km north-south, 0.6-1.1 km east-west in inhabited latitudes). A fixed grid rather than H3 or a
quadtree: no dependency, a tile's id and its neighbours are integer arithmetic on the coordinate,
and a street re-surveyed changes only the tile its photos fall in. A scene belongs to the tile of
its coordinate; a tile holds only its own scenes (no overlap) and a vehicle near a border loads the
neighbouring tiles too (:class:`TileWindow`).

Every tile is built with the same retrieval model, fitted once on the whole survey (the one a
single-file build of the same photos fits), so global descriptors of different tiles compare and
the tiles loaded together behave as one database (:class:`MergedDatabase`): a tiled build gives
the fixes of the single-file build. A tile is rebuilt alone (``only_tiles``) with the stored model.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from shared.scenedb.build import (
    BuildConfig,
    PhotoExtract,
    PhotoSpec,
    RetrievalModel,
    build_database,
    fit_retrieval_model,
    model_digest,
)
from shared.scenedb.errors import SceneDatabaseError
from shared.scenedb.store import DatabaseSummary, SceneDatabase

log = logging.getLogger(__name__)

CATALOGUE = "catalogue.json"
RETRIEVAL = "retrieval.npz"
CATALOGUE_SCHEMA = 2
"""2: the retrieval model is stored once (``retrieval``: file and SHA-256) and tiles refer to it.
1: every tile also stored the model (still read)."""
DEFAULT_TILE_DEG = 0.01
_M_PER_DEG = 111_320.0


def tile_index(lat_deg: float, lon_deg: float, tile_deg: float = DEFAULT_TILE_DEG) -> tuple[int, int]:
    """(row, column) of the grid cell holding the coordinate."""
    return int(math.floor(lat_deg / tile_deg)), int(math.floor(lon_deg / tile_deg))


def tile_id(row: int, col: int) -> str:
    """A tile's file-safe name, e.g. ``r+5569_c+1319``."""
    return f"r{row:+d}_c{col:+d}"


def tiles_within(lat_deg: float, lon_deg: float, radius_m: float, tile_deg: float) -> set[tuple[int, int]]:
    """Every tile that has a point within ``radius_m`` of the coordinate (a bounding box in degrees
    around it, rounded out to whole tiles)."""
    dlat = radius_m / _M_PER_DEG
    dlon = radius_m / (_M_PER_DEG * max(math.cos(math.radians(lat_deg)), 1e-6))
    r0, c0 = tile_index(lat_deg - dlat, lon_deg - dlon, tile_deg)
    r1, c1 = tile_index(lat_deg + dlat, lon_deg + dlon, tile_deg)
    return {(r, c) for r in range(r0, r1 + 1) for c in range(c0, c1 + 1)}


def is_tiled(path: str | Path) -> bool:
    return Path(path).is_dir() and (Path(path) / CATALOGUE).is_file()


@dataclass(frozen=True)
class TileEntry:
    tile: str
    row: int
    col: int
    file: str
    n_scenes: int
    n_photos: int
    built_utc: str


@dataclass(frozen=True)
class Catalogue:
    """The catalogue of a tiled database (``catalogue.json``)."""

    root: Path
    tile_deg: float
    tiles: dict[tuple[int, int], TileEntry]
    retrieval_sha256: str | None = None
    """The shared model's SHA-256 (:func:`~shared.scenedb.build.model_digest`); None in a schema-1
    catalogue, whose tiles store their own copy."""
    schema: int = CATALOGUE_SCHEMA

    @classmethod
    def load(cls, root: str | Path) -> Catalogue:
        root = Path(root)
        path = root / CATALOGUE
        try:
            d = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise SceneDatabaseError(f"{path}: not a readable tile catalogue ({exc})") from exc
        schema = d.get("schema") if isinstance(d, dict) else None
        if not isinstance(schema, int) or schema < 1:
            raise SceneDatabaseError(f"{path}: not a tile catalogue (schema {schema!r})")
        if schema > CATALOGUE_SCHEMA:
            raise SceneDatabaseError(f"{path}: catalogue schema {schema} is newer than this scenefix reads "
                                     f"(1 to {CATALOGUE_SCHEMA}); upgrade scenefix")
        try:
            tiles = {}
            for t in d.get("tiles", []):
                e = TileEntry(**t)
                tiles[(e.row, e.col)] = e
            sha = None
            if schema >= 2:
                ret = d["retrieval"]
                if ret.get("file") != RETRIEVAL or not isinstance(ret.get("sha256"), str):
                    raise ValueError(f"retrieval must be {{'file': {RETRIEVAL!r}, 'sha256': ...}}, got {ret!r}")
                sha = ret["sha256"]
            return cls(root, float(d["tile_deg"]), tiles, sha, schema)
        except (KeyError, TypeError, ValueError) as exc:
            raise SceneDatabaseError(f"{path}: damaged tile catalogue ({exc!r})") from exc

    def save(self) -> None:
        if self.retrieval_sha256 is None:
            raise SceneDatabaseError(f"{self.root}: a catalogue is saved with its retrieval model's SHA-256")
        d = {"schema": CATALOGUE_SCHEMA, "tile_deg": self.tile_deg,
             "retrieval": {"file": RETRIEVAL, "sha256": self.retrieval_sha256},
             "tiles": [dataclasses.asdict(self.tiles[k]) for k in sorted(self.tiles)]}
        tmp = self.root / f".{CATALOGUE}.{os.getpid()}.tmp"
        tmp.write_text(json.dumps(d, indent=1))
        os.replace(tmp, self.root / CATALOGUE)

    def path_of(self, key: tuple[int, int]) -> Path:
        return self.root / self.tiles[key].file

    def retrieval_model(self) -> tuple[RetrievalModel, str]:
        """The shared retrieval model and its SHA-256, checked against the catalogue's."""
        path = self.root / RETRIEVAL
        try:
            with np.load(path, allow_pickle=False) as z:
                model = RetrievalModel(z["vocabulary"], z["pca_mean"] if "pca_mean" in z else None,
                                       z["pca_components"] if "pca_components" in z else None)
        except (OSError, ValueError, KeyError) as exc:
            raise SceneDatabaseError(f"{path}: unreadable retrieval model ({exc})") from exc
        sha = model_digest(model)
        if self.retrieval_sha256 is not None and sha != self.retrieval_sha256:
            raise SceneDatabaseError(f"{path}: its model ({sha[:12]}) is not the one the catalogue and its tiles "
                                     f"were built with ({self.retrieval_sha256[:12]}): replaced or damaged")
        return model, sha

    def open_tile(self, key: tuple[int, int], model: tuple[RetrievalModel, str], cache_photos: int = 4096,
                  preload: bool = False) -> SceneDatabase:
        """One tile, given the shared ``model`` (:meth:`retrieval_model`)."""
        return SceneDatabase(self.path_of(key), cache_photos=cache_photos, preload=preload,
                             retrieval_model=model[0], retrieval_sha256=model[1])


def _save_model(root: Path, model: RetrievalModel) -> None:
    arrays = {"vocabulary": model.vocabulary}
    if model.pca_mean is not None and model.pca_components is not None:
        arrays.update(pca_mean=model.pca_mean, pca_components=model.pca_components)
    tmp = root / f".{RETRIEVAL}.{os.getpid()}.tmp"
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, root / RETRIEVAL)


def build_tiled(
    photos: list[PhotoSpec],
    extracts: list[PhotoExtract],
    out_dir: str | Path,
    config: BuildConfig | None = None,
    tile_deg: float | None = None,
    only_tiles: Iterable[str] | None = None,
    view: str = "ground",
) -> Catalogue:
    """Write ``photos`` (with their ``extracts``, :mod:`shared.scenedb.parallel`) as a tiled
    database in ``out_dir``. A new folder gets a retrieval model fitted on all of them; an existing
    one keeps its model and tile size, and only the tiles the photos fall in (or ``only_tiles``)
    are rebuilt, each replaced atomically. Scenes are assigned to tiles by their photos' mean
    coordinate."""
    config = config or BuildConfig()
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    (root / "tiles").mkdir(exist_ok=True)
    if is_tiled(root):
        cat = Catalogue.load(root)
        if tile_deg is not None and abs(tile_deg - cat.tile_deg) > 1e-12:
            raise SceneDatabaseError(f"{root}: its tiles are {cat.tile_deg} deg, not {tile_deg}")
        model, sha = cat.retrieval_model()
    else:
        model = fit_retrieval_model([e.whole for e in extracts], config)
        sha = model_digest(model)
        cat = Catalogue(root, float(tile_deg or DEFAULT_TILE_DEG), {}, sha)
        _save_model(root, model)
    by_scene: dict[str, list[int]] = {}
    for i, p in enumerate(photos):
        by_scene.setdefault(p.scene_id, []).append(i)
    groups: dict[tuple[int, int], list[int]] = {}
    for idx in by_scene.values():
        lat = float(np.mean([photos[i].lat_deg for i in idx]))
        lon = float(np.mean([photos[i].lon_deg for i in idx]))
        groups.setdefault(tile_index(lat, lon, cat.tile_deg), []).extend(idx)
    wanted = None if only_tiles is None else set(only_tiles)
    tiles = dict(cat.tiles)
    for key in sorted(groups):
        tid = tile_id(*key)
        if wanted is not None and tid not in wanted:
            continue
        idx = sorted(groups[key])
        rel = f"tiles/{tid}.sqlite"
        s = build_database([photos[i] for i in idx], root / rel, config, progress=False, view=view,
                           extracts=[extracts[i] for i in idx], retrieval_model=model,
                           shared_model=(RETRIEVAL, sha))
        tiles[key] = TileEntry(tid, key[0], key[1], rel, s.n_scenes, s.n_photos,
                               datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))
        log.info("tile %s: %d scenes, %d photos", tid, s.n_scenes, s.n_photos)
    cat = Catalogue(root, cat.tile_deg, tiles, sha)
    cat.save()
    return cat


class MergedDatabase:
    """Several tiles presented as one database (what :class:`~shared.scenedb.recognise.Recogniser`
    reads): photos, scenes, global descriptors and the photos' keypoints of every tile, indexed
    one after the other. The tiles must share one retrieval model (a tiled build guarantees it)."""

    def __init__(self, dbs: list[SceneDatabase], names: list[str] | None = None) -> None:
        if not dbs:
            raise SceneDatabaseError("no tile to load")
        self.dbs = dbs
        self.names = names or [str(d.path) for d in dbs]
        first = dbs[0]
        for d in dbs[1:]:
            if d.vocabulary is not None and first.vocabulary is not None and not np.array_equal(
                    d.vocabulary, first.vocabulary):
                raise SceneDatabaseError(f"{d.path}: its vocabulary differs from {first.path}'s: not one tiled build")
        self.vocabulary = first.vocabulary
        self.pca_mean, self.pca_components = first.pca_mean, first.pca_components
        self.feature_config = first.feature_config
        self.box_features = any(d.box_features for d in dbs)
        self.view = first.view
        self.scenes, self.photos, self._where = [], [], []
        for k, d in enumerate(dbs):
            off = len(self.scenes)
            self.scenes.extend(d.scenes)
            for j, p in enumerate(d.photos):
                self.photos.append(dataclasses.replace(p, scene_index=p.scene_index + off))
                self._where.append((k, j))
        dims = {d.global_matrix.shape[1] for d in dbs if len(d.photos)}
        if len(dims) > 1:
            raise SceneDatabaseError(f"tiles with different global descriptor sizes {sorted(dims)}")
        self.global_matrix = (np.concatenate([d.global_matrix for d in dbs if len(d.photos)])
                              if self.photos else np.zeros((0, dims.pop() if dims else 0), np.float32))
        self.scene_latlon_deg = (np.array([[s.lat_deg, s.lon_deg] for s in self.scenes], float)
                                 if self.scenes else np.zeros((0, 2)))
        self.photo_scene_index = np.array([p.scene_index for p in self.photos], dtype=np.int64)

    def __len__(self) -> int:
        return len(self.scenes)

    def photo_features(self, photo_index: int):
        k, j = self._where[photo_index]
        return self.dbs[k].photo_features(j)

    def summary(self) -> DatabaseSummary:
        parts = [d.summary() for d in self.dbs]
        s0 = parts[0]
        add = {f.name: sum(getattr(p, f.name) for p in parts) for f in dataclasses.fields(DatabaseSummary)
               if f.type in ("int", int) and f.name not in ("schema_version", "vocabulary_words", "global_dim")}
        return dataclasses.replace(s0, path=", ".join(self.names), **add)

    def close(self) -> None:
        for d in self.dbs:
            d.close()

    def __enter__(self) -> MergedDatabase:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_tiles(root: str | Path, keys: Iterable[tuple[int, int]] | None = None, cache_photos: int = 4096,
               preload: bool = False, model: tuple[RetrievalModel, str] | None = None) -> MergedDatabase:
    """The tiles ``keys`` of a tiled database (all when None; keys without a tile are skipped).
    ``model``: the shared retrieval model and its SHA-256 when already loaded (else read here)."""
    cat = Catalogue.load(root)
    keys = sorted(cat.tiles if keys is None else (k for k in keys if k in cat.tiles))
    if not keys:
        raise SceneDatabaseError(f"{root}: no tile there")
    model = model or cat.retrieval_model()
    dbs: list[SceneDatabase] = []
    try:
        for k in keys:
            d = cat.open_tile(k, model, cache_photos=cache_photos, preload=preload)
            if dbs:  # a schema-1 tile stores its own copy of the model: keep one in memory (8 MB with PCA)
                for name in ("vocabulary", "pca_mean", "pca_components"):
                    a, b = getattr(dbs[0], name), getattr(d, name)
                    if a is not None and b is not None and a.shape == b.shape and np.array_equal(a, b):
                        setattr(d, name, a)
            dbs.append(d)
    except BaseException:
        for d in dbs:
            d.close()
        raise
    return MergedDatabase(dbs, [cat.tiles[k].tile for k in keys])


class TileWindow:
    """The tiles within ``radius_m`` (the geofence plus a margin) of the vehicle, kept loaded as it
    moves. :meth:`update` is cheap and never blocks: when the needed set changes it starts loading
    the new set in a background thread (opening the new tiles, building a new
    :class:`~shared.scenedb.recognise.Recogniser`), and :meth:`recogniser` keeps returning the old
    one until the new one is ready, so the frame loop never waits for a swap.

    ``make_recogniser(database)`` builds a recogniser on a :class:`MergedDatabase`."""

    def __init__(self, root: str | Path, radius_m: float, make_recogniser, cache_photos: int = 4096) -> None:
        if not radius_m > 0:
            raise ValueError(f"radius_m must be > 0, got {radius_m}")
        self.catalogue = Catalogue.load(root)
        self._model = self.catalogue.retrieval_model()  # once: the tiles of every swap share it
        self.radius_m = float(radius_m)
        self._make = make_recogniser
        self._cache_photos = cache_photos
        self._lock = threading.Lock()
        self._current = None
        self._current_keys: frozenset = frozenset()
        self._loading: frozenset | None = None
        self._thread: threading.Thread | None = None
        self._retired: list = []
        self._in_use: dict[int, int] = {}
        self.swaps = 0
        self.last_error: str | None = None

    def wanted(self, lat_deg: float, lon_deg: float) -> frozenset:
        keys = tiles_within(lat_deg, lon_deg, self.radius_m, self.catalogue.tile_deg)
        return frozenset(k for k in keys if k in self.catalogue.tiles)

    def update(self, lat_deg: float, lon_deg: float, wait: bool = False) -> bool:
        """Ask for the tiles around (lat, lon); True when a (re)load was started. ``wait``: block
        until it is done (start-up, tests)."""
        keys = self.wanted(lat_deg, lon_deg)
        with self._lock:
            running = None
            if keys == self._current_keys or keys == self._loading or not keys:
                busy = self._thread
                started = False
            else:
                if self._thread is not None and self._thread.is_alive():
                    running = self._thread
                    if not wait:
                        return False  # one load at a time; the next update asks again
                    busy = None
                else:
                    running = None
                if running is None:
                    self._loading = keys
                    self._thread = threading.Thread(target=self._load, args=(keys,), name="tile-window",
                                                    daemon=True)
                    self._thread.start()
                    busy, started = self._thread, True
        if wait and running is not None:  # another load first, then this one
            running.join()
            return self.update(lat_deg, lon_deg, wait=True)
        if wait and busy is not None:
            busy.join()
        return started

    def load_all(self) -> None:
        """Load every tile of the catalogue, here and now (a vehicle with no position yet)."""
        keys = frozenset(self.catalogue.tiles)
        with self._lock:
            self._loading = keys
        self._load(keys)

    def _load(self, keys: frozenset) -> None:
        try:
            rec = self._make(open_tiles(self.catalogue.root, keys, cache_photos=self._cache_photos,
                                        model=self._model))
        except Exception as exc:  # noqa: BLE001 - a failed load keeps the old window, and says why
            self.last_error = f"tiles {sorted(keys)}: {exc}"
            log.error("tile window: %s", self.last_error)
            with self._lock:
                self._loading = None
            return
        with self._lock:
            old, self._current, self._current_keys, self._loading = self._current, rec, keys, None
            if old is not None:
                self._retired.append(old)
            self.swaps += 1
        log.info("tile window: %d tile(s) loaded (%s)", len(keys), ", ".join(tile_id(*k) for k in sorted(keys)))
        self._close_unused()

    def _close_unused(self) -> None:
        """Close the retired recognisers no frame is using any more."""
        with self._lock:
            done = [r for r in self._retired if not self._in_use.get(id(r))]
            self._retired = [r for r in self._retired if self._in_use.get(id(r))]
        for r in done:
            r.close()

    @contextlib.contextmanager
    def use(self):
        """The current recogniser (None before the first load), kept open for the ``with`` block
        even if a swap retires it meanwhile."""
        with self._lock:
            rec = self._current
            if rec is not None:
                self._in_use[id(rec)] = self._in_use.get(id(rec), 0) + 1
        try:
            yield rec
        finally:
            if rec is not None:
                with self._lock:
                    self._in_use[id(rec)] -= 1
                    if not self._in_use[id(rec)]:
                        del self._in_use[id(rec)]
                self._close_unused()

    def recogniser(self):
        """The current recogniser (None before the first load). It may be closed by a later swap:
        a frame loop uses :meth:`use` instead."""
        with self._lock:
            return self._current

    @property
    def tiles(self) -> list[str]:
        with self._lock:
            return [tile_id(*k) for k in sorted(self._current_keys)]

    def close(self) -> None:
        t = self._thread
        if t is not None:
            t.join()
        with self._lock:
            done = [r for r in [self._current, *self._retired] if r is not None]
            self._current, self._retired = None, []
        for r in done:
            r.close()


class TiledRecogniser:
    """A recogniser over a tiled database that keeps only the tiles near the vehicle loaded: it
    answers :meth:`recognise` like :class:`~shared.scenedb.recognise.Recogniser`, and each call's
    geofence prior moves its :class:`TileWindow` (``radius_m``: the geofence plus a margin; a swap
    loads in the background, the call itself uses the tiles loaded now). Without a prior yet (GPS
    denied from the start) every tile is loaded once at construction, or only those around
    ``start_latlon`` when given."""

    def __init__(self, root: str | Path, radius_m: float, make_recogniser, start_latlon: tuple | None = None,
                 cache_photos: int = 4096) -> None:
        self.window = TileWindow(root, radius_m, make_recogniser, cache_photos)
        if start_latlon is not None:
            self.window.update(float(start_latlon[0]), float(start_latlon[1]), wait=True)
        if self.window.recogniser() is None:
            self.window.load_all()
        if self.window.recogniser() is None:
            raise SceneDatabaseError(f"{root}: no tile could be loaded ({self.window.last_error})")

    @property
    def db(self):
        return self.window.recogniser().db

    @property
    def config(self):
        return self.window.recogniser().config

    def recognise(self, frame, boxes_px=None, prior_lat_deg=None, prior_lon_deg=None, radius_m=None):
        if prior_lat_deg is not None and prior_lon_deg is not None:
            self.window.update(float(prior_lat_deg), float(prior_lon_deg))
        with self.window.use() as rec:
            return rec.recognise(frame, boxes_px=boxes_px, prior_lat_deg=prior_lat_deg,
                                 prior_lon_deg=prior_lon_deg, radius_m=radius_m)

    def close(self) -> None:
        self.window.close()

    def __enter__(self) -> TiledRecogniser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
