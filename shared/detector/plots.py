"""The paper's detector plots as PNG (matplotlib, Agg): F1 vs confidence (its Fig. 8) and
precision-recall curves, per class and over all classes, at IoU 0.5."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shared.geometry.metrics import ImageDetections, f1_score, match_detections

CONF_GRID = np.linspace(0.0, 1.0, 1001)


def class_curves(images: list[ImageDetections], class_id: int | None, iou: float = 0.5) -> dict:
    """Precision, recall, F1 (Eq. 1-3) as functions of the confidence threshold for one class
    (``None``: every class pooled), and the precision-recall curve."""
    scores, tps, n_true = [], [], 0
    for im in images:
        pc, tc = np.asarray(im.pred_classes), np.asarray(im.true_classes)
        pboxes, tboxes = np.asarray(im.pred_boxes).reshape(-1, 4), np.asarray(im.true_boxes).reshape(-1, 4)
        classes = [class_id] if class_id is not None else sorted(set(pc.tolist()) | set(tc.tolist()))
        for c in classes:
            pm, tm = pc == c, tc == c
            ps = np.asarray(im.pred_scores)[pm]
            scores.append(ps)
            tps.append(match_detections(pboxes[pm], ps, tboxes[tm], iou))
            n_true += int(tm.sum())
    s = np.concatenate(scores) if scores else np.zeros(0)
    t = np.concatenate(tps) if tps else np.zeros(0, bool)
    order = np.argsort(-s, kind="stable")
    s, t = s[order], t[order]
    ctp, cfp = np.cumsum(t), np.cumsum(~t)
    prec_at = ctp / np.maximum(ctp + cfp, 1)
    rec_at = ctp / max(n_true, 1)
    n_above = np.searchsorted(-s, -CONF_GRID, side="right")  # detections with score >= c
    tp_c = np.where(n_above > 0, ctp[np.maximum(n_above - 1, 0)] if len(s) else 0, 0)
    fp_c = n_above - tp_c
    p = np.where(n_above > 0, tp_c / np.maximum(n_above, 1), 1.0)
    r = tp_c / max(n_true, 1)
    f1 = np.array([f1_score(a, b) for a, b in zip(p, r, strict=True)])
    envelope = np.maximum.accumulate(prec_at[::-1])[::-1] if len(s) else np.zeros(0)
    return {"conf": CONF_GRID, "precision": p, "recall": r, "f1": f1, "fp": fp_c, "pr_recall": rec_at,
            "pr_precision": envelope, "n_true": n_true}


def write_plots(images: list[ImageDetections], class_names, out_dir, title: str = "") -> list[Path]:
    """Write ``f1_confidence.png`` and ``pr_curve.png`` into ``out_dir``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    curves = {name: class_curves(images, i) for i, name in enumerate(class_names)}
    curves = {k: v for k, v in curves.items() if v["n_true"]}
    pooled = class_curves(images, None)
    paths = []

    fig, ax = plt.subplots(figsize=(7, 5), dpi=110)
    for name, c in curves.items():
        ax.plot(c["conf"], c["f1"], lw=1.2, label=f"{name} (max {c['f1'].max():.2f})")
    best = int(np.argmax(pooled["f1"]))
    ax.plot(pooled["conf"], pooled["f1"], lw=2.5, color="k",
            label=f"all classes {pooled['f1'][best]:.2f} at {pooled['conf'][best]:.3f}")
    ax.set(xlabel="confidence", ylabel="F1 (Eq. 3)", xlim=(0, 1), ylim=(0, 1.02),
           title=f"F1 vs confidence {title}".strip())
    ax.grid(alpha=0.3)
    ax.legend(loc="lower center", fontsize=8)
    paths.append(out_dir / "f1_confidence.png")
    fig.savefig(paths[-1], bbox_inches="tight")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 6), dpi=110)
    for name, c in curves.items():
        ap = _ap_from_curve(c["pr_recall"], c["pr_precision"])
        first = c["pr_precision"][:1] if len(c["pr_precision"]) else [1.0]
        ax.plot(np.r_[0, c["pr_recall"]], np.r_[first, c["pr_precision"]], lw=1.2, label=f"{name} AP50 {ap:.3f}")
    ax.set(xlabel="recall (Eq. 2)", ylabel="precision (Eq. 1)", xlim=(0, 1), ylim=(0, 1.02),
           title=f"Precision-recall at IoU 0.5 {title}".strip())
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    paths.append(out_dir / "pr_curve.png")
    fig.savefig(paths[-1], bbox_inches="tight")
    plt.close(fig)
    return paths


def _ap_from_curve(rec: np.ndarray, envelope: np.ndarray) -> float:
    if len(rec) == 0:
        return 0.0
    points = np.linspace(0.0, 1.0, 101)
    idx = np.searchsorted(rec, points, side="left")
    return float(np.where(idx < len(envelope), envelope[np.minimum(idx, len(envelope) - 1)], 0.0).mean())
