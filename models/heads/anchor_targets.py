"""Anchors and their target assignment, as OpenPCDet's ``AnchorGenerator`` and
``AxisAlignedTargetAssigner`` define them (so that OpenPCDet checkpoints read the same anchors).

Anchor layout: ``(H, W, A, 7)`` with the A anchors of a location ordered class-major, then size,
then rotation (OpenPCDet concatenates its per-class ``(1, H, W, sizes, rotations, 7)`` tensors
along the size axis). Flattened, anchor ``k = (row * W + col) * A + a``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple, Sequence

import torch
from torch import Tensor

from bench.geometry.boxes import limit_period
from bench.geometry.iou import bev_iou
from models.heads.coders import ResidualCoder
from models.types import BEVGrid

IoUFn = Callable[[Tensor, Tensor], Tensor]


@dataclass(frozen=True)
class AnchorSpec:
    """Anchors of one class (one entry of OpenPCDet's ``ANCHOR_GENERATOR_CONFIG``).

    sizes: (l, w, h) of each anchor size, metres; bottom_height: z of the anchor's bottom face in
    the LiDAR frame; rotations: yaw of each rotation, radians; align_center: False puts the
    anchors on ``linspace(x_min, x_max, W)`` (OpenPCDet's default), True on cell centres.
    """

    class_name: str
    sizes: tuple[tuple[float, float, float], ...]
    rotations: tuple[float, ...]
    bottom_height: float
    matched_threshold: float
    unmatched_threshold: float
    align_center: bool = False

    @staticmethod
    def from_config(cfg: dict) -> "AnchorSpec":
        """Build from an OpenPCDet-style mapping (keys as in ``pointpillar.yaml``, lower case)."""
        heights = list(cfg["anchor_bottom_heights"])
        if len(heights) != 1:
            raise ValueError(f"anchors of {cfg['class_name']!r}: exactly one anchor_bottom_heights entry is "
                             f"supported (OpenPCDet's single-head layout), got {heights}")
        return AnchorSpec(str(cfg["class_name"]), tuple(tuple(float(v) for v in s) for s in cfg["anchor_sizes"]),
                          tuple(float(r) for r in cfg["anchor_rotations"]), float(heights[0]),
                          float(cfg["matched_threshold"]), float(cfg["unmatched_threshold"]),
                          bool(cfg.get("align_center", False)))

    @property
    def num_anchors(self) -> int:
        return len(self.sizes) * len(self.rotations)


def _axis(lo: float, hi: float, n: int, align_center: bool) -> Tensor:
    """Anchor centre coordinates along one axis (OpenPCDet's two formulas)."""
    i = torch.arange(n, dtype=torch.float64)
    if align_center:
        stride = (hi - lo) / n
        return (lo + (i + 0.5) * stride).float()
    stride = (hi - lo) / max(n - 1, 1)
    return (lo + i * stride).float()


def generate_anchors(grid: BEVGrid, specs: Sequence[AnchorSpec]) -> tuple[Tensor, Tensor]:
    """Anchors of every location of ``grid``.

    Returns:
        anchors: (H, W, A, 7) LiDAR boxes (z is the geometric centre: bottom + h / 2).
        anchor_class: (A,) int64 index of each anchor's spec (class) in ``specs``.
    """
    per_class, classes = [], []
    for c, spec in enumerate(specs):
        xs = _axis(grid.x_min, grid.x_max, grid.width, spec.align_center)
        ys = _axis(grid.y_min, grid.y_max, grid.height, spec.align_center)
        sizes = torch.tensor(spec.sizes, dtype=torch.float32)          # (S, 3)
        rots = torch.tensor(spec.rotations, dtype=torch.float32)       # (R,)
        S, R = len(sizes), len(rots)
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")                  # (H, W)
        centre = torch.stack([xx, yy], -1)[:, :, None, None, :].expand(-1, -1, S, R, 2)
        size = sizes[None, None, :, None, :].expand(grid.height, grid.width, S, R, 3)
        z = spec.bottom_height + size[..., 2:3] / 2
        rot = rots[None, None, None, :, None].expand(grid.height, grid.width, S, R, 1)
        per_class.append(torch.cat([centre, z, size, rot], -1).reshape(grid.height, grid.width, S * R, 7))
        classes.append(torch.full((S * R,), c, dtype=torch.long))
    return torch.cat(per_class, dim=2), torch.cat(classes)


def nearest_bev_iou(a: Tensor, b: Tensor) -> Tensor:
    """OpenPCDet's "nearest BEV" IoU: each box snapped to its closest axis-aligned footprint.

    A box whose |yaw| (mod pi) is under pi/4 keeps (l, w) along (x, y), else swaps them.
    a (N, 7), b (M, 7) -> (N, M).
    """
    return aligned_iou(aligned_footprints(a)[:, None], aligned_footprints(b)[None, :])


def aligned_iou(fa: Tensor, fb: Tensor) -> Tensor:
    """IoU of axis-aligned footprints ``x0, y0, x1, y1`` (..., 4), broadcast against each other."""
    lo = torch.maximum(fa[..., :2], fb[..., :2])
    hi = torch.minimum(fa[..., 2:], fb[..., 2:])
    inter = (hi - lo).clamp(min=0).prod(-1)
    area_a = (fa[..., 2:] - fa[..., :2]).prod(-1)
    area_b = (fb[..., 2:] - fb[..., :2]).prod(-1)
    return inter / (area_a + area_b - inter).clamp(min=1e-6)


# "rotated" is the shared exact BEV IoU (it only clips polygons whose bounding circles meet).
IOU_FUNCTIONS: dict[str, IoUFn] = {"nearest": nearest_bev_iou, "rotated": bev_iou}


class AnchorTargets(NamedTuple):
    """Targets of the N anchors of one frame.

    labels:      (N,) int64: -1 ignored, 0 background, c + 1 for class index c (OpenPCDet's code).
    gt_index:    (N,) int64 ground-truth row each foreground anchor regresses, -1 elsewhere.
    reg_targets: (N, code_size) residual codes (zero off the foreground).
    """

    labels: Tensor
    gt_index: Tensor
    reg_targets: Tensor


def assign_targets(anchors: Tensor, anchor_class: Tensor, matched: Tensor, unmatched: Tensor,
                   gt_boxes: Tensor, gt_labels: Tensor, coder: ResidualCoder,
                   iou_fn: IoUFn = nearest_bev_iou) -> AnchorTargets:
    """OpenPCDet's ``AxisAlignedTargetAssigner`` (no sampling: ``POS_FRACTION -1``) for one frame.

    An anchor matches only ground truth of its own class. It is foreground if its best IoU is
    at least its class's matched threshold, or if it is (one of) the best anchors of some ground
    truth with IoU > 0 (forced match); background if its best IoU is under the unmatched
    threshold and it is not forced; ignored otherwise.

    Args:
        anchors: (N, 7); anchor_class: (N,) class index; matched, unmatched: (N,) thresholds.
        gt_boxes: (M, 7) LiDAR boxes; gt_labels: (M,) class index.
    """
    n = anchors.shape[0]
    labels = torch.full((n,), -1, dtype=torch.long, device=anchors.device)
    gt_index = torch.full((n,), -1, dtype=torch.long, device=anchors.device)
    reg = anchors.new_zeros((n, coder.code_size))
    if gt_boxes.shape[0] == 0:
        return AnchorTargets(labels.zero_(), gt_index, reg)
    # An anchor only ever matches ground truth of its own class, so IoUs are computed per class
    # block (a third of the anchors against that class's boxes), not anchors x all boxes.
    best = anchors.new_full((n,), -1.0)
    best_gt = torch.zeros(n, dtype=torch.long, device=anchors.device)
    forced = torch.zeros(n, dtype=torch.bool, device=anchors.device)
    for c in torch.unique(gt_labels).tolist():
        a_idx = torch.nonzero(anchor_class == c, as_tuple=True)[0]
        g_idx = torch.nonzero(gt_labels == c, as_tuple=True)[0]
        if a_idx.numel() == 0:
            continue
        iou = iou_fn(anchors[a_idx], gt_boxes[g_idx])                # (N_c, M_c)
        b, bg = iou.max(dim=1)
        best[a_idx], best_gt[a_idx] = b, g_idx[bg]
        gt_best = iou.max(dim=0).values                              # per ground truth
        forced[a_idx] = ((iou == gt_best[None, :]) & (gt_best > 0)[None, :]).any(dim=1)
    cls_of_best = gt_labels[best_gt] + 1
    fg = (best >= matched) | forced
    labels = torch.where(best < unmatched, torch.zeros_like(labels), labels)
    labels = torch.where(fg, cls_of_best, labels)
    gt_index = torch.where(fg, best_gt, gt_index)
    fg_idx = torch.nonzero(fg, as_tuple=True)[0]
    reg[fg_idx] = coder.encode(gt_boxes[best_gt[fg_idx]], anchors[fg_idx])
    return AnchorTargets(labels, gt_index, reg)


def box_windows(anchor_footprints: Tensor, box_footprints: Tensor,
                grid_hw: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The grid window of anchor locations whose footprints can overlap each box's.

    Columns whose anchors' x-extent (over the A anchors of a location) meets the box's (x0, x1),
    rows alike; outside the window every anchor's overlap with the box is exactly zero.

    Args:
        anchor_footprints: (H * W * A, 4) :func:`aligned_footprints` of the anchors.
        box_footprints: (M, 4) those of the boxes.
    Returns:
        col_lo, col_hi, row_lo, row_hi: (M,) each, the half-open column and row ranges.
    """
    H, W = grid_hw
    f = anchor_footprints.view(H, W, -1, 4)
    fg = box_footprints
    c_lo = torch.searchsorted(f[0, :, :, 2].amax(1).contiguous(), fg[:, 0].contiguous(), right=True)
    c_hi = torch.searchsorted(f[0, :, :, 0].amin(1).contiguous(), fg[:, 2].contiguous())
    r_lo = torch.searchsorted(f[:, 0, :, 3].amax(1).contiguous(), fg[:, 1].contiguous(), right=True)
    r_hi = torch.searchsorted(f[:, 0, :, 1].amin(1).contiguous(), fg[:, 3].contiguous())
    return c_lo, c_hi, r_lo, r_hi


def assign_targets_local(anchors: Tensor, anchor_class: Tensor, matched: Tensor, unmatched: Tensor,
                         gt_boxes: Tensor, gt_labels: Tensor, coder: ResidualCoder, grid_hw: tuple[int, int],
                         anchor_footprints: Tensor | None = None) -> AnchorTargets:
    """:func:`assign_targets` with the nearest-BEV IoU, computed only where it can be non-zero.

    The same rules and results (tested), but each ground-truth box is compared only with the
    anchors of the grid window its footprint can touch, not with every anchor of its class: an
    axis-aligned footprint outside that window has a zero overlap, which is what the dense IoU
    would give it (on the CPU default model and set: results/benchmarks/train_speed/step_profile.py).

    Args:
        anchors: (N, 7) with N = H * W * A in :func:`generate_anchors`' order (x varies with the
            column only, y with the row only); anchor_class, matched, unmatched: (N,).
        gt_boxes: (M, 7) LiDAR boxes; gt_labels: (M,) class index.
        grid_hw: (H, W) anchor locations.
        anchor_footprints: (N, 4) :func:`aligned_footprints` of ``anchors`` (a cache), or None.
    """
    n, dev = anchors.shape[0], anchors.device
    A = n // (grid_hw[0] * grid_hw[1])
    labels = torch.zeros((n,), dtype=torch.long, device=dev)
    gt_index = torch.full((n,), -1, dtype=torch.long, device=dev)
    reg = anchors.new_zeros((n, coder.code_size))
    m = gt_boxes.shape[0]
    if m == 0:
        return AnchorTargets(labels, gt_index, reg)
    fa = anchor_footprints if anchor_footprints is not None else aligned_footprints(anchors)
    fg = aligned_footprints(gt_boxes)                                                    # (M, 4)
    idx, inside = _window_anchors(fa, fg, grid_hw, A)                                    # (M, K)
    iou = aligned_iou(fa[idx], fg[:, None])                                              # (M, K)
    valid = inside & (anchor_class[idx] == gt_labels[:, None])
    iou = torch.where(valid, iou, iou.new_tensor(-1.0))                                 # (M, K)
    flat_idx, flat_iou = idx.reshape(-1), iou.reshape(-1)
    best = anchors.new_full((n,), -1.0).scatter_reduce_(0, flat_idx, flat_iou, reduce="amax")
    gt_of = torch.arange(m, device=dev)[:, None].expand_as(idx).reshape(-1)
    is_best = valid.reshape(-1) & (flat_iou == best[flat_idx])
    best_gt = torch.full((n,), m, dtype=torch.long, device=dev).scatter_reduce_(
        0, flat_idx, torch.where(is_best, gt_of, torch.full_like(gt_of, m)), reduce="amin")   # lowest on ties
    gt_best = iou.amax(dim=1)                                                            # (M,)
    forced_pair = valid & (iou == gt_best[:, None]) & (gt_best > 0)[:, None]
    forced = torch.zeros((n,), dtype=torch.bool, device=dev)
    forced[idx[forced_pair]] = True
    fg_mask = (best >= matched) | forced
    labels = torch.where(best < unmatched, labels, torch.full_like(labels, -1))
    labels = torch.where(fg_mask, gt_labels[best_gt.clamp(max=m - 1)] + 1, labels)
    gt_index = torch.where(fg_mask, best_gt, gt_index)
    fg_idx = torch.nonzero(fg_mask, as_tuple=True)[0]
    reg[fg_idx] = coder.encode(gt_boxes[best_gt[fg_idx]], anchors[fg_idx])
    return AnchorTargets(labels, gt_index, reg)


def _window_anchors(fa: Tensor, fg: Tensor, grid_hw: tuple[int, int], n_rot: int) -> tuple[Tensor, Tensor]:
    """The anchors of each box's grid window: (M, K) anchor index and whether it lies inside the
    box's own window (K = ky * kx * n_rot, the largest window; smaller ones padded, clamped)."""
    H, W = grid_hw
    dev, m = fg.device, fg.shape[0]
    c_lo, c_hi, r_lo, r_hi = box_windows(fa, fg, grid_hw)
    kx = max(int((c_hi - c_lo).max()), 1)
    ky = max(int((r_hi - r_lo).max()), 1)
    cols = c_lo[:, None] + torch.arange(kx, device=dev)                                  # (M, kx)
    rows = r_lo[:, None] + torch.arange(ky, device=dev)                                  # (M, ky)
    inside = (rows < r_hi[:, None])[:, :, None, None] & (cols < c_hi[:, None])[:, None, :, None]
    idx = (rows.clamp(max=H - 1)[:, :, None, None] * W + cols.clamp(max=W - 1)[:, None, :, None]) * n_rot \
        + torch.arange(n_rot, device=dev)                                               # (M, ky, kx, A)
    return idx.reshape(m, -1), inside.expand(-1, -1, -1, n_rot).reshape(m, -1)


def aligned_footprints(boxes: Tensor) -> Tensor:
    """(..., 7) boxes -> (..., 4) ``x0, y0, x1, y1`` of the nearest axis-aligned footprint
    (:func:`nearest_bev_iou`'s snapping: |yaw| mod pi under pi/4 keeps (l, w), else swaps)."""
    rot = limit_period(boxes[..., 6], 0.5, torch.pi).abs()
    dims = torch.where((rot < torch.pi / 4)[..., None], boxes[..., [3, 4]], boxes[..., [4, 3]])
    return torch.cat([boxes[..., 0:2] - dims / 2, boxes[..., 0:2] + dims / 2], dim=-1)


def assign_targets_batch(anchors: Tensor, anchor_class: Tensor, matched: Tensor, unmatched: Tensor,
                         gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor], coder: ResidualCoder,
                         anchor_footprints: Tensor | None = None) -> AnchorTargets:
    """:func:`assign_targets` with the nearest-BEV IoU for a whole batch in one pass.

    Same rules and the same results as calling :func:`assign_targets` frame by frame (tested),
    with a fixed number of tensor operations per batch instead of a few dozen per class and
    frame: the frames' boxes are padded to the largest count, and an IoU between an anchor and
    a box of another class (or a padding row) is set to -1, which no real IoU (>= 0) loses to.

    Args:
        anchors: (N, 7); anchor_class: (N,) class index; matched, unmatched: (N,) thresholds.
        gt_boxes, gt_labels: per frame (M_b, 7) LiDAR boxes and (M_b,) class indices.
        anchor_footprints: (N, 4) :func:`aligned_footprints` of ``anchors`` (a cache), or None.
    Returns:
        :class:`AnchorTargets` with a leading batch axis: labels (B, N), gt_index (B, N) into
        each frame's own boxes, reg_targets (B, N, code_size).
    """
    B, n, dev = len(gt_boxes), anchors.shape[0], anchors.device
    m = max([int(b.shape[0]) for b in gt_boxes] + [1])
    gt = anchors.new_zeros((B, m, 7))
    lab = torch.full((B, m), -1, dtype=torch.long, device=dev)                    # -1: padding
    for i, (b, lb) in enumerate(zip(gt_boxes, gt_labels)):  # B copies, not per-box work
        gt[i, : b.shape[0]] = b
        lab[i, : lb.shape[0]] = lb
    fa = anchor_footprints if anchor_footprints is not None else aligned_footprints(anchors)   # (N, 4)
    fg_ = aligned_footprints(gt)                                                              # (B, M, 4)
    iou = aligned_iou(fa[None, :, None], fg_[:, None, :])                                   # (B, N, M)
    iou = torch.where(anchor_class[None, :, None] == lab[:, None, :], iou, iou.new_tensor(-1.0))
    best, best_gt = iou.max(dim=2)                                                          # (B, N)
    gt_best = iou.max(dim=1).values                                                         # (B, M)
    forced = ((iou == gt_best[:, None, :]) & (gt_best > 0)[:, None, :]).any(dim=2)
    fg = (best >= matched) | forced
    labels = torch.where(fg, lab.gather(1, best_gt) + 1, (best < unmatched).long() - 1)  # 0 bg, -1 ignored
    gt_index = torch.where(fg, best_gt, torch.full_like(best_gt, -1))
    reg = anchors.new_zeros((B, n, coder.code_size))
    for i in range(B):
        # Encoded frame by frame: the residuals then equal assign_targets' to the last bit (a
        # transcendental's SIMD and scalar paths may differ in the last place, so the position of
        # a value in the vector matters), and a batch split over DDP ranks gives the same result.
        fn = torch.nonzero(fg[i], as_tuple=True)[0]
        reg[i, fn] = coder.encode(gt[i, best_gt[i, fn]], anchors[fn])
    return AnchorTargets(labels, gt_index, reg)
