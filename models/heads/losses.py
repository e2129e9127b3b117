"""Losses of the heads: the one home for them (the anchor, center and bin heads and the two-stage
RoI head import these).

All functions are element-wise or reduce only where their docstring says so, so each head
chooses its own normalisation (OpenPCDet's conventions are noted where they apply).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from bench.geometry.boxes import box_corners


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Sigmoid focal loss (Lin et al.), element-wise, as OpenPCDet's ``SigmoidFocalClassificationLoss``.

    Args:
        logits: (..., C) raw class scores.
        targets: (..., C) one-hot (or soft) targets in [0, 1], same shape.
    Returns:
        (..., C) un-reduced loss ``alpha_t * (1 - p_t)^gamma * BCE``.
    """
    p = torch.sigmoid(logits)
    alpha_t = targets * alpha + (1.0 - targets) * (1.0 - alpha)
    one_minus_pt = targets * (1.0 - p) + (1.0 - targets) * p
    # BCE with logits in its numerically stable form max(x, 0) - x z + log(1 + exp(-|x|)).
    bce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    return alpha_t * one_minus_pt.pow(gamma) * bce


def smooth_l1(diff: Tensor, beta: float = 1.0 / 9.0) -> Tensor:
    """Element-wise smooth L1 of a difference: ``0.5 x^2 / beta`` if ``|x| < beta`` else ``|x| - beta / 2``.

    ``beta < 1e-5`` gives plain L1 (OpenPCDet's ``WeightedSmoothL1Loss`` convention).
    """
    n = diff.abs()
    if beta < 1e-5:
        return n
    return torch.where(n < beta, 0.5 * n * n / beta, n - 0.5 * beta)


def weighted_smooth_l1(pred: Tensor, target: Tensor, weights: Tensor | None = None,
                       code_weights: Sequence[float] | Tensor | None = None, beta: float = 1.0 / 9.0) -> Tensor:
    """Code-wise and row-wise weighted smooth L1 (OpenPCDet's ``WeightedSmoothL1Loss``).

    Args:
        pred, target: (..., D) encoded boxes; NaN targets are ignored (loss 0).
        weights: (...) per-row weights, or None.
        code_weights: (D,) per-code weights, or None.
    Returns:
        (..., D) un-reduced loss.
    """
    target = torch.where(torch.isnan(target), pred, target)
    diff = pred - target
    if code_weights is not None:
        diff = diff * torch.as_tensor(code_weights, dtype=diff.dtype, device=diff.device)
    loss = smooth_l1(diff, beta)
    if weights is not None:
        loss = loss * weights.unsqueeze(-1)
    return loss


def weighted_cross_entropy(logits: Tensor, target: Tensor, weights: Tensor) -> Tensor:
    """Softmax cross-entropy per row, times a row weight (OpenPCDet's ``WeightedCrossEntropyLoss``).

    Args:
        logits: (..., K) raw scores.
        target: (...) int64 class index in 0..K-1.
        weights: (...) row weights.
    Returns:
        (...) un-reduced loss.
    """
    ce = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), target.reshape(-1), reduction="none")
    return ce.view(target.shape) * weights


def centernet_focal_loss(prob: Tensor, heatmap: Tensor, alpha: float = 2.0, beta: float = 4.0) -> Tensor:
    """CenterNet's penalty-reduced focal loss on a Gaussian heatmap (CornerNet variant), reduced.

    Args:
        prob: (B, C, H, W) predicted probabilities, already clamped away from 0 and 1.
        heatmap: (B, C, H, W) target in [0, 1], exactly 1 at object centres.
    Returns:
        scalar: ``-(sum pos + sum neg) / num_pos`` (``-sum neg`` when there is no positive),
        normalised over the whole batch as CenterPoint/OpenPCDet do.
    """
    pos = heatmap.eq(1).to(prob.dtype)
    neg = 1.0 - pos
    pos_loss = (torch.log(prob) * (1.0 - prob).pow(alpha) * pos).sum()
    neg_loss = (torch.log(1.0 - prob) * prob.pow(alpha) * (1.0 - heatmap).pow(beta) * neg).sum()
    num_pos = pos.sum()
    return -(pos_loss + neg_loss) / num_pos.clamp(min=1.0)


def masked_l1(pred: Tensor, target: Tensor, num: Tensor | float) -> Tensor:
    """Per-code L1 summed over rows and divided by ``max(num, 1)`` (CenterPoint's ``RegLoss``).

    Args:
        pred, target: (M, D) gathered predictions and their targets; NaN targets are ignored.
        num: how many objects to normalise by (the batch's object count).
    Returns:
        (D,) loss of each code.
    """
    valid = ~torch.isnan(target)
    diff = torch.where(valid, pred - target, torch.zeros_like(pred)).abs()
    return diff.sum(0) / torch.clamp(torch.as_tensor(num, dtype=pred.dtype, device=pred.device), min=1.0)


def corner_loss(pred: Tensor, target: Tensor, beta: float = 1.0) -> Tensor:
    """Corner regularisation of boxes, as OpenPCDet's ``get_corner_loss_lidar`` (loss_utils.py).

    Args:
        pred, target: (K, 7) LiDAR boxes, row i of one against row i of the other.
        beta: smooth-L1 change point on the corner distance (1.0 in OpenPCDet).
    Returns:
        (K,) the smooth L1 of each of the 8 corner distances, averaged over the corners; the
        target also counts turned by pi (whichever is nearer), so a heading flip costs nothing.
    """
    flipped = target.clone()
    flipped[:, 6] = flipped[:, 6] + math.pi
    p = box_corners(pred)
    dist = torch.minimum((p - box_corners(target)).norm(dim=-1), (p - box_corners(flipped)).norm(dim=-1))
    return smooth_l1(dist, beta).mean(dim=1)
