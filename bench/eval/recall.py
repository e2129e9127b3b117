"""RoI recall: the share of ground-truth boxes that a detector's top-K candidates cover.

The Pillar-Bin paper tabulates recall against the number of RoIs; OpenPCDet logs the same
("recall_roi_0.5", "recall_rcnn_0.7"). For every frame, candidates are sorted by score and the
top K kept; a ground-truth box is recalled at threshold ``t`` when some kept candidate's IoU
with it exceeds ``t`` (strictly, as OpenPCDet's ``generate_recall_record``). IoUs are the exact
BEV and 3D IoUs of :mod:`bench.geometry.iou`, LiDAR frame. Candidates are class-agnostic by
default (any RoI may cover any object); pass ``gt_labels`` for class-aware recall.

Call it once with a detector's pre-NMS candidates (``FramePredictions.candidates``) and once with
its detections, tagging ``stage``; concatenate and :func:`write_recall` the result.

Two-stage detectors: :func:`proposal_recall` is the recall against the number of RoIs as the
PV-RCNN++ paper measures it -- of ground truth by the first K RoIs the first stage keeps for
refinement (``FramePredictions.proposals``), in their rank order. The ``mean_kept`` column says
how many candidates a frame really had within each budget: a detector that keeps 100 RoIs at
test time has the same recall at K = 100 and K = 500, and the table shows why.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import matplotlib
import matplotlib.pyplot as plt
import pandas as pd
import torch
from torch import Tensor

from bench.geometry.iou import bev_iou, iou3d
from bench.io_atomic import atomic_path, atomic_write_text
from models.types import Detections

DEFAULT_KS = (10, 20, 50, 100, 200, 300, 500)
COLUMNS = ["stage", "k", "iou", "metric", "recall", "recalled", "num_gt", "mean_kept"]


def roi_recall(gt_boxes: Sequence[Tensor], candidates: Sequence[Detections],
               ks: Sequence[int] = DEFAULT_KS, ious: Sequence[float] = (0.5, 0.7),
               stage: str = "candidates", gt_labels: Sequence[Tensor] | None = None,
               ordered: bool = False) -> pd.DataFrame:
    """Recall of ground truth by the top-K candidates of each frame.

    Args:
        gt_boxes: per frame (M, 7) LiDAR ground-truth boxes (evaluated classes only).
        candidates: per frame scored boxes (K', 7), any order (sorted here by score).
        ks: candidate budgets; a frame with fewer candidates uses all of them.
        ious: IoU thresholds (recall counts IoU > threshold).
        stage: value of the ``stage`` column (e.g. "pre_nms", "post_nms").
        gt_labels: per frame (M,) labels; when given, only candidates of the same label count.
        ordered: take the candidates in the order given (already ranked, e.g. RoIs) instead of
            sorting them by score.
    Returns:
        DataFrame with one row per (k, iou, metric in {"bev", "3d"}): columns ``stage, k, iou,
        metric, recall`` (a fraction in [0, 1], NaN without ground truth), ``recalled``, ``num_gt``,
        ``mean_kept`` (candidates per frame within the budget, min(k, available), over all frames).
    """
    if len(gt_boxes) != len(candidates):
        raise ValueError(f"roi_recall: {len(gt_boxes)} ground-truth frames but {len(candidates)} candidate frames")
    ks = sorted(int(k) for k in ks)
    if not ks or ks[0] < 1:
        raise ValueError(f"roi_recall: ks must be positive integers, got {ks}")
    hits = {(k, t, m): 0 for k in ks for t in ious for m in ("bev", "3d")}
    num_gt = 0
    available = torch.tensor([len(det.boxes) for det in candidates], dtype=torch.float64)
    for i, (gt, det) in enumerate(zip(gt_boxes, candidates)):
        num_gt += len(gt)
        if len(gt) == 0 or len(det.boxes) == 0:
            continue
        order = (torch.arange(len(det.boxes), device=det.boxes.device) if ordered
                 else torch.argsort(det.scores, descending=True, stable=True))[: ks[-1]]
        boxes = det.boxes[order].to(gt)
        for metric, fn in (("bev", bev_iou), ("3d", iou3d)):
            iou = fn(gt, boxes)                                     # (M, K')
            if gt_labels is not None:
                same = gt_labels[i].to(det.labels.device)[:, None] == det.labels[order][None, :]
                iou = torch.where(same.to(iou.device), iou, torch.zeros_like(iou))
            best = torch.cummax(iou, dim=1).values                  # best IoU within the top k
            for k in ks:
                col = best[:, min(k, best.shape[1]) - 1]
                for t in ious:
                    hits[(k, t, metric)] += int((col > t).sum())
    kept = {k: float(available.clamp(max=k).mean()) if len(available) else 0.0 for k in ks}
    rows = [{"stage": stage, "k": k, "iou": t, "metric": m, "recall": (n / num_gt) if num_gt else float("nan"),
             "recalled": n, "num_gt": num_gt, "mean_kept": kept[k]} for (k, t, m), n in hits.items()]
    return pd.DataFrame(rows, columns=COLUMNS).sort_values(["metric", "iou", "k"], ignore_index=True)


def proposal_recall(gt_boxes: Sequence[Tensor], proposals: Sequence[Detections],
                    ks: Sequence[int] = DEFAULT_KS, ious: Sequence[float] = (0.5, 0.7),
                    stage: str = "rois", gt_labels: Sequence[Tensor] | None = None) -> pd.DataFrame:
    """Recall of ground truth among the first K RoIs of a two-stage detector, K in ``ks``.

    Args:
        gt_boxes: per frame (M, 7) LiDAR ground-truth boxes.
        proposals: per frame the RoIs the first stage kept, in rank (score) order
            (``FramePredictions.proposals``, or ``RoIs.frames()`` of :mod:`models.two_stage`).
        ks, ious, stage, gt_labels: as :func:`roi_recall` (class-agnostic by default, as
            OpenPCDet's ``recall_roi_*``).
    Returns:
        :func:`roi_recall`'s table, its ``stage`` column ``"rois"``. The RoIs are taken in the
        order given, so "first K" is the first stage's own ranking.
    """
    return roi_recall(gt_boxes, proposals, ks=ks, ious=ious, stage=stage, gt_labels=gt_labels, ordered=True)


def write_recall(df: pd.DataFrame, out_dir: str | os.PathLike) -> tuple[Path, Path]:
    """Write ``recall.csv`` and ``recall.png`` (recall vs K, one line per stage / metric / IoU)
    into ``out_dir`` atomically. Returns both paths."""
    matplotlib.use("Agg")

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, png_path = out / "recall.csv", out / "recall.png"
    atomic_write_text(csv_path, df.to_csv(index=False))
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for (stage, metric, iou), part in df.groupby(["stage", "metric", "iou"], sort=True):
        part = part.sort_values("k")
        ax.plot(part["k"], 100 * part["recall"], marker="o", label=f"{stage} {metric} IoU>{iou:g}")
    ax.set_xscale("log")
    ax.set_xlabel("RoIs kept per frame (top K by score)")
    ax.set_ylabel("recall (%)")
    ax.set_ylim(0, 100)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return csv_path, png_path
