"""Stage: persistence. The scene database is one SQLite file.

Layout (``SCHEMA_VERSION`` in ``PRAGMA user_version``, ``APPLICATION_ID`` in
``PRAGMA application_id``):

* ``meta(key, value)``: vocabulary (k-means centres, float32), optional PCA of the global
  descriptor, the feature settings used at build time (JSON), creation time, builder version.
* ``scenes``: one row per scene - id, WGS84 coordinate, optional heading.
* ``photos``: reference photos of a scene - size, keypoints (float32 x/y, original pixels),
  SIFT descriptors (uint8, lossless; RootSIFT is computed on load), the feature index of each
  keypoint (int8, -1 = outside every feature box), and the global descriptor (float16).
* ``features``: per photo, priority-ordered boxes (original pixels) with an optional WGS84
  coordinate of the sign itself and its keypoint count. Schema 2 adds, all optional: the feature's
  id (the same sign in several photos, and in the ground and the aerial database), its altitude
  (AMSL), its physical size ``width_m`` x ``height_m`` and where that came from (``size_source``:
  ``depth`` = Eq. 9 on the ground survey's depth, median over its photos; ``manifest`` = given in
  the survey manifest), its front normal (unit, ENU) and its outline in the photo (4 corners TL,
  TR, BR, BL, JSON). Sizes are what aerial ranging (Eq. 10) needs; a schema-1 database opens with
  none (aerial ranging unavailable for it).
* Schema 3 (``TILE_SCHEMA_VERSION``) is schema 2 without the retrieval model: a tile of a tiled
  database (:mod:`shared.scenedb.tiles`) stores no vocabulary or PCA but ``meta``
  ``retrieval_model_ref`` (JSON: the shared model's file in the catalogue's folder and its SHA-256),
  and opens only with that model given (:class:`SceneDatabase` ``retrieval_model``); a scenefix that
  reads schema 2 refuses it as newer. A database with its own model is still written as schema 2.

Writes go through :class:`DatabaseWriter`: a temporary file in the destination folder, one
transaction, then an atomic rename, so a failed build leaves nothing behind. Reads go through
:class:`SceneDatabase`, which refuses newer schemas, foreign files and truncated files with a
:class:`~shared.scenedb.errors.SceneDatabaseError` naming the path.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sqlite3
import tempfile
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.scenedb.errors import SceneDatabaseError
from shared.scenedb.features import DESCRIPTOR_DIM, LocalFeatures, root_sift

log = logging.getLogger(__name__)

SCHEMA_VERSION = 2
"""A self-contained database (what ``scenefix-db build`` writes). 2: feature ids, altitudes, sizes
(Eq. 9), normals and outlines. 1 is still read (no sizes)."""
TILE_SCHEMA_VERSION = 3
"""A tile that refers to its tiled database's shared retrieval model instead of storing it."""
NEWEST_SCHEMA_VERSION = TILE_SCHEMA_VERSION
"""The newest schema this scenefix reads."""
RETRIEVAL_REF_KEY = "retrieval_model_ref"
APPLICATION_ID = 0x53434E46  # "SCNF"

