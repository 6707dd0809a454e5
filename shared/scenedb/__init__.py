"""Scene database and fast scene recognition (Wang et al. 2025, section 2.2, Eq. 4-5).

Stages, one module each: :mod:`~shared.scenedb.images` (any image -> 8-bit gray),
:mod:`~shared.scenedb.features` (RootSIFT), :mod:`~shared.scenedb.retrieval` (VLAD),
:mod:`~shared.scenedb.matching` (ratio test + MAGSAC homography), :mod:`~shared.scenedb.scoring`
(Eq. 4), :mod:`~shared.scenedb.store` (SQLite), :mod:`~shared.scenedb.build` (manifest -> DB),
:mod:`~shared.scenedb.recognise` (frame -> fix), :mod:`~shared.scenedb.cli` (``scenefix-db``).
"""

from shared.scenedb.build import BuildConfig, FeatureSpec, PhotoSpec, build_database, build_from_manifest
from shared.scenedb.errors import ImageError, ManifestError, SceneDatabaseError, SceneDBError
from shared.scenedb.recognise import Recogniser, RecogniserConfig, RecognitionResult
from shared.scenedb.scoring import ScoringConfig
from shared.scenedb.store import SCHEMA_VERSION, SceneDatabase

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
