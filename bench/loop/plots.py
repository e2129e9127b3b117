"""Run plots: BEV pictures of detections against ground truth, precision-recall curves.

All figures are written atomically (matplotlib's Agg backend into a temporary file, then renamed).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import torch

from bench.geometry.boxes import bev_corners
from bench.io_atomic import atomic_path


def _pyplot():
    matplotlib.use("Agg", force=False)

    return plt


def _draw_boxes(ax: Any, boxes: torch.Tensor, color: str, label: str, lw: float = 1.2) -> None:
    if boxes.numel() == 0:
        return
    corners = bev_corners(boxes.float()).numpy()                   # (K, 4, 2)
    closed = np.concatenate([corners, corners[:, :1]], axis=1)     # close each polygon
    heading = np.stack([boxes[:, :2].numpy(), (corners[:, 0] + corners[:, 3]) / 2], axis=1)  # centre -> front
    for i, poly in enumerate(closed):
        ax.plot(poly[:, 0], poly[:, 1], color=color, lw=lw, label=label if i == 0 else None)
        ax.plot(heading[i, :, 0], heading[i, :, 1], color=color, lw=lw * 0.8)


def bev_picture(path: Path, points: torch.Tensor, gt_boxes: torch.Tensor, det_boxes: torch.Tensor,
                det_scores: torch.Tensor, point_cloud_range: Sequence[float], title: str = "") -> Path:
    """A top-down picture: points (N, 4+) grey, ground truth green, detections red with scores.

    Boxes are LiDAR boxes (K, 7); x is drawn to the right, y up (the LiDAR frame seen from above).
    """
    plt = _pyplot()
    x0, y0, _, x1, y1, _ = point_cloud_range
    fig, ax = plt.subplots(figsize=(8, 8 * (y1 - y0) / max(1e-6, x1 - x0)), dpi=110)
    p = points[:, :2].numpy()
    ax.scatter(p[:, 0], p[:, 1], s=0.2, c="0.55", linewidths=0)
    _draw_boxes(ax, gt_boxes, "tab:green", "ground truth", lw=1.6)
    _draw_boxes(ax, det_boxes, "tab:red", "detection")
    for b, s in zip(det_boxes.tolist(), det_scores.tolist()):
        ax.text(b[0], b[1], f"{s:.2f}", color="tab:red", fontsize=6)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip("."))
    plt.close(fig)
    return path


def pr_curves(path: Path, curves: Mapping[str, Mapping[str, Mapping[str, Any]]], metric: str = "3d",
              title: str = "") -> Path | None:
    """Precision-recall curves, one panel per class, one line per difficulty.

    Args:
        curves: {class: {metric: {difficulty: {"recall": [...], "precision": [...]}}}} (0..1
            fractions); classes or metrics without a curve are skipped.
    Returns the path, or None when there was nothing to draw.
    """
    classes = [c for c, per in curves.items() if metric in per and per[metric]]
    if not classes:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(classes), figsize=(4 * len(classes), 3.6), dpi=110, squeeze=False)
    for ax, cls in zip(axes[0], classes):
        for diff, curve in curves[cls][metric].items():
            if curve is None:
                continue
            ax.plot(curve["recall"], curve["precision"], label=diff, lw=1.4)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.set_title(f"{cls} ({metric})", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip("."))
    plt.close(fig)
    return path