_DDL = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value BLOB);
CREATE TABLE scenes (
    scene_pk INTEGER PRIMARY KEY,
    scene_id TEXT NOT NULL UNIQUE,
    lat_deg REAL NOT NULL CHECK (lat_deg BETWEEN -90 AND 90),
    lon_deg REAL NOT NULL CHECK (lon_deg BETWEEN -180 AND 360),
    heading_deg REAL
);
CREATE TABLE photos (
    photo_pk INTEGER PRIMARY KEY,
    scene_pk INTEGER NOT NULL REFERENCES scenes(scene_pk),
    image TEXT NOT NULL,
    width_px INTEGER NOT NULL,
    height_px INTEGER NOT NULL,
    n_keypoints INTEGER NOT NULL,
    xy_px BLOB NOT NULL,
    sift_u8 BLOB NOT NULL,
    feature_of_kp BLOB NOT NULL,
    global_desc BLOB
);
CREATE TABLE features (
    feature_pk INTEGER PRIMARY KEY,
    photo_pk INTEGER NOT NULL REFERENCES photos(photo_pk),
    priority INTEGER NOT NULL CHECK (priority >= 1),
    x0_px REAL NOT NULL, y0_px REAL NOT NULL, x1_px REAL NOT NULL, y1_px REAL NOT NULL,
    lat_deg REAL, lon_deg REAL,
    n_keypoints INTEGER NOT NULL,
    feature_id TEXT,
    alt_m REAL,
    width_m REAL CHECK (width_m IS NULL OR width_m > 0),
    height_m REAL CHECK (height_m IS NULL OR height_m > 0),
    size_source TEXT CHECK (size_source IS NULL OR size_source IN ('depth', 'manifest')),
    normal_e REAL, normal_n REAL, normal_u REAL,
    corners_px TEXT,
    UNIQUE (photo_pk, priority)
);
CREATE INDEX photos_scene ON photos(scene_pk);
CREATE INDEX features_photo ON features(photo_pk);
"""


SIZE_SOURCES = ("depth", "manifest")


@dataclass(frozen=True)
class FeatureRecord:
    """A distinctive feature (sign) of a reference photo: priority 1..n, box in original pixels
    (x0, y0, x1, y1), optional WGS84 coordinate of the sign itself. Schema 2, all optional:
    ``feature_id``, ``alt_m`` (AMSL), physical ``width_m`` / ``height_m`` and their
    ``size_source`` (``depth``: Eq. 9 on the survey's depth; ``manifest``: given), the front
    ``normal_enu`` (unit) and the sign's outline ``corners_px`` in the photo (TL, TR, BR, BL)."""

    priority: int
    box_px: tuple[float, float, float, float]
    lat_deg: float | None = None
    lon_deg: float | None = None
    n_keypoints: int = 0
    feature_id: str | None = None
    alt_m: float | None = None
    width_m: float | None = None
    height_m: float | None = None
    size_source: str | None = None
    normal_enu: tuple[float, float, float] | None = None
    corners_px: tuple[tuple[float, float], ...] | None = None

    @property
    def has_coordinate(self) -> bool:
        return self.lat_deg is not None and self.lon_deg is not None

    @property
    def has_size(self) -> bool:
        """True when the sign's physical size is known (Eq. 10 can range it)."""
        return self.width_m is not None and self.height_m is not None


@dataclass(frozen=True)
class SceneRecord:
    scene_id: str
    lat_deg: float
    lon_deg: float
    heading_deg: float | None = None


@dataclass(frozen=True)
class PhotoRecord:
    """Metadata of a reference photo (its keypoints are loaded on demand)."""

    photo_pk: int
    scene_index: int
    image: str
    width_px: int
    height_px: int
    n_keypoints: int
    features: tuple[FeatureRecord, ...]


@dataclass(frozen=True)
class PhotoFeatures:
    """Decoded local features of a reference photo: RootSIFT (float32), keypoints and the
    feature index (0-based priority, -1 = none) of each keypoint."""

    xy_px: np.ndarray
    root_sift: np.ndarray
    feature_of_kp: np.ndarray


@dataclass(frozen=True)
class DatabaseSummary:
    path: str
    schema_version: int
    n_scenes: int
    n_photos: int
    n_features: int
    n_keypoints: int
    file_size_bytes: int
    vocabulary_words: int
    global_dim: int
    created_utc: str = ""
    extra: dict = field(default_factory=dict)
    n_features_with_size: int = 0
    n_features_sized_by_depth: int = 0
    n_features_with_normal: int = 0
    n_distinct_features: int = 0
    n_distinct_with_size: int = 0
    view: str = "ground"

    @property
    def bytes_per_scene(self) -> float:
        return self.file_size_bytes / self.n_scenes if self.n_scenes else 0.0

    def lines(self) -> list[str]:
        return [
            f"database        {self.path}",
            f"schema version  {self.schema_version}",
            f"scenes          {self.n_scenes}",
            f"photos          {self.n_photos}",
            f"features        {self.n_features}",
            f"keypoints       {self.n_keypoints}",
            f"vocabulary      {self.vocabulary_words} words, global descriptor {self.global_dim} dims",
            f"file size       {self.file_size_bytes / 1e6:.2f} MB "
            f"({self.bytes_per_scene / 1e3:.1f} kB per scene)",
            f"created         {self.created_utc or '-'}",
            f"view            {self.view}",
            f"sizes           {self.n_features_with_size} of {self.n_features} features have a size "
            f"({self.n_features_sized_by_depth} from depth, Eq. 9; "
            f"{self.n_features_with_size - self.n_features_sized_by_depth} from the manifest), "
            f"{self.n_features_with_normal} a normal; {self.n_distinct_with_size} of {self.n_distinct_features} "
            "distinct feature ids sized"
            + ("" if self.schema_version >= 2 else " (schema 1: no sizes, aerial ranging unavailable)"),
        ]

    def to_dict(self) -> dict:
        return {
            "path": self.path,
            "schema_version": self.schema_version,
            "scenes": self.n_scenes,
            "photos": self.n_photos,
            "features": self.n_features,
            "keypoints": self.n_keypoints,
            "file_size_bytes": self.file_size_bytes,
            "bytes_per_scene": self.bytes_per_scene,
            "vocabulary_words": self.vocabulary_words,
            "global_dim": self.global_dim,
            "created_utc": self.created_utc,
            "view": self.view,
            "features_with_size": self.n_features_with_size,
            "features_sized_by_depth": self.n_features_sized_by_depth,
            "features_with_normal": self.n_features_with_normal,
            "distinct_features": self.n_distinct_features,
            "distinct_features_with_size": self.n_distinct_with_size,
        }


def _blob(arr: np.ndarray, dtype) -> bytes:
    return np.ascontiguousarray(arr, dtype=dtype).tobytes()


class DatabaseWriter:
    """Writes a new database atomically: everything goes to a temporary file next to ``path``
    inside one transaction; :meth:`publish` commits and renames it onto ``path``; :meth:`abort`
    (or leaving the ``with`` block by an exception) deletes it."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        parent = self.path.resolve().parent
        if not parent.is_dir():
            raise SceneDatabaseError(f"output folder does not exist: {parent}")
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=parent)
        os.close(fd)
        self.tmp_path = Path(tmp)
        self._con = sqlite3.connect(str(self.tmp_path), isolation_level=None)
        self._con.execute("PRAGMA journal_mode=OFF")
        self._con.execute("PRAGMA synchronous=OFF")
        self._con.execute("BEGIN")
        for stmt in _DDL.strip().split(";"):
            if stmt.strip():
                self._con.execute(stmt)
        self._con.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        self._con.execute(f"PRAGMA application_id={APPLICATION_ID}")
        self._scene_pk: dict[str, int] = {}
        self._has_retrieval = False
        self._model_ref = False
        self._done = False

    def __enter__(self) -> DatabaseWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None or not self._done:
            self.abort()

    def add_scene(self, scene: SceneRecord) -> int:
        cur = self._con.execute(
            "INSERT INTO scenes (scene_id, lat_deg, lon_deg, heading_deg) VALUES (?, ?, ?, ?)",
            (
                scene.scene_id,
                float(scene.lat_deg),
                float(scene.lon_deg),
                None if scene.heading_deg is None else float(scene.heading_deg),
            ),
        )
        self._scene_pk[scene.scene_id] = int(cur.lastrowid)
        return int(cur.lastrowid)

    def add_photo(
        self,
        scene_id: str,
        image: str,
        local: LocalFeatures,
        feature_of_kp: np.ndarray,
        features: list[FeatureRecord],
    ) -> int:
        if len(feature_of_kp) != len(local):
            raise ValueError("feature_of_kp must have one entry per keypoint")
        cur = self._con.execute(
            "INSERT INTO photos (scene_pk, image, width_px, height_px, n_keypoints, xy_px, sift_u8, "
            "feature_of_kp) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (
                self._scene_pk[scene_id],
                image,
                int(local.width_px),
                int(local.height_px),
                len(local),
                _blob(local.xy_px, np.float32),
                _blob(local.sift_u8, np.uint8),
                _blob(feature_of_kp, np.int8),
            ),
        )
        photo_pk = int(cur.lastrowid)
        for f in features:
            if f.size_source is not None and f.size_source not in SIZE_SOURCES:
                raise ValueError(f"size_source must be one of {SIZE_SOURCES}, got {f.size_source!r}")
            n = f.normal_enu
            self._con.execute(
                "INSERT INTO features (photo_pk, priority, x0_px, y0_px, x1_px, y1_px, lat_deg, lon_deg, "
                "n_keypoints, feature_id, alt_m, width_m, height_m, size_source, normal_e, normal_n, normal_u, "
                "corners_px) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (photo_pk, f.priority, *map(float, f.box_px), f.lat_deg, f.lon_deg, int(f.n_keypoints),
                 f.feature_id, f.alt_m, f.width_m, f.height_m, f.size_source if f.has_size else None,
                 *((None, None, None) if n is None else tuple(float(v) for v in n)),
                 None if f.corners_px is None else json.dumps([[float(a), float(b)] for a, b in f.corners_px])),
            )
        return photo_pk

    def add_retrieval_descriptors(self, photo_pk: int, sift_u8: np.ndarray) -> None:
        """Whole-photo SIFT of a photo whose stored keypoints are its feature boxes' only: they
        feed the vocabulary and the global descriptor, and are dropped by :meth:`publish`."""
        if not self._has_retrieval:
            self._con.execute("CREATE TABLE build_retrieval (photo_pk INTEGER PRIMARY KEY, n INTEGER, sift_u8 BLOB)")
            self._has_retrieval = True
        d = np.ascontiguousarray(sift_u8, np.uint8).reshape(-1, DESCRIPTOR_DIM)
        self._con.execute(
            "INSERT INTO build_retrieval (photo_pk, n, sift_u8) VALUES (?, ?, ?)", (int(photo_pk), len(d), d.tobytes())
        )

    def iter_photo_descriptors(self):
        """Yield (photo_pk, RootSIFT float32) for every photo written so far: its whole-photo
        descriptors where :meth:`add_retrieval_descriptors` gave them, else its stored ones."""
        if self._has_retrieval:
            sql = (
                "SELECT p.photo_pk, COALESCE(r.n, p.n_keypoints), COALESCE(r.sift_u8, p.sift_u8) FROM photos p "
                "LEFT JOIN build_retrieval r ON r.photo_pk = p.photo_pk ORDER BY p.photo_pk"
            )
        else:
            sql = "SELECT photo_pk, n_keypoints, sift_u8 FROM photos ORDER BY photo_pk"
        for pk, n, blob in self._con.execute(sql):
            yield int(pk), root_sift(np.frombuffer(blob, np.uint8).reshape(n, DESCRIPTOR_DIM))

    def set_global(self, photo_pk: int, desc: np.ndarray) -> None:
        self._con.execute(
            "UPDATE photos SET global_desc = ? WHERE photo_pk = ?", (_blob(desc, np.float16), int(photo_pk))
        )

    def refer_to_shared_model(self, file: str, sha256: str) -> None:
        """Store no retrieval model but a reference to the shared one (a tile, schema 3)."""
        self.set_meta(RETRIEVAL_REF_KEY, {"file": str(file), "sha256": str(sha256)})
        self._con.execute(f"PRAGMA user_version={TILE_SCHEMA_VERSION}")
        self._model_ref = True

    def set_meta(self, key: str, value) -> None:
        if self._model_ref and key in ("vocabulary", "pca_mean", "pca_components"):
            raise ValueError(f"a tile that refers to the shared retrieval model stores no {key}")
        if isinstance(value, np.ndarray):
            value = (
                json.dumps({"dtype": str(value.dtype), "shape": list(value.shape)}).encode()
                + b"\n"
                + value.tobytes()
            )
        elif not isinstance(value, (bytes, str)):
            value = json.dumps(value)
        self._con.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, value))

    def publish(self) -> Path:
        """Commit, close and atomically move the file onto ``path``."""
        if self._has_retrieval:
            self._con.execute("DROP TABLE build_retrieval")
        self._con.execute("COMMIT")
        if self._has_retrieval:
            self._con.execute("VACUUM")
        self._con.close()
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self.tmp_path, 0o666 & ~umask)  # mkstemp creates 0600
        os.replace(self.tmp_path, self.path)
        self._done = True
        return self.path

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            self._con.close()
        with contextlib.suppress(FileNotFoundError):
            self.tmp_path.unlink()
        self._done = True


def _decode_array(value) -> np.ndarray:
    header, _, data = bytes(value).partition(b"\n")
    info = json.loads(header)
    return np.frombuffer(data, dtype=np.dtype(info["dtype"])).reshape(info["shape"]).copy()


class SceneDatabase:
    """Read access to a scene database. Scene and photo metadata and the global descriptors are
    loaded at open; the keypoints of a photo are decoded on demand and kept in an LRU cache of
    ``cache_photos`` photos (``preload=True`` decodes all at open)."""

    def __init__(self, path: str | Path, cache_photos: int = 4096, preload: bool = False,
                 retrieval_model=None, retrieval_sha256: str | None = None) -> None:
        """``retrieval_model`` (a :class:`~shared.scenedb.build.RetrievalModel`) with its
        ``retrieval_sha256``: the shared model of a tiled database, which a tile (schema 3) refers
        to instead of storing it; a database with its own model ignores them."""
        self.path = Path(path)
        self._shared_model = (retrieval_model, retrieval_sha256)
        self._cache: OrderedDict[int, PhotoFeatures] = OrderedDict()
        self._cache_photos = max(0, int(cache_photos))
        self._con = self._connect()
        try:
            self._load()
            if preload:
                self._cache_photos = max(self._cache_photos, len(self.photos))
                for i in range(len(self.photos)):
                    self.photo_features(i)
        except sqlite3.DatabaseError as exc:
            self.close()
            raise SceneDatabaseError(f"{self.path}: corrupted scene database ({exc})") from exc
        except (ValueError, TypeError, KeyError) as exc:  # a damaged metadata value (JSON, array blob)
            self.close()
            raise SceneDatabaseError(f"{self.path}: corrupted scene database metadata ({exc})") from exc
        except SceneDatabaseError:
            self.close()
            raise

    # -- opening --------------------------------------------------------------------------------
    def _connect(self) -> sqlite3.Connection:
        p = self.path
        if not p.is_file():
            raise SceneDatabaseError(f"scene database not found: {p}")
        size = p.stat().st_size
        if size < 512:
            raise SceneDatabaseError(f"{p}: not a scene database (file of {size} bytes is too small)")
        with open(p, "rb") as fh:
            header = fh.read(100)
        if header[:16] != b"SQLite format 3\x00":
            raise SceneDatabaseError(f"{p}: not a scene database (not an SQLite file)")
        # The header's page count is valid when "version-valid-for" equals the change counter.
        page_size = int.from_bytes(header[16:18], "big")
        page_size = 65536 if page_size == 1 else page_size
        n_pages = int.from_bytes(header[28:32], "big")
        if header[24:28] == header[92:96] and n_pages and page_size * n_pages > size:
            raise SceneDatabaseError(
                f"{p}: truncated scene database ({size} bytes on disk, its header says {page_size * n_pages})"
            )
        try:
            con = sqlite3.connect(f"file:{p.resolve().as_posix()}?mode=ro", uri=True, check_same_thread=False)
            version = int(con.execute("PRAGMA user_version").fetchone()[0])
            app_id = int(con.execute("PRAGMA application_id").fetchone()[0])
            page_size = int(con.execute("PRAGMA page_size").fetchone()[0])
            page_count = int(con.execute("PRAGMA page_count").fetchone()[0])
        except sqlite3.DatabaseError as exc:
            raise SceneDatabaseError(f"{p}: corrupted scene database ({exc})") from exc
        if app_id != APPLICATION_ID:
            con.close()
            raise SceneDatabaseError(f"{p}: not a scenefix scene database (application_id {app_id:#x})")
        if version > NEWEST_SCHEMA_VERSION:
            con.close()
            raise SceneDatabaseError(
                f"{p}: database schema version {version} is newer than this scenefix supports "
                f"(schema version {NEWEST_SCHEMA_VERSION}); upgrade scenefix or rebuild the database"
            )
        if version < 1:
            con.close()
            raise SceneDatabaseError(
                f"{p}: database has no schema version (user_version 0): incomplete build?"
            )
        if page_size * page_count > size:
            con.close()
            raise SceneDatabaseError(
                f"{p}: truncated scene database ({size} bytes on disk, header says {page_size * page_count})"
            )
        self.schema_version = version
        return con

    def _check_values(self, what: str, a: np.ndarray | None, lo: float, hi: float, tol: float = 2e-3) -> None:
        if a is None or a.size == 0:
            return
        if not np.isfinite(a).all() or float(a.min()) < lo - tol or float(a.max()) > hi + tol:
            raise SceneDatabaseError(f"{self.path}: corrupted scene database ({what}: values outside "
                                     f"[{lo:g}, {hi:g}] or not finite)")

    def _load(self) -> None:
        con = self._con
        meta = dict(con.execute("SELECT key, value FROM meta").fetchall())
        self.meta_raw = meta
        self.vocabulary = _decode_array(meta["vocabulary"]) if "vocabulary" in meta else None
        self.pca_mean = _decode_array(meta["pca_mean"]) if "pca_mean" in meta else None
        self.pca_components = _decode_array(meta["pca_components"]) if "pca_components" in meta else None
        self.retrieval_ref: dict | None = None
        """A tile's reference to its shared retrieval model (schema 3), else None."""
        if self.schema_version >= TILE_SCHEMA_VERSION:
            self._use_shared_model(meta)
        self.feature_config = json.loads(meta["feature_config"]) if "feature_config" in meta else {}
        self.box_features = bool(json.loads(meta["box_features"])) if "box_features" in meta else False
        """True when the photos' stored keypoints were extracted inside their feature boxes."""
        self.created_utc = meta.get("created_utc", "")
        rows = con.execute(
            "SELECT scene_pk, scene_id, lat_deg, lon_deg, heading_deg FROM scenes ORDER BY scene_pk"
        ).fetchall()
        self.scenes = [
            SceneRecord(r[1], float(r[2]), float(r[3]), None if r[4] is None else float(r[4])) for r in rows
        ]
        scene_index = {r[0]: i for i, r in enumerate(rows)}
        view = meta.get("view", "ground")
        self.view = view.decode() if isinstance(view, bytes) else str(view)
        """``ground`` or ``aerial`` (built from UAV survey photos, ``scenefix-db build --aerial``)."""
        feats: dict[int, list[FeatureRecord]] = {}
        if self.schema_version >= 2:
            sql = ("SELECT photo_pk, priority, x0_px, y0_px, x1_px, y1_px, lat_deg, lon_deg, n_keypoints, feature_id, "
                   "alt_m, width_m, height_m, size_source, normal_e, normal_n, normal_u, corners_px "
                   "FROM features ORDER BY photo_pk, priority")
        else:  # schema 1: no ids, sizes, normals or outlines
            sql = ("SELECT photo_pk, priority, x0_px, y0_px, x1_px, y1_px, lat_deg, lon_deg, n_keypoints "
                   "FROM features ORDER BY photo_pk, priority")
        for row in con.execute(sql):
            pk, pr, x0, y0, x1, y1, la, lo, nk = row[:9]
            extra = {}
            if len(row) > 9:
                fid, alt, wm, hm, src, ne, nn, nu, cj = row[9:]
                corners = None
                if cj is not None:
                    c = json.loads(cj)
                    if not (isinstance(c, list) and len(c) == 4
                            and all(isinstance(p, list) and len(p) == 2 for p in c)):
                        raise ValueError(f"feature corners_px must be 4 [u, v] pairs, got {cj!r}")
                    corners = tuple((float(p[0]), float(p[1])) for p in c)
                normal = None if ne is None or nn is None or nu is None else (float(ne), float(nn), float(nu))
                extra = {"feature_id": fid, "alt_m": alt, "width_m": wm, "height_m": hm, "size_source": src,
                         "normal_enu": normal, "corners_px": corners}
            feats.setdefault(pk, []).append(FeatureRecord(int(pr), (x0, y0, x1, y1), la, lo, int(nk), **extra))
        photos, globals_ = [], []
        for pk, spk, image, w, h, n, g in con.execute(
            "SELECT photo_pk, scene_pk, image, width_px, height_px, n_keypoints, global_desc "
            "FROM photos ORDER BY photo_pk"
        ):
            if spk not in scene_index:
                raise SceneDatabaseError(f"{self.path}: photo {pk} refers to a missing scene")
            photos.append(
                PhotoRecord(
                    int(pk), scene_index[spk], image, int(w), int(h), int(n), tuple(feats.get(pk, ()))
                )
            )
            globals_.append(None if g is None else np.frombuffer(g, np.float16))
        self.photos = photos
        if photos and self.vocabulary is None:
            raise SceneDatabaseError(f"{self.path}: database has photos but no vocabulary (incomplete build)")
        dims = {g.size for g in globals_ if g is not None}
        if len(dims) > 1:
            raise SceneDatabaseError(f"{self.path}: inconsistent global descriptor sizes {sorted(dims)}")
        if any(g is None for g in globals_):
            raise SceneDatabaseError(f"{self.path}: some photos have no global descriptor (incomplete build)")
        dim = dims.pop() if dims else 0
        self.global_matrix = (
            np.stack(globals_).astype(np.float32) if photos else np.zeros((0, dim), np.float32)
        )
        # Value ranges the build guarantees (SQLite has no checksums: a flipped bit in a blob would
        # otherwise reach the arithmetic as an overflow or NaN): the vocabulary holds k-means centres
        # of RootSIFT descriptors (non-negative, unit length), the global descriptors and the PCA mean
        # are unit-length VLADs (float16); the whitened PCA components are unit directions divided by
        # the square root of an eigenvalue floored at 1e-6 of the largest (measured: |c| <= 3.4 at
        # 10 000 scenes), so 1e6 is a loose bound that a flipped exponent bit (~1e37) still breaks.
        self._check_values("vocabulary", self.vocabulary, 0.0, 1.0)
        self._check_values("global descriptors", self.global_matrix, -1.0, 1.0)
        self._check_values("PCA mean", self.pca_mean, -1.0, 1.0)
        self._check_values("PCA components", self.pca_components, -1e6, 1e6)
        self.scene_latlon_deg = (
            np.array([[s.lat_deg, s.lon_deg] for s in self.scenes], float)
            if self.scenes
            else np.zeros((0, 2))
        )
        self.photo_scene_index = np.array([p.scene_index for p in photos], dtype=np.int64)

    def _use_shared_model(self, meta: dict) -> None:
        raw = meta.get(RETRIEVAL_REF_KEY)
        if raw is None:
            raise SceneDatabaseError(f"{self.path}: schema {self.schema_version} database without a reference to "
                                     "its shared retrieval model (incomplete build?)")
        if self.vocabulary is not None:
            raise SceneDatabaseError(f"{self.path}: schema {self.schema_version} tile refers to a shared retrieval "
                                     "model but also stores its own vocabulary (a damaged or hand-edited tile)")
        ref = json.loads(raw)
        if not (isinstance(ref, dict) and isinstance(ref.get("file"), str) and isinstance(ref.get("sha256"), str)):
            raise ValueError(f"{RETRIEVAL_REF_KEY} must name a file and its sha256, got {raw!r}")
        self.retrieval_ref = ref
        model, sha = self._shared_model
        if model is None:
            raise SceneDatabaseError(
                f"{self.path}: a tile of a tiled database: its retrieval model (vocabulary, PCA) is the shared "
                f"{ref['file']} of the tiled database's folder, not in this file; open that folder "
                f"({self.path.resolve().parent.parent}) instead of the tile")
        if sha != ref["sha256"]:
            raise SceneDatabaseError(
                f"{self.path}: built with the retrieval model {ref['sha256'][:12]}, the tiled database's "
                f"{ref['file']} is {str(sha)[:12]}: the tile belongs to another build (rebuild it)")
        self.vocabulary, self.pca_mean, self.pca_components = model.vocabulary, model.pca_mean, model.pca_components

    # -- access -----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.scenes)

    def __enter__(self) -> SceneDatabase:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        con = getattr(self, "_con", None)
        if con is not None:
            con.close()
            self._con = None

    def photo_features(self, photo_index: int) -> PhotoFeatures:
        """Decoded keypoints of photo ``photo_index`` (0-based position in :attr:`photos`)."""
        hit = self._cache.get(photo_index)
        if hit is not None:
            self._cache.move_to_end(photo_index)
            return hit
        rec = self.photos[photo_index]
        try:
            row = self._con.execute(
                "SELECT xy_px, sift_u8, feature_of_kp FROM photos WHERE photo_pk = ?", (rec.photo_pk,)
            ).fetchone()
        except sqlite3.DatabaseError as exc:
            raise SceneDatabaseError(f"{self.path}: corrupted scene database ({exc})") from exc
        n = rec.n_keypoints
        try:
            xy = np.frombuffer(row[0], np.float32).reshape(n, 2)
            sift = np.frombuffer(row[1], np.uint8).reshape(n, DESCRIPTOR_DIM)
            fidx = np.frombuffer(row[2], np.int8).reshape(n)
        except (TypeError, ValueError) as exc:
            raise SceneDatabaseError(f"{self.path}: photo {rec.image!r} has malformed keypoint data") from exc
        # keypoints lie in the photo (pixel centres, original pixels): a flipped exponent bit that
        # makes a coordinate huge or NaN is caught; one that makes it tiny stays in the photo (one
        # wrong keypoint, an outlier to RANSAC)
        if n and not (np.isfinite(xy).all() and xy.min() >= -1.0 and float(xy[:, 0].max()) <= rec.width_px
                      and float(xy[:, 1].max()) <= rec.height_px):
            raise SceneDatabaseError(f"{self.path}: photo {rec.image!r} has keypoint coordinates outside the "
                                     "photo (corrupted scene database)")
        pf = PhotoFeatures(xy, root_sift(sift), fidx)
        if self._cache_photos:
            self._cache[photo_index] = pf
            if len(self._cache) > self._cache_photos:
                self._cache.popitem(last=False)
        return pf

    def features_by_id(self) -> dict[str, FeatureRecord]:
        """One record per feature id (the first photo's), for the sign's id-level data (size,
        normal, coordinate); features without an id are not listed."""
        out: dict[str, FeatureRecord] = {}
        for p in self.photos:
            for f in p.features:
                if f.feature_id is not None and f.feature_id not in out:
                    out[f.feature_id] = f
        return out

    def summary(self) -> DatabaseSummary:
        n_features = sum(len(p.features) for p in self.photos)
        all_f = [f for p in self.photos for f in p.features]
        by_id = self.features_by_id()
        return DatabaseSummary(
            path=str(self.path),
            schema_version=self.schema_version,
            n_scenes=len(self.scenes),
            n_photos=len(self.photos),
            n_features=n_features,
            n_keypoints=sum(p.n_keypoints for p in self.photos),
            file_size_bytes=self.path.stat().st_size,
            vocabulary_words=0 if self.vocabulary is None else int(self.vocabulary.shape[0]),
            global_dim=int(self.global_matrix.shape[1]),
            created_utc=str(self.created_utc),
            n_features_with_size=sum(f.has_size for f in all_f),
            n_features_sized_by_depth=sum(f.has_size and f.size_source == "depth" for f in all_f),
            n_features_with_normal=sum(f.normal_enu is not None for f in all_f),
            n_distinct_features=len(by_id),
            n_distinct_with_size=sum(f.has_size for f in by_id.values()),
            view=self.view,
        )
