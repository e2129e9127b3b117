"""Rotated bird's-eye-view non-maximum suppression, exact greedy result without a loop over boxes.

Greedy NMS keeps box j (in descending score order) iff no *kept* box i before it overlaps it by
more than the threshold. With ``S[i, j] = IoU(i, j) > t and i < j`` that is the fixed point of

    keep[j] = not any_i (keep[i] and S[i, j]),

which is unique (it is fixed by induction over j). Iterating the map from ``keep = all True``
makes the first t + 1 entries exact after t rounds, so it reaches the greedy answer; in practice
a handful of matrix-vector rounds (the length of the longest suppression chain), never one
Python step per box. The IoU matrix of the (at most top-K) candidates is computed once.
"""
from __future__ import annotations

import torch
from torch import Tensor

from bench.geometry.iou import bev_iou


def _bev_iou(a: Tensor, b: Tensor) -> Tensor:
    return bev_iou(a, b)


def suppress(overlap: Tensor) -> Tensor:
    """Greedy suppression from a boolean (K, K) overlap matrix of score-sorted boxes -> (K,) keep mask."""
    k = overlap.shape[0]
    s = torch.triu(overlap, diagonal=1).to(torch.float32)                # i suppresses j only if i < j
    keep = torch.ones(k, dtype=torch.bool, device=overlap.device)
    for _ in range(k):                                                    # bound; exits after a few rounds
        new = (keep.to(torch.float32) @ s) == 0
        if torch.equal(new, keep):
            break
        keep = new
    return keep


def rotated_nms(boxes: Tensor, scores: Tensor, iou_threshold: float, labels: Tensor | None = None) -> Tensor:
    """Greedy rotated BEV NMS.

    Args:
        boxes: (K, 7) LiDAR boxes; only x, y, l, w, yaw are used (BEV IoU).
        scores: (K,) scores.
        iou_threshold: a box is suppressed by a kept higher-scored box with BEV IoU > this.
        labels: optional (K,) class index; given, boxes only suppress boxes of their class.
    Returns:
        (M,) int64 indices into ``boxes`` of the kept boxes, by descending score.
    """
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = torch.argsort(scores, descending=True, stable=True)
    b = boxes[order]
    overlap = _bev_iou(b, b) > iou_threshold
    if labels is not None:
        lab = labels[order]
        overlap &= lab[:, None] == lab[None, :]
    return order[suppress(overlap)]
