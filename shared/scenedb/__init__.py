"""Scene database and fast scene recognition (Wang et al. 2025, section 2.2, Eq. 4-5).

Stages, one module each: :mod:`~shared.scenedb.images` (any image -> 8-bit gray),
:mod:`~shared.scenedb.features` (RootSIFT), :mod:`~shared.scenedb.retrieval` (VLAD),
:mod:`~shared.scenedb.matching` (ratio test + MAGSAC homography), :mod:`~shared.scenedb.scoring`
(Eq. 4), :mod:`~shared.scenedb.store` (SQLite), :mod:`~shared.scenedb.build` (manifest -> DB),
:mod:`~shared.scenedb.recognise` (frame -> fix), :mod:`~shared.scenedb.tiles` (a city as tiles),
:mod:`~shared.scenedb.cli` (``scenefix-db``).

May import: :mod:`shared` (geodesy, scene geometry) and OpenCV, SciPy, SQLite, numpy; dask and
FAISS only where a city-scale build or index asks for them. Never ``ground``, ``companion`` or
``sitl``; the synthetic scenes the tests build databases from are :mod:`sitl.synthetic_scenes`.
"""

import importlib

# Imported on first use (PEP 562): ``from shared.scenedb.errors import ...`` or ``--help`` must not
# pull in OpenCV, SciPy and SQLite.
_EXPORTS = {
    "BuildConfig": "build", "FeatureSpec": "build", "PhotoSpec": "build", "build_database": "build",
    "build_from_manifest": "build", "ImageError": "errors", "ManifestError": "errors",
    "SceneDatabaseError": "errors", "SceneDBError": "errors", "Recogniser": "recognise",
    "RecogniserConfig": "recognise", "RecognitionResult": "recognise", "ScoringConfig": "scoring",
    "SCHEMA_VERSION": "store", "SceneDatabase": "store",
}


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'shared.scenedb' has no attribute {name!r}")
    return getattr(importlib.import_module(f"shared.scenedb.{module}"), name)


__all__ = [
    "SCHEMA_VERSION",
    "BuildConfig",
    "FeatureSpec",
    "ImageError",
    "ManifestError",
    "PhotoSpec",
    "RecognitionResult",
    "Recogniser",
    "RecogniserConfig",
    "SceneDBError",
    "SceneDatabase",
    "SceneDatabaseError",
    "ScoringConfig",
    "build_database",
    "build_from_manifest",
]
