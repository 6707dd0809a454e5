"""Stage: parallel extraction. The per-photo work of a build (decode, SIFT, feature boxes) as Dask
tasks on a ``dask.distributed`` cluster: a ``LocalCluster`` of worker processes on this machine by
default, or a running cluster given by its scheduler address (``tcp://host:8786``; its workers
need scenefix installed and the photos at the same paths).

Only the extraction is distributed: the database itself is written by one process (SQLite has one
writer), in the manifest's order, so a parallel build gives the same file as a serial one.

* A photo that fails (unreadable, corrupt) is reported with its reason, never dropped silently:
  :func:`extract_photos` returns it in ``failures``, and the caller refuses the build unless told to
  leave such photos out.
* Resume: with ``cache_dir`` every extracted photo is kept there (one ``.npz`` per photo, keyed by
  its path, size, modification time, boxes and the feature settings); a build run again after an
  interruption or a failure extracts only what is missing.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.scenedb.build import BuildConfig, PhotoExtract, PhotoSpec, extract_photo
from shared.scenedb.errors import ImageError, SceneDBError
from shared.scenedb.features import LocalFeatures
from shared.scenedb.store import FeatureRecord

log = logging.getLogger(__name__)


@dataclass
class ExtractReport:
    """What :func:`extract_photos` did: one extract per photo (None where it failed), the failed
    photos with their reasons, how many came from the resume cache and how many workers ran."""

    extracts: list[PhotoExtract | None]
    failures: list[tuple[str, str]] = field(default_factory=list)
    from_cache: int = 0
    workers: int = 0


def _extract_or_error(spec: PhotoSpec, config: BuildConfig) -> tuple[str, object]:
    """Runs on a worker: never raises for a bad photo, so one photo cannot fail the batch."""
    try:
        return "ok", extract_photo(spec, config)
    except ImageError as exc:
        return "error", str(exc)
    except Exception as exc:  # noqa: BLE001 - a worker reports any failure as the photo's
        return "error", f"photo {spec.label}: {type(exc).__name__}: {exc}"


def cache_key(spec: PhotoSpec, config: BuildConfig) -> str | None:
    """A stable key of what the extraction of ``spec`` depends on; None for an in-memory image."""
    if not isinstance(spec.image, (str, Path)):
        return None
    path = Path(spec.image)
    try:
        st = path.stat()
    except OSError:
        return None
    blob = json.dumps([str(path.resolve()), st.st_size, st.st_mtime_ns,
                       [dataclasses.asdict(f) for f in spec.features],
                       dataclasses.asdict(config.features), config.max_side_px, config.box_features],
                      sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()


def _lf_arrays(prefix: str, lf: LocalFeatures) -> dict:
    return {f"{prefix}_xy": lf.xy_px, f"{prefix}_sift": lf.sift_u8, f"{prefix}_size": lf.size_px,
            f"{prefix}_wh": np.array([lf.width_px, lf.height_px], np.int64)}


def _lf_from(prefix: str, z) -> LocalFeatures:
    w, h = (int(v) for v in z[f"{prefix}_wh"])
    return LocalFeatures(z[f"{prefix}_xy"], z[f"{prefix}_sift"], z[f"{prefix}_size"], w, h)


def save_extract(path: Path, ex: PhotoExtract) -> None:
    """Write one extract atomically (a temporary file renamed)."""
    arrays = {**_lf_arrays("stored", ex.stored), "owner": ex.owner,
              "features": np.frombuffer(json.dumps([dataclasses.asdict(f) for f in ex.features]).encode(), np.uint8),
              "label": np.frombuffer(ex.label.encode(), np.uint8)}
    if ex.retrieval is not None:
        arrays.update(_lf_arrays("retrieval", ex.retrieval))
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def load_extract(path: Path) -> PhotoExtract | None:
    """Read one extract; None when the file is unreadable (it is then extracted again)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            feats = tuple(FeatureRecord(**{k: (tuple(map(tuple, v)) if k == "corners_px" and v is not None
                                               else tuple(v) if isinstance(v, list) else v)
                                           for k, v in d.items()})
                          for d in json.loads(bytes(z["features"]).decode()))
            retrieval = _lf_from("retrieval", z) if "retrieval_xy" in z else None
            return PhotoExtract(bytes(z["label"]).decode(), _lf_from("stored", z), z["owner"], feats, retrieval)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("resume cache %s unreadable (%s): extracting again", path, exc)
        return None


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None):
    """A ``dask.distributed`` client: connected to ``scheduler`` when given, else to a new
    ``LocalCluster`` of ``workers`` single-threaded worker processes (default: one per CPU),
    closed on exit. Its scheduler's INFO chatter (start, workers, clients: 40 lines a build) is
    logged only with ``-v``."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:
        raise SceneDBError("--workers and --scheduler need dask.distributed: pip install 'scenefix[city]'") from exc
    if not log.isEnabledFor(logging.DEBUG):
        logging.getLogger("distributed").setLevel(logging.WARNING)  # set to INFO by its import

    if scheduler:
        client = Client(scheduler)
        try:
            yield client
        finally:
            client.close()
        return
    n = max(1, int(workers or os.cpu_count() or 1))
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        client.run(_one_thread)  # N workers on N cores: each worker's OpenCV and BLAS on one thread
        yield client


def _one_thread() -> None:
    import cv2

    from shared.scenedb.threads import limit_blas_threads

    cv2.setNumThreads(1)
    limit_blas_threads(1)


def extract_photos(
    photos: list[PhotoSpec],
    config: BuildConfig,
    client=None,
    cache_dir: str | Path | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ExtractReport:
    """Extract every photo, on ``client`` (a ``distributed.Client``) when given, else here.

    Results keep the order of ``photos``. ``progress(done, total)`` is called as photos finish.
    """
    cache = Path(cache_dir) if cache_dir is not None else None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    n = len(photos)
    out: list[PhotoExtract | None] = [None] * n
    report = ExtractReport(out)
    keys = [cache_key(p, config) if cache is not None else None for p in photos]
    todo = []
    for i, k in enumerate(keys):
        hit = load_extract(cache / f"{k}.npz") if k is not None and (cache / f"{k}.npz").is_file() else None
        if hit is not None:
            out[i] = hit
            report.from_cache += 1
        else:
            todo.append(i)
    done = report.from_cache
    if progress:
        progress(done, n)

    def finish(i: int, status: str, value) -> None:
        nonlocal done
        if status == "ok":
            out[i] = value
            if keys[i] is not None:
                save_extract(cache / f"{keys[i]}.npz", value)
        else:
            report.failures.append((photos[i].label, str(value)))
            log.error("%s", value)
        done += 1
        if progress:
            progress(done, n)

    if client is None:
        report.workers = 1
        for i in todo:
            finish(i, *_extract_or_error(photos[i], config))
    else:
        from distributed import as_completed

        report.workers = len(client.scheduler_info().get("workers", {})) or 1
        futures = client.map(_extract_or_error, [photos[i] for i in todo], config=config, pure=False)
        index = {f.key: i for f, i in zip(futures, todo, strict=True)}
        for fut in as_completed(futures):
            finish(index[fut.key], *fut.result())
            fut.release()
    report.failures.sort()
    return report


def _have_distributed() -> bool:
    """dask.distributed is the ``city`` extra: without it an automatic build runs in this process."""
    import importlib.util

    return importlib.util.find_spec("distributed") is not None


AUTO_CLUSTER_MIN_PHOTOS = 64
"""``workers=None`` (auto): a LocalCluster only from this many photos on; below it the cluster's
start (worker processes importing OpenCV, 3-5 s here) costs more than it saves."""


def build_parallel(
    photos: list[PhotoSpec],
    out: str | Path,
    config: BuildConfig | None = None,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    tiles: bool = False,
    tile_deg: float | None = None,
    resume_dir: str | Path | None = None,
    skip_failed: bool = False,
    progress: bool = True,
    sizes_from: str | Path | None = None,
    view: str = "ground",
):
    """``scenefix-db build``: extract the photos on a Dask cluster (``scheduler``, or a LocalCluster
    of ``workers`` processes; ``workers=0``: in this process; None: a LocalCluster of one worker
    per CPU from :data:`AUTO_CLUSTER_MIN_PHOTOS` photos on, else in this process), then write one
    database file, or a tiled folder (``tiles``). Returns ``(summary, report)``: the database
    summary (a :class:`~shared.scenedb.tiles.Catalogue` for tiles) and the :class:`ExtractReport`.

    Failed photos: the build is refused, naming every one, unless ``skip_failed`` (they are then
    left out and listed in the report). ``resume_dir`` (default ``OUT.parts``) keeps each extracted
    photo until the build succeeds, so a build run again resumes; it is removed after success."""
    import shutil

    from tqdm import tqdm

    from shared.scenedb.build import build_database
    from shared.scenedb.tiles import build_tiled

    config = config or BuildConfig()
    out = Path(out)
    if tiles and sizes_from is not None:
        raise ValueError("--sizes-from is for a single-file aerial database, not --tiles")
    cache = Path(resume_dir) if resume_dir is not None else out.with_name(out.name + ".parts")
    auto = workers is None and len(photos) >= AUTO_CLUSTER_MIN_PHOTOS and _have_distributed()
    use_cluster = scheduler is not None or auto or bool(workers)
    bar = tqdm(total=len(photos), desc="extracting", unit="photo", disable=not progress)

    def tick(done: int, total: int) -> None:
        bar.n = done
        bar.refresh()

    try:
        if use_cluster:
            with dask_client(scheduler, workers) as client:
                report = extract_photos(photos, config, client, cache, tick)
        else:
            report = extract_photos(photos, config, None, cache, tick)
    finally:
        bar.close()
    if report.failures and not skip_failed:
        listed = "; ".join(f"{label}: {why}" for label, why in report.failures[:20])
        more = f" (and {len(report.failures) - 20} more)" if len(report.failures) > 20 else ""
        n_ok = len(photos) - len(report.failures)
        raise ImageError(f"{len(report.failures)} photo(s) failed, nothing written (the {n_ok} extracted are kept "
                         f"in {cache} for a resumed build; --skip-failed leaves the failed ones out): {listed}{more}")
    keep = [i for i, e in enumerate(report.extracts) if e is not None]
    ok_photos, ok_extracts = [photos[i] for i in keep], [report.extracts[i] for i in keep]
    if not ok_photos:
        raise ImageError("no photo could be extracted: nothing written")
    if tiles:
        summary = build_tiled(ok_photos, ok_extracts, out, config, tile_deg, view=view)
    else:
        summary = build_database(ok_photos, out, config, progress=False, sizes_from=sizes_from, view=view,
                                 extracts=ok_extracts)
    shutil.rmtree(cache, ignore_errors=True)
    return summary, report
