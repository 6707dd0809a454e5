"""What a detector model carries besides its weights: class names, input size, normalisation, the
architecture, a format version, and how its output is read by default: per-class confidence
thresholds (chosen where F1 peaks on validation data) and per-class minimum box sizes (the label
rule of its training data). Stored in ``.pt`` checkpoints and in ONNX metadata (key
``scenefix``), so every backend preprocesses and decodes the same way. Pure python, no torch."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

FORMAT_NAME = "scenefix-detector"
FORMAT_VERSION = 1
ONNX_METADATA_KEY = "scenefix"
DEFAULT_CONF = 0.25  # confidence threshold of a model without calibrated thresholds


class CheckpointError(ValueError):
    """A model file that is not a scenefix detector, or one of another format version."""


@dataclass(frozen=True)
class Normalisation:
    """Network input = (pixel / 255 - mean) / std, channels in ``channel_order`` (from BGR frames)."""

    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    channel_order: str = "RGB"
    pad_value: int = 114

    @classmethod
    def from_dict(cls, d: dict) -> Normalisation:
        return cls(tuple(float(v) for v in d["mean"]), tuple(float(v) for v in d["std"]),
                   str(d.get("channel_order", "RGB")), int(d.get("pad_value", 114)))


@dataclass(frozen=True)
class ModelMeta:
    """Everything needed to run a model, apart from its weights."""

    class_names: tuple[str, ...]
    input_size: tuple[int, int]  # (width_px, height_px) of the network input
    normalisation: Normalisation = field(default_factory=Normalisation)
    arch: dict = field(default_factory=dict)  # name, stride and constructor arguments
    format_version: int = FORMAT_VERSION
    # class name -> default confidence threshold (argmax of F1 vs confidence on validation data);
    # classes not listed use DEFAULT_CONF
    conf_thresholds: dict = field(default_factory=dict)
    # class name -> minimum shorter box side, px per 640 px of source-frame width (the training
    # labels' rule: smaller boxes are not objects of that class); classes not listed: no minimum
    min_side_per_640_px: dict = field(default_factory=dict)

    @property
    def stride(self) -> int:
        return int(self.arch.get("stride", 4))

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    def conf_for(self, name: str) -> float:
        return float(self.conf_thresholds.get(name, DEFAULT_CONF))

    def min_side_px(self, name: str, src_width_px: int) -> float:
        """The smallest shorter box side of class ``name`` in a frame ``src_width_px`` wide."""
        return float(self.min_side_per_640_px.get(name, 0.0)) * src_width_px / 640.0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["format"] = FORMAT_NAME
        d["class_names"] = list(self.class_names)
        d["input_size"] = list(self.input_size)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict, source: str = "model") -> ModelMeta:
        """Validate and build; raises :class:`CheckpointError` naming ``source``."""
        if not isinstance(d, dict) or d.get("format") != FORMAT_NAME:
            raise CheckpointError(f"{source}: not a {FORMAT_NAME} model (no '{FORMAT_NAME}' format tag; "
                                  "a YOLOv8/YOLO11 model must be given as an ONNX export)")
        version = d.get("format_version")
        if version != FORMAT_VERSION:
            raise CheckpointError(f"{source}: checkpoint format version {version!r}, this scenefix reads version "
                                  f"{FORMAT_VERSION}; retrain it with this version (scenefix-detector train)")
        try:
            names = tuple(str(n) for n in d["class_names"])
            w, h = (int(v) for v in d["input_size"])
            norm = Normalisation.from_dict(d["normalisation"])
            arch = dict(d["arch"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{source}: malformed model metadata: {exc!r}") from exc
        if not names or w <= 0 or h <= 0:
            raise CheckpointError(f"{source}: malformed model metadata: class_names={names}, input_size={w}x{h}")
        per_class = []
        for key in ("conf_thresholds", "min_side_per_640_px"):  # optional (absent in older version-1 files)
            v = d.get(key) or {}
            try:
                v = {str(k): float(x) for k, x in dict(v).items()}
            except (TypeError, ValueError) as exc:
                raise CheckpointError(f"{source}: malformed model metadata {key}: {v!r}") from exc
            unknown = sorted(set(v) - set(names))
            if unknown or any(not x >= 0.0 for x in v.values()):
                raise CheckpointError(f"{source}: malformed model metadata {key}: {v!r} (classes {list(names)})")
            per_class.append(v)
        return cls(names, (w, h), norm, arch, version, *per_class)

    @classmethod
    def from_json(cls, text: str, source: str = "model") -> ModelMeta:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CheckpointError(f"{source}: unreadable model metadata: {exc}") from exc
        return cls.from_dict(d, source)
