"""RoI target sampling: which RoIs the second stage trains on, and what each should predict.

As OpenPCDet's ``ProposalTargetLayer``
(``pcdet/models/roi_heads/target_assigner/proposal_target_layer.py``, ``sample_rois_for_rcnn``,
``subsample_rois``, ``sample_bg_inds`` and ``forward``) with the PV-RCNN++ KITTI numbers
(``pv_rcnn_plusplus_reproduced_by_community.yaml``, ROI_HEAD.TARGET_CONFIG):

1. each RoI's 3D IoU with every ground-truth box *of its own class* (``SAMPLE_ROI_BY_EACH_CLASS``);
   the best one is its match (a RoI whose class has no ground truth gets IoU 0 and box 0);
2. foreground = IoU >= min(REG_FG_THRESH 0.55, CLS_FG_THRESH 0.75); easy background = IoU <
   CLS_BG_THRESH_LO 0.1; hard background = 0.1 <= IoU < 0.55;
3. ROI_PER_IMAGE 128 per frame: up to FG_RATIO 0.5 of them foreground (a random subset), the
   rest background, HARD_BG_RATIO 0.8 of it hard -- background drawn *with replacement*, and a
   frame with no background fills all 128 with foreground drawn with replacement, as OpenPCDet;
4. regression only where IoU > REG_FG_THRESH; classification target ``roi_iou``: 1 above
   CLS_FG_THRESH, 0 below CLS_BG_THRESH 0.25, linear in between (or ``cls``: 1 / 0 / -1 ignored).

Differences, on purpose: only *valid* RoIs are sampled (OpenPCDet's zero padding rows have IoU 0
and can be drawn as easy background); and the random draws come from a ``torch.Generator`` when
one is given (OpenPCDet mixes numpy and torch global streams), so a run can be repeated exactly.
OpenPCDet's ProposalTargetLayer does *not* add the ground-truth boxes to the RoIs;
``add_gt_to_rois=True`` does (Faster R-CNN's habit), off by default.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import torch
from torch import Tensor, nn

from bench.geometry.iou import iou3d
from models.two_stage.proposals import RoIs


class RoITargets(NamedTuple):
    """The sampled RoIs of a batch and their targets, S = ``roi_per_image`` per frame.

    rois:       :class:`RoIs` (B, S), the sampled RoIs (all valid).
    gt_boxes:   (B, S, 7) the ground-truth box each RoI is matched to, LiDAR frame (zeros if none).
    gt_labels:  (B, S) int64 its class (0 if none).
    iou:        (B, S) 3D IoU of each RoI with its match.
    reg_valid:  (B, S) bool, IoU > ``reg_fg_thresh``: the RoIs that get a box regression loss.
    cls_target: (B, S) float: ``roi_iou`` soft label in [0, 1], or 1 / 0 / -1 (ignored) for ``cls``.
    """

    rois: RoIs
    gt_boxes: Tensor
    gt_labels: Tensor
    iou: Tensor
    reg_valid: Tensor
    cls_target: Tensor


class RoITargetSampler(nn.Module):
    """Sample ``roi_per_image`` RoIs per frame and give them targets (see the module docstring).

    Args:
        roi_per_image, fg_ratio: RoIs per frame and the foreground share (128, 0.5).
        cls_fg_thresh, cls_bg_thresh, cls_bg_thresh_lo, hard_bg_ratio, reg_fg_thresh: the
            thresholds above (0.75, 0.25, 0.1, 0.8, 0.55).
        cls_score_type: ``"roi_iou"`` (PV-RCNN++) or ``"cls"``.
        sample_by_class: match RoIs to ground truth of their own class only (True for PV-RCNN++).
        add_gt_to_rois: also offer each frame's ground-truth boxes as RoIs (off: OpenPCDet).
    """

    def __init__(self, roi_per_image: int = 128, fg_ratio: float = 0.5, cls_fg_thresh: float = 0.75,
                 cls_bg_thresh: float = 0.25, cls_bg_thresh_lo: float = 0.1, hard_bg_ratio: float = 0.8,
                 reg_fg_thresh: float = 0.55, cls_score_type: str = "roi_iou", sample_by_class: bool = True,
                 add_gt_to_rois: bool = False) -> None:
        super().__init__()
        if roi_per_image < 1:
            raise ValueError(f"RoITargetSampler: roi_per_image={roi_per_image} must be >= 1")
        if not 0.0 <= fg_ratio <= 1.0 or not 0.0 <= hard_bg_ratio <= 1.0:
            raise ValueError(f"RoITargetSampler: fg_ratio={fg_ratio} and hard_bg_ratio={hard_bg_ratio} must be in [0, 1]")
        if not cls_bg_thresh < cls_fg_thresh:
            raise ValueError(f"RoITargetSampler: cls_bg_thresh={cls_bg_thresh} must be below cls_fg_thresh={cls_fg_thresh}")
        if cls_score_type not in ("roi_iou", "cls"):
            raise ValueError(f"RoITargetSampler: cls_score_type={cls_score_type!r}: valid choices are 'roi_iou', 'cls'")
        self.roi_per_image, self.fg_ratio = int(roi_per_image), float(fg_ratio)
        self.cls_fg_thresh, self.cls_bg_thresh = float(cls_fg_thresh), float(cls_bg_thresh)
        self.cls_bg_thresh_lo, self.hard_bg_ratio = float(cls_bg_thresh_lo), float(hard_bg_ratio)
        self.reg_fg_thresh = float(reg_fg_thresh)
        self.cls_score_type, self.sample_by_class = cls_score_type, bool(sample_by_class)
        self.add_gt_to_rois = bool(add_gt_to_rois)

    # -- per frame ---------------------------------------------------------------------------
    def match(self, boxes: Tensor, labels: Tensor, gt_boxes: Tensor, gt_labels: Tensor) -> tuple[Tensor, Tensor]:
        """(N, 7) RoIs with (N,) labels vs (M, 7) ground truth -> (N,) best 3D IoU, (N,) its index
        (0 where no ground truth of the class exists, as OpenPCDet's ``get_max_iou_with_same_class``)."""
        if gt_boxes.shape[0] == 0:
            zeros = boxes.new_zeros(boxes.shape[0])
            return zeros, torch.zeros(boxes.shape[0], dtype=torch.long, device=boxes.device)
        iou = iou3d(boxes, gt_boxes.to(boxes))                                   # (N, M)
        if self.sample_by_class:
            iou = torch.where(labels[:, None] == gt_labels[None, :].to(labels.device), iou, torch.zeros_like(iou))
        return iou.max(dim=1)

    def _draw(self, pool: Tensor, n: int, generator: torch.Generator | None, replace: bool) -> Tensor:
        """``n`` entries of ``pool``: a random subset (``replace=False``, n <= len) or draws with replacement."""
        if n <= 0:
            return pool[:0]
        if replace:
            pick = torch.randint(0, pool.numel(), (n,), generator=generator)
        else:
            pick = torch.randperm(pool.numel(), generator=generator)[:n]
        return pool[pick.to(pool.device)]

    def subsample(self, max_iou: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """(N,) best IoUs -> (S,) indices of the sampled RoIs, foreground first (``subsample_rois``)."""
        s = self.roi_per_image
        fg_per_image = int(round(self.fg_ratio * s))
        fg = (max_iou >= min(self.reg_fg_thresh, self.cls_fg_thresh)).nonzero().view(-1)
        easy = (max_iou < self.cls_bg_thresh_lo).nonzero().view(-1)
        hard = ((max_iou < self.reg_fg_thresh) & (max_iou >= self.cls_bg_thresh_lo)).nonzero().view(-1)
        n_bg = easy.numel() + hard.numel()
        if fg.numel() == 0 and n_bg == 0:
            raise ValueError("RoITargetSampler: a frame has no RoI to sample (no valid RoI and no ground truth added)")
        if n_bg == 0:
            return self._draw(fg, s, generator, replace=True)
        fg = self._draw(fg, min(fg_per_image, fg.numel()), generator, replace=False)
        return torch.cat([fg, self._background(hard, easy, s - fg.numel(), generator)])

    def _background(self, hard: Tensor, easy: Tensor, n: int, generator: torch.Generator | None) -> Tensor:
        """``sample_bg_inds``: ``hard_bg_ratio`` of ``n`` from the hard pool (at most its size when
        both pools exist), the rest from the easy pool, all drawn with replacement."""
        if hard.numel() and easy.numel():
            n_hard = min(int(n * self.hard_bg_ratio), hard.numel())
            return torch.cat([self._draw(hard, n_hard, generator, True), self._draw(easy, n - n_hard, generator, True)])
        return self._draw(hard if hard.numel() else easy, n, generator, True)

    def cls_targets(self, iou: Tensor) -> Tensor:
        """(...) IoUs -> classification targets (``ProposalTargetLayer.forward``)."""
        fg, bg = iou > self.cls_fg_thresh, iou < self.cls_bg_thresh
        if self.cls_score_type == "cls":
            out = fg.to(iou.dtype)
            return torch.where(~fg & ~bg, torch.full_like(out, -1.0), out)
        ramp = (iou - self.cls_bg_thresh) / (self.cls_fg_thresh - self.cls_bg_thresh)
        return torch.where(fg, torch.ones_like(iou), torch.where(bg, torch.zeros_like(iou), ramp))

    # -- batch --------------------------------------------------------------------------------
    @torch.no_grad()
    def forward(self, rois: RoIs, gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor],
                generator: torch.Generator | None = None) -> RoITargets:
        """Sample and label the RoIs of a batch.

        Args:
            rois: the proposal layer's (B, R) :class:`RoIs`.
            gt_boxes: per frame (M_b, 7) LiDAR ground-truth boxes; gt_labels: per frame (M_b,) int64.
            generator: source of the random draws (CPU generator); None uses torch's global one.
        Returns:
            :class:`RoITargets` with S = ``roi_per_image`` RoIs per frame.
        """
        b = rois.boxes.shape[0]
        if len(gt_boxes) != b or len(gt_labels) != b:
            raise ValueError(f"RoITargetSampler: {b} frames of RoIs but {len(gt_boxes)} of gt_boxes, "
                             f"{len(gt_labels)} of gt_labels")
        parts = [self._frame(rois, i, gt_boxes[i], gt_labels[i], generator) for i in range(b)]
        cols = list(zip(*parts))                                  # boxes, scores, labels, gt, gt_lab, iou
        boxes, scores, labels, gt, gt_lab, iou = (torch.stack(c) for c in cols)
        sampled = RoIs(boxes, scores, labels, torch.ones_like(labels, dtype=torch.bool))
        return RoITargets(sampled, gt, gt_lab, iou, iou > self.reg_fg_thresh, self.cls_targets(iou))

    def _frame(self, rois: RoIs, i: int, gt: Tensor, gt_lab: Tensor, generator: torch.Generator | None):
        v = rois.valid[i]
        boxes, scores, labels = rois.boxes[i][v], rois.scores[i][v], rois.labels[i][v]
        gt = gt[:, :7].to(boxes)
        gt_lab = gt_lab.to(device=boxes.device, dtype=torch.long)
        if self.add_gt_to_rois and gt.shape[0]:
            boxes = torch.cat([boxes, gt])
            scores = torch.cat([scores, scores.new_ones(gt.shape[0])])
            labels = torch.cat([labels, gt_lab])
        max_iou, assign = self.match(boxes, labels, gt, gt_lab)
        idx = self.subsample(max_iou, generator)
        has_gt = gt.shape[0] > 0
        matched = gt[assign[idx]] if has_gt else boxes.new_zeros((idx.numel(), 7))
        matched_lab = gt_lab[assign[idx]] if has_gt else labels.new_zeros(idx.numel())
        return boxes[idx], scores[idx], labels[idx], matched, matched_lab, max_iou[idx].to(boxes.dtype)
