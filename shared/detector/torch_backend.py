"""The torch eager backend: a ``.pt`` checkpoint (or a live model during training) behind the
same ``detect`` interface as the onnxruntime backends, with the same numpy decoder."""

from __future__ import annotations

import numpy as np
import torch

from shared.detector.base import DetectorBase
from shared.detector.decode import centernet_candidates
from shared.detector.meta import ModelMeta
from shared.detector.model import load_checkpoint


class TorchDetector(DetectorBase):
    backend = "torch"

    def __init__(self, model: torch.nn.Module, meta: ModelMeta, channels_last: bool = True):
        self.model, self.meta = model, meta
        self.class_names, self.input_size, self.normalisation = meta.class_names, meta.input_size, meta.normalisation
        self.channels_last = channels_last

    @classmethod
    def from_checkpoint(cls, path, threads: int | None = None) -> TorchDetector:
        if threads:
            torch.set_num_threads(int(threads))
        model, meta, _ = load_checkpoint(path)
        return cls(model.to(memory_format=torch.channels_last), meta)

    def infer(self, x: np.ndarray) -> np.ndarray:
        was_training = self.model.training
        self.model.eval()
        t = torch.from_numpy(x)
        if self.channels_last:
            t = t.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            out = self.model(t).float().contiguous().numpy()
        if was_training:
            self.model.train()
        return out

    def candidates(self, raw, conf):
        return centernet_candidates(raw, self.meta.num_classes, self.meta.stride, conf)
