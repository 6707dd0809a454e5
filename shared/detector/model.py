"""The sign detector network (torch): a compact anchor-free CenterNet-style model.

Backbone of depthwise-separable residual stages (strides 2..32), a top-down neck back to stride
4, and two heads: per-class centre heatmaps and box regression (log size, centre offset). Output
(B, nc + 4, H/4, W/4), decoded outside the graph by :mod:`shared.detector.decode` (so ONNX and
torch share one decoder). Also the versioned checkpoint: save / load carry :class:`ModelMeta`.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from shared.detector.meta import CheckpointError, ModelMeta, Normalisation

ARCH_NAME = "scenefix-centernet-dw"
DEFAULT_WIDTHS = (16, 32, 64, 128, 256)
DEFAULT_DEPTHS = (1, 2, 3, 2)
NECK_CH = 64
HEAD_CH = 48
STRIDE = 4
PRIOR = 0.05  # initial heatmap probability


def conv_bn(cin, cout, k=1, s=1, groups=1, act=True) -> nn.Sequential:
    layers = [nn.Conv2d(cin, cout, k, s, k // 2, groups=groups, bias=False), nn.BatchNorm2d(cout)]
    if act:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class DWConv(nn.Sequential):
    """Depthwise 3x3 (stride s) + pointwise 1x1, each with BN + ReLU."""

    def __init__(self, cin, cout, s=1, act_last=True):
        super().__init__(conv_bn(cin, cin, 3, s, groups=cin), conv_bn(cin, cout, 1, act=act_last))


class DWBlock(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.body = DWConv(c, c, act_last=False)

    def forward(self, x):
        return F.relu(x + self.body(x))


class CenterNetDW(nn.Module):
    """``forward(x)`` -> (B, nc + 4, H/4, W/4): sigmoid heatmaps, log(w/4), log(h/4), dx, dy.
    ``forward(x, activate=False)`` keeps the heatmap logits (training)."""

    def __init__(self, num_classes: int, widths=DEFAULT_WIDTHS, depths=DEFAULT_DEPTHS, neck_ch=NECK_CH,
                 head_ch=HEAD_CH):
        super().__init__()
        w = list(widths)
        self.num_classes = num_classes
        self.stem = conv_bn(3, w[0], 3, 2)  # /2
        self.stages = nn.ModuleList()
        for i, d in enumerate(depths):  # /4, /8, /16, /32
            self.stages.append(nn.Sequential(DWConv(w[i], w[i + 1], s=2), *[DWBlock(w[i + 1]) for _ in range(d)]))
        self.lat = nn.ModuleList([conv_bn(w[i + 1], neck_ch if i else head_ch) for i in range(len(depths))])
        self.top = nn.ModuleList([DWConv(neck_ch, neck_ch) for _ in range(len(depths) - 2)])
        self.reduce = conv_bn(neck_ch, head_ch)
        self.fuse = DWConv(head_ch, head_ch)
        self.heat = nn.Sequential(DWConv(head_ch, head_ch), nn.Conv2d(head_ch, num_classes, 1))
        self.reg = nn.Sequential(DWConv(head_ch, head_ch), nn.Conv2d(head_ch, 4, 1))
        nn.init.constant_(self.heat[-1].bias, -math.log((1 - PRIOR) / PRIOR))
        nn.init.normal_(self.reg[-1].weight, std=0.01)
        nn.init.constant_(self.reg[-1].bias, 0.0)
        with torch.no_grad():
            self.reg[-1].bias[2:] = 0.5  # centre offset starts mid-cell
            self.reg[-1].bias[:2] = math.log(8.0)  # boxes start ~32 px

    def forward(self, x, activate: bool = True):
        feats = []
        y = self.stem(x)
        for st in self.stages:
            y = st(y)
            feats.append(y)
        p = self.lat[-1](feats[-1])
        for i in range(len(feats) - 2, 0, -1):  # /16, /8
            p = self.top[i - 1](F.interpolate(p, scale_factor=2.0, mode="nearest") + self.lat[i](feats[i]))
        p = self.fuse(F.interpolate(self.reduce(p), scale_factor=2.0, mode="nearest") + self.lat[0](feats[0]))
        heat = self.heat(p)
        if activate:
            heat = torch.sigmoid(heat)
        return torch.cat([heat, self.reg(p)], dim=1)


def default_meta(class_names, input_size, **arch_kw) -> ModelMeta:
    arch = {"name": ARCH_NAME, "stride": STRIDE, "widths": list(arch_kw.get("widths", DEFAULT_WIDTHS)),
            "depths": list(arch_kw.get("depths", DEFAULT_DEPTHS)), "neck_ch": arch_kw.get("neck_ch", NECK_CH),
            "head_ch": arch_kw.get("head_ch", HEAD_CH)}
    return ModelMeta(tuple(class_names), tuple(input_size), Normalisation(), arch)


def build_model(meta: ModelMeta) -> CenterNetDW:
    a = meta.arch
    if a.get("name") != ARCH_NAME:
        raise CheckpointError(f"unknown architecture {a.get('name')!r} (this scenefix builds {ARCH_NAME})")
    return CenterNetDW(meta.num_classes, tuple(a["widths"]), tuple(a["depths"]), int(a["neck_ch"]), int(a["head_ch"]))


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def save_checkpoint(path, model: nn.Module, meta: ModelMeta, extra: dict | None = None) -> None:
    """Atomic write of {meta..., state_dict, extra}; readable with ``torch.load(weights_only=True)``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ckpt = meta.to_dict()
    ckpt["state_dict"] = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    ckpt["extra"] = extra or {}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(ckpt, tmp)
    tmp.replace(path)


def read_checkpoint(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: model file not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle of foreign classes (an Ultralytics .pt), truncated file, ...
        raise CheckpointError(f"{path}: not a scenefix-detector checkpoint ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else ''})") from exc
    ModelMeta.from_dict(ckpt, str(path))  # refuses other formats / versions
    return ckpt


def load_checkpoint(path) -> tuple[CenterNetDW, ModelMeta, dict]:
    """-> (model in eval mode, meta, extra); :class:`CheckpointError` for a foreign or other-version file."""
    ckpt = read_checkpoint(path)
    meta = ModelMeta.from_dict(ckpt, str(path))
    model = build_model(meta)
    try:
        model.load_state_dict(ckpt["state_dict"])
    except (KeyError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: weights do not fit the {meta.arch.get('name')} architecture: "
                              f"{str(exc).splitlines()[0]}") from exc
    model.eval()
    return model, meta, ckpt.get("extra", {})
