"""Training of the sign detector (torch, CPU): augmentation, CenterNet losses, validation mAP
each epoch, the best checkpoint kept (``--out``), the last state beside it (``<out>.last.pt``)
for ``--resume``; deterministic for a given seed, data and thread count.

Losses: penalty-reduced focal loss on the heatmaps (CenterNet), L1 on log box size and centre
offset at object centres, each normalised by the number of objects.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from shared.detector.data import (
    AugmentConfig,
    DatasetError,
    Sample,
    build_targets,
    check_images,
    load_data_yaml,
    load_split,
    photometric,
    random_affine,
    read_image,
)
from shared.detector.decode import letterbox, to_tensor
from shared.detector.evaluation import evaluate_samples, fitness
from shared.detector.meta import CheckpointError, ModelMeta
from shared.detector.model import build_model, count_parameters, default_meta, read_checkpoint, save_checkpoint
from shared.detector.torch_backend import TorchDetector

log = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    data: str
    out: str
    epochs: int = 30
    imgsz: tuple[int, int] = (640, 480)  # (width, height) of the network input
    crop: tuple[int, int] | None = None  # train on random crops of this size of the letterboxed frame
    batch: int = 8
    lr: float = 3e-3
    weight_decay: float = 1e-4
    warmup_epochs: float = 1.0
    seed: int = 0
    augment: bool = True
    val_max_images: int | None = None
    repeat_threshold: float = 0.3  # repeat-factor sampling of images with rare classes (LVIS); 0: off
    stop_after_epoch: int | None = None  # end this run after that epoch (0-based), as if interrupted
    progress: bool = True
    widths: tuple[int, ...] | None = None
    # class -> minimum shorter box side, px per 640 px of frame width: the labels' rule, stored in the
    # model so that its detections follow it too (see ModelMeta.min_side_per_640_px)
    min_side: dict = field(default_factory=dict)
    calibrate: bool = True  # choose per-class confidence thresholds on the whole val split at the end
    # apply ``min_side`` to the boxes after augmentation and cropping too: a sign that scaling or a crop
    # border made smaller than the labels' rule is no longer a positive (the rule's frames do not label
    # it either); off in the recipes before 2026-12-13
    min_side_after_augment: bool = False
    init: str | None = None  # start from this checkpoint's weights (same classes and architecture); fresh optimiser
    aug: AugmentConfig = field(default_factory=AugmentConfig)


def last_path(out: Path) -> Path:
    return out.with_name(out.stem + ".last.pt")


def focal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    pos_loss = torch.log(p) * (1 - p) ** 2 * pos
    neg_loss = torch.log(1 - p) * p ** 2 * (1 - target) ** 4 * (1 - pos)
    n = pos.sum().clamp(min=1.0)
    return -(pos_loss.sum() + neg_loss.sum()) / n


def detection_loss(out: torch.Tensor, heat: torch.Tensor, reg: torch.Tensor, mask: torch.Tensor, nc: int):
    hm = focal_loss(out[:, :nc], heat)
    m = mask.unsqueeze(1)
    n = mask.sum().clamp(min=1.0)
    size = (torch.abs(out[:, nc:nc + 2] - reg[:, :2]) * m).sum() / n
    off = (torch.abs(out[:, nc + 2:nc + 4] - reg[:, 2:]) * m).sum() / n
    return hm + size + off, {"hm": float(hm.detach()), "size": float(size.detach()), "off": float(off.detach())}


def _crop(img, boxes, classes, crop_wh, rng, min_visible):
    h, w = img.shape[:2]
    cw, ch = crop_wh
    if (cw, ch) == (w, h):
        return img, boxes, classes
    if len(boxes) and rng.random() < 0.8:  # centre the crop near an object most of the time
        b = boxes[int(rng.integers(0, len(boxes)))]
        cx, cy = rng.uniform(b[0], b[2]), rng.uniform(b[1], b[3])
        x0 = int(np.clip(cx - rng.uniform(0.2, 0.8) * cw, 0, w - cw))
        y0 = int(np.clip(cy - rng.uniform(0.2, 0.8) * ch, 0, h - ch))
    else:
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    out = img[y0:y0 + ch, x0:x0 + cw]
    if len(boxes):
        nb = boxes - np.array([x0, y0, x0, y0], float)
        area0 = (nb[:, 2] - nb[:, 0]) * (nb[:, 3] - nb[:, 1])
        nb[:, [0, 2]] = nb[:, [0, 2]].clip(0, cw)
        nb[:, [1, 3]] = nb[:, [1, 3]].clip(0, ch)
        area1 = (nb[:, 2] - nb[:, 0]) * (nb[:, 3] - nb[:, 1])
        keep = (area1 >= min_visible * area0) & (nb[:, 2] - nb[:, 0] >= 2) & (nb[:, 3] - nb[:, 1] >= 2)
        boxes, classes = nb[keep], classes[keep]
    return out, boxes, classes


def _apply_min_side(boxes, classes, meta: ModelMeta):
    """Drop the boxes (network-input px) whose shorter side is under their class's minimum
    (``ModelMeta.min_side_per_640_px``, here per 640 px of network input width: the size at which the
    network sees them)."""
    mins = np.array([meta.min_side_px(n, meta.input_size[0]) for n in meta.class_names])
    side = np.minimum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
    keep = side >= mins[classes]
    return boxes[keep], classes[keep]


def make_example(sample: Sample, meta: ModelMeta, cfg: TrainConfig, rng: np.random.Generator | None):
    """One training example: letterbox, augment (when ``rng``), crop, targets."""
    img = read_image(sample.image_path)
    h0, w0 = img.shape[:2]
    img, lb = letterbox(img, meta.input_size, meta.normalisation.pad_value)
    boxes = lb.to_input(sample.boxes_norm * np.array([w0, h0, w0, h0], float))
    classes = np.asarray(sample.classes, dtype=int)
    if rng is not None:
        img, boxes, classes = random_affine(img, boxes, classes, rng, cfg.aug, meta.normalisation.pad_value)
        if cfg.crop:
            img, boxes, classes = _crop(img, boxes, classes, cfg.crop, rng, cfg.aug.min_visible)
        img = photometric(img, rng, cfg.aug, boxes)
        if cfg.min_side_after_augment and meta.min_side_per_640_px and len(boxes):
            boxes, classes = _apply_min_side(boxes, classes, meta)
    hh, ww = img.shape[:2]
    heat, reg, mask = build_targets(boxes, classes, meta.num_classes, (hh // meta.stride, ww // meta.stride),
                                    meta.stride)
    return to_tensor(img, meta.normalisation)[0], heat, reg, mask


def repeat_factors(samples: list[Sample], num_classes: int, threshold: float) -> np.ndarray:
    """LVIS repeat-factor sampling: r_c = max(1, sqrt(t / f_c)) with f_c the fraction of images
    that contain class c; an image repeats max r_c over its classes (1 for backgrounds)."""
    r = np.ones(len(samples))
    if threshold <= 0:
        return r
    has = np.zeros((len(samples), num_classes), bool)
    for i, s in enumerate(samples):
        has[i, np.asarray(s.classes, dtype=int)] = True
    f = has.mean(axis=0)
    rc = np.where(f > 0, np.maximum(1.0, np.sqrt(threshold / np.maximum(f, 1e-12))), 1.0)
    for i in range(len(samples)):
        if has[i].any():
            r[i] = rc[has[i]].max()
    return r


def epoch_order(rng: np.random.Generator, factors: np.ndarray) -> np.ndarray:
    """Image indices of one epoch: each image floor(r) times plus once more with p = frac(r), shuffled."""
    reps = np.floor(factors).astype(int) + (rng.random(len(factors)) < factors - np.floor(factors))
    return rng.permutation(np.repeat(np.arange(len(factors)), reps))


def calibrate_checkpoint(path, samples: list[Sample], out=None, min_side: dict | None = None,
                         tile: bool = False, classes=None) -> dict:
    """Choose each class's confidence threshold where its F1 peaks on ``samples`` (validation
    data, never the test set) and store the thresholds in the checkpoint's metadata (``out``,
    default in place), so that ``detect()`` uses them by default; ``min_side`` first replaces the
    model's minimum box sides (``ModelMeta.min_side_per_640_px``); ``tile``: frames larger than the
    input are run as :class:`shared.detector.tiling.TiledDetector` does (as ``eval --tile`` will).
    ``classes``: only these classes' thresholds are chosen, the others kept (e.g. ground_vehicle on
    UAV frames without tiles after the sign classes on tiled road scenes). Returns ``{class: (conf, f1)}``."""
    from shared.detector.evaluation import best_f1_thresholds, predict_samples
    from shared.detector.model import load_checkpoint

    model, meta, extra = load_checkpoint(path)
    if min_side is not None:
        unknown = sorted(set(min_side) - set(meta.class_names))
        if unknown:
            raise CheckpointError(f"{path}: min_side names {unknown}, which are not its classes {meta.class_names}")
        meta = dataclasses.replace(meta, min_side_per_640_px={k: float(v) for k, v in min_side.items()})
    det = TorchDetector(model, meta)
    if tile:
        from shared.detector.tiling import TiledDetector

        det = TiledDetector(det)
    images = predict_samples(det, samples)
    cal = best_f1_thresholds(images, meta.class_names)
    if classes:
        unknown = sorted(set(classes) - set(meta.class_names))
        if unknown:
            raise CheckpointError(f"{path}: --classes names {unknown}, which are not its classes {meta.class_names}")
        cal = {k: v for k, v in cal.items() if k in classes}
        kept = {**meta.conf_thresholds, **{k: c for k, (c, _f) in cal.items()}}
        meta = dataclasses.replace(meta, conf_thresholds=kept)
    else:
        meta = dataclasses.replace(meta, conf_thresholds={k: c for k, (c, _f) in cal.items()})
    extra = dict(extra)
    peaks = {k: [c, round(f, 4)] for k, (c, f) in cal.items()}
    if classes and isinstance(extra.get("calibration"), dict):  # the other classes' record stays
        extra["calibration"] = {**extra["calibration"], "f1_peak": {**extra["calibration"].get("f1_peak", {}), **peaks},
                                f"images_{'_'.join(sorted(classes))}": len(samples)}
    else:
        extra["calibration"] = {"images": len(samples), "tiled": bool(tile), "f1_peak": peaks}
    save_checkpoint(out or path, model, meta, extra)
    return cal


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    try:
        torch.use_deterministic_algorithms(True, warn_only=True)
    except Exception:  # pragma: no cover - older torch
        pass


@dataclass
class TrainResult:
    out: Path
    best_epoch: int
    best_metrics: dict
    history: list
    wall_s: float
    params: int


def _check_size(size, what):
    w, h = size
    if w % 32 or h % 32 or w <= 0 or h <= 0:
        raise ValueError(f"{what} {w},{h}: width and height must be positive multiples of 32")


def train(cfg: TrainConfig, resume: bool = False) -> TrainResult:
    """Train as configured (see :func:`_train`). Denormals are flushed to zero only while training
    (they slow CPU convolutions many-fold late in training): the flag is process-wide floating
    point state, so it is restored on the way out, whatever happens."""
    torch.set_flush_denormal(True)
    try:
        return _train(cfg, resume)
    finally:
        torch.set_flush_denormal(False)


def _train(cfg: TrainConfig, resume: bool = False) -> TrainResult:
    t0 = time.perf_counter()
    out = Path(cfg.out)
    _check_size(cfg.imgsz, "--imgsz")
    if cfg.crop:
        _check_size(cfg.crop, "--crop")
        if cfg.crop[0] > cfg.imgsz[0] or cfg.crop[1] > cfg.imgsz[1]:
            raise ValueError(f"--crop {cfg.crop} is larger than --imgsz {cfg.imgsz}")
    spec = load_data_yaml(cfg.data)
    if "val" not in spec.splits:
        raise DatasetError(f"{spec.yaml_path}: no 'val' split: training needs one to select the best checkpoint")
    train_s, val_s = load_split(spec, "train"), load_split(spec, "val")
    check_images(train_s)
    check_images(val_s)
    if cfg.val_max_images and len(val_s) > cfg.val_max_images:
        idx = np.random.default_rng(cfg.seed).choice(len(val_s), cfg.val_max_images, replace=False)
        val_s = [val_s[i] for i in sorted(idx)]
    n_obj = sum(len(s.classes) for s in train_s)
    log.info("train: %d images, %d objects; val: %d images; classes %s", len(train_s), n_obj, len(val_s),
             spec.names)
    if n_obj == 0:
        raise DatasetError(f"{spec.yaml_path}: the train split has no labelled objects")

    _seed_everything(cfg.seed)
    arch_kw = {"widths": cfg.widths} if cfg.widths else {}
    unknown = sorted(set(cfg.min_side) - set(spec.names))
    if unknown:
        raise DatasetError(f"--min-side names {unknown}, which are not classes of {spec.yaml_path} ({spec.names})")
    meta = dataclasses.replace(default_meta(spec.names, cfg.imgsz, **arch_kw),
                               min_side_per_640_px={k: float(v) for k, v in cfg.min_side.items()})
    model = build_model(meta).to(memory_format=torch.channels_last)
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (no_decay if p.ndim <= 1 or name.endswith(".bias") else decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)
    factors = repeat_factors(train_s, meta.num_classes, cfg.repeat_threshold)
    if factors.max() > 1:
        log.info("repeat-factor sampling: %.0f image draws per epoch for %d images (max repeat %.2f)",
                 factors.sum(), len(train_s), factors.max())
    steps_per_epoch = math.ceil(factors.sum() / cfg.batch)
    total = steps_per_epoch * cfg.epochs
    warm = max(1, int(cfg.warmup_epochs * steps_per_epoch))

    def lr_at(step: int) -> float:
        if step < warm:
            return cfg.lr * (0.1 + 0.9 * step / warm)
        return cfg.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * (step - warm) / max(1, total - warm))))

    start_epoch, best_fit, best_epoch, best_metrics, history, prior_wall = 0, -1.0, -1, {}, [], 0.0
    lp = last_path(out)
    if cfg.init and not resume:
        src = read_checkpoint(cfg.init)
        old = ModelMeta.from_dict(src, str(cfg.init))
        if old.class_names != meta.class_names or old.arch != meta.arch:
            raise CheckpointError(f"{cfg.init}: --init model has classes {old.class_names}, arch {old.arch}; this run "
                                  f"has {meta.class_names}, {meta.arch}")
        model.load_state_dict(src["state_dict"])
        log.info("initialised from %s (trained %s epochs)", cfg.init, len(src.get("extra", {}).get("history", [])))
    if resume:
        if not lp.is_file():
            raise CheckpointError(f"{lp}: nothing to resume (no last-state file beside {out})")
        state = read_checkpoint(lp)
        old = ModelMeta.from_dict(state, str(lp))
        if old.class_names != meta.class_names or old.input_size != meta.input_size or old.arch != meta.arch \
                or old.min_side_per_640_px != meta.min_side_per_640_px:
            raise CheckpointError(f"{lp}: trained with classes {old.class_names}, input {old.input_size}, "
                                  f"arch {old.arch}; this run has {meta.class_names}, {meta.input_size}, {meta.arch}")
        model.load_state_dict(state["state_dict"])
        ex = state["extra"]
        opt.load_state_dict(ex["optimizer"])
        start_epoch, best_fit, best_epoch = ex["epoch"] + 1, ex["best_fitness"], ex["best_epoch"]
        best_metrics, history = ex.get("best_metrics", {}), ex.get("history", [])
        prior_wall = float(ex.get("wall_s", 0.0))
        log.info("resuming %s after epoch %d (best fitness %.4f at epoch %d)", lp, ex["epoch"], best_fit, best_epoch)

    log.info("model %s: %d parameters, input %dx%d%s", meta.arch["name"], count_parameters(model), *meta.input_size,
             f", training crops {cfg.crop[0]}x{cfg.crop[1]}" if cfg.crop else "")
    detector = TorchDetector(model, meta)
    cfg_dict = asdict(cfg)  # with the augmentation settings (--min-visible among them)
    for epoch in range(start_epoch, cfg.epochs):
        rng = np.random.default_rng([cfg.seed, epoch])
        order = epoch_order(rng, factors)
        model.train()
        running, n_seen = 0.0, 0
        bar = range(steps_per_epoch)
        if cfg.progress:
            from tqdm import tqdm

            bar = tqdm(bar, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch", dynamic_ncols=True)
        te = time.perf_counter()
        for k in bar:
            idx = order[k * cfg.batch:(k + 1) * cfg.batch]
            if len(idx) == 0:  # stochastic rounding made this epoch a little shorter
                break
            ex = [make_example(train_s[i], meta, cfg, rng if cfg.augment else None) for i in idx]
            x = torch.from_numpy(np.stack([e[0] for e in ex])).contiguous(memory_format=torch.channels_last)
            heat, reg, mask = (torch.from_numpy(np.stack([e[j] for e in ex])) for j in (1, 2, 3))
            for g in opt.param_groups:
                g["lr"] = lr_at(epoch * steps_per_epoch + k)
            out_t = model(x, activate=False)
            loss, parts = detection_loss(out_t, heat, reg, mask, meta.num_classes)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            running += float(loss.detach()) * len(idx)
            n_seen += len(idx)
            if cfg.progress:
                bar.set_postfix(loss=f"{running / n_seen:.3f}", hm=f"{parts['hm']:.3f}", size=f"{parts['size']:.3f}")
        train_s_epoch = time.perf_counter() - te
        report, _ = evaluate_samples(detector, val_s, meta.class_names)
        fit = fitness(report)
        rec = {"epoch": epoch, "loss": running / max(n_seen, 1), "map50": report.map50, "map50_95": report.map50_95,
               "f1": report.f1, "fitness": fit, "train_s": round(train_s_epoch, 1)}
        history.append(rec)
        log.info("epoch %d/%d loss %.4f val mAP50 %.4f mAP50-95 %.4f F1 %.4f (%.0f s)", epoch + 1, cfg.epochs,
                 rec["loss"], report.map50, report.map50_95, report.f1, train_s_epoch)
        wall_s = prior_wall + time.perf_counter() - t0
        if fit > best_fit:
            best_fit, best_epoch, best_metrics = fit, epoch, report.to_dict()
            save_checkpoint(out, model, meta, {"epoch": epoch, "val": best_metrics, "config": cfg_dict,
                                               "history": history, "wall_s": wall_s})
        save_checkpoint(lp, model, meta, {"epoch": epoch, "optimizer": opt.state_dict(), "best_fitness": best_fit,
                                          "best_epoch": best_epoch, "best_metrics": best_metrics,
                                          "history": history, "config": cfg_dict, "wall_s": wall_s})
        if cfg.stop_after_epoch is not None and epoch >= cfg.stop_after_epoch:
            break
    if best_epoch < 0:
        raise CheckpointError(f"{out}: nothing trained (resumed after the last epoch, {cfg.epochs})")
    if cfg.calibrate:
        full_val = load_split(spec, "val")
        cal = calibrate_checkpoint(out, full_val)
        log.info("confidence thresholds (F1 peak on %d val images): %s", len(full_val),
                 ", ".join(f"{k} {c:.3f} (F1 {f:.3f})" for k, (c, f) in cal.items()))
    wall = prior_wall + time.perf_counter() - t0
    log.info("best epoch %d: %s", best_epoch + 1, json.dumps({k: round(v, 4) for k, v in best_metrics.items()
                                                               if isinstance(v, float)}))
    return TrainResult(out, best_epoch, best_metrics, history, wall, count_parameters(model))
