"""Exceptions of the scene database package (one base class, so callers can catch it all)."""

from __future__ import annotations


class SceneDBError(Exception):
    """Base class of every error raised by :mod:`shared.scenedb`."""


class SceneDatabaseError(SceneDBError):
    """The SQLite scene database is missing, corrupted, truncated, empty of tables, or from a
    newer schema than this code understands."""


class ImageError(SceneDBError):
    """An image cannot be used: unreadable, empty, unsupported depth or channel count."""


class ManifestError(SceneDBError):
    """A build manifest is malformed; the message names the file, the row and the field."""
