"""Rotated bird's-eye-view non-maximum suppression, exact greedy result without a loop over boxes.

Greedy NMS keeps box j (in descending score order) iff no *kept* box i before it overlaps it by
more than the threshold. With ``S[i, j] = IoU(i, j) > t and i < j`` that is the fixed point of

    keep[j] = not any_i (keep[i] and S[i, j]),

which is unique (it is fixed by induction over j). Iterating the map from ``keep = all True``
makes the first t + 1 entries exact after t rounds, so it reaches the greedy answer; in practice
a handful of matrix-vector rounds (the length of the longest suppression chain), never one
Python step per box.

The candidates are taken in score-ordered blocks of ``block`` boxes: a block's boxes are first
checked against the boxes already kept (final, since they all score higher), and only the survivors
are suppressed among themselves by the fixed point above. That is still exactly greedy NMS, but
the IoU is computed for (kept x block) and (block x block) pairs instead of all K x K: early in
training, when thousands of near-equal candidates crowd each object, the full matrix held millions
of overlapping pairs a frame (an evaluation of 200 frames took over 30 minutes) where few boxes are
kept.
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


def _overlaps(a: Tensor, b: Tensor, la: Tensor | None, lb: Tensor | None, iou_threshold: float) -> Tensor:
    """(N, M) bool: BEV IoU above the threshold (and the same class, when labels are given)."""
    overlap = _bev_iou(a, b) > iou_threshold
    if la is not None and lb is not None:
        overlap &= la[:, None] == lb[None, :]
    return overlap


def rotated_nms(boxes: Tensor, scores: Tensor, iou_threshold: float, labels: Tensor | None = None,
                block: int = 256) -> Tensor:
    """Greedy rotated BEV NMS.

    Args:
        boxes: (K, 7) LiDAR boxes; only x, y, l, w, yaw are used (BEV IoU).
        scores: (K,) scores.
        iou_threshold: a box is suppressed by a kept higher-scored box with BEV IoU > this.
        labels: optional (K,) class index; given, boxes only suppress boxes of their class.
        block: candidates handled together (the result does not depend on it; see the module
            docstring).
    Returns:
        (M,) int64 indices into ``boxes`` of the kept boxes, by descending score.
    """
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = torch.argsort(scores, descending=True, stable=True)
    b = boxes[order]
    lab = labels[order] if labels is not None else None
    kept = torch.zeros(0, dtype=torch.long, device=boxes.device)     # positions in b, ascending
    for start in range(0, b.shape[0], block):                       # a loop over blocks, not boxes
        cand = torch.arange(start, min(start + block, b.shape[0]), device=boxes.device)
        if kept.numel():
            hit = _overlaps(b[kept], b[cand], None if lab is None else lab[kept],
                            None if lab is None else lab[cand], iou_threshold)
            cand = cand[~hit.any(dim=0)]
        if cand.numel():
            lc = None if lab is None else lab[cand]
            cand = cand[suppress(_overlaps(b[cand], b[cand], lc, lc, iou_threshold))]
        kept = torch.cat([kept, cand])
    return order[kept]
