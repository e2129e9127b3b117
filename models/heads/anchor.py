"""Anchor head: OpenPCDet's ``AnchorHeadSingle`` (PointPillars / SECOND), usable on any BEV encoder.

Three 1x1 convolutions named as OpenPCDet names them, so its checkpoints load key for key:

* ``conv_cls``     -> A * C channels (sigmoid class scores of each anchor),
* ``conv_box``     -> A * 7 channels (:class:`~models.heads.coders.ResidualCoder` codes),
* ``conv_dir_cls`` -> A * num_dir_bins channels (direction classifier).

Channel ``a * C + c`` of ``conv_cls`` scores class c of anchor a of a location; anchors of a
location are ordered class-major then rotation (see :mod:`models.heads.anchor_targets`).
Losses follow ``AnchorHeadTemplate``: sigmoid focal loss over positives and negatives, smooth-L1
(beta 1/9) on residuals with the sin(a - b) yaw trick, softmax cross-entropy on direction bins,
each normalised by the frame's positive count and averaged over the batch.
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bench.geometry.boxes import limit_period
from models.heads import anchor_targets
from models.heads.anchor_targets import IOU_FUNCTIONS, AnchorSpec, generate_anchors
from models.heads.base import DenseHead
from models.heads.coders import ResidualCoder, add_sin_difference, apply_direction, direction_target
from models.heads.losses import sigmoid_focal_loss, weighted_cross_entropy, weighted_smooth_l1
from models.types import BEVGrid, Detections


class AnchorHeadOutput(NamedTuple):
    """Raw maps of the anchor head, NCHW.

    cls: (B, A * C, H, W) class logits; box: (B, A * code_size, H, W) residual codes;
    dir: (B, A * num_dir_bins, H, W) direction logits, or None without a direction classifier.
    """

    cls: Tensor
    box: Tensor
    dir: Tensor | None


class AnchorTargets(NamedTuple):
    """Targets of a batch: ``labels`` (B, N) (-1 ignored, 0 background, c + 1 class c) and
    ``reg_targets`` (B, N, code_size) residuals, N = H * W * A anchors."""

    labels: Tensor
    reg_targets: Tensor


class AnchorHead(DenseHead):
    """Per-class anchors, BEV-IoU assignment, residual coder, direction classifier.

    Args:
        in_channels: channels of the BEV feature map.
        grid: geometry of that map (its x/y range is OpenPCDet's anchor range).
        class_names: label names 0..C-1; each needs an entry in ``anchors``.
        anchors: OpenPCDet ``ANCHOR_GENERATOR_CONFIG`` entries (class_name, anchor_sizes,
            anchor_rotations, anchor_bottom_heights, matched_threshold, unmatched_threshold,
            align_center).
        iou: "nearest" (OpenPCDet's axis-aligned BEV IoU, what its checkpoints were trained
            with) or "rotated" (exact rotated BEV IoU).
        dir_offset, dir_limit_offset, num_dir_bins: direction classifier (OpenPCDet's names);
            ``num_dir_bins=0`` drops it.
        cls_weight, loc_weight, dir_weight, code_weights: loss weights.
        focal_alpha, focal_gamma, smooth_l1_beta: loss shapes.
        encode_angle_by_sincos: residual (cos, sin) yaw code instead of the yaw difference.
    """

    def __init__(self, in_channels: int, grid: BEVGrid, class_names: Sequence[str], anchors: Sequence[Any],
                 iou: str = "nearest", dir_offset: float = 0.78539, dir_limit_offset: float = 0.0,
                 num_dir_bins: int = 2, cls_weight: float = 1.0, loc_weight: float = 2.0, dir_weight: float = 0.2,
                 code_weights: Sequence[float] | None = None, focal_alpha: float = 0.25, focal_gamma: float = 2.0,
                 smooth_l1_beta: float = 1.0 / 9.0, encode_angle_by_sincos: bool = False) -> None:
        super().__init__(grid, class_names)
        if iou not in IOU_FUNCTIONS:
            raise ValueError(f"anchor head: iou={iou!r}, expected one of {sorted(IOU_FUNCTIONS)}")
        self.specs = self._select_specs(anchors, self.class_names)
        self.coder = ResidualCoder(encode_angle_by_sincos)
        self.iou_fn = IOU_FUNCTIONS[iou]
        self.dir_offset, self.dir_limit_offset, self.num_dir_bins = dir_offset, dir_limit_offset, num_dir_bins
        self.cls_weight, self.loc_weight, self.dir_weight = cls_weight, loc_weight, dir_weight
        self.code_weights = list(code_weights) if code_weights is not None else [1.0] * self.coder.code_size
        if len(self.code_weights) != self.coder.code_size:
            raise ValueError(f"anchor head: code_weights has {len(self.code_weights)} entries, "
                             f"the coder has {self.coder.code_size} codes")
        self.focal_alpha, self.focal_gamma, self.beta = focal_alpha, focal_gamma, smooth_l1_beta

        anchors_hwa, anchor_spec = generate_anchors(grid, self.specs)
        self.num_anchors_per_location = anchors_hwa.shape[2]
        # Buffers, not parameters, and not in the state dict: they follow from the config.
        self.register_buffer("anchors", anchors_hwa.reshape(-1, 7), persistent=False)
        n_loc = grid.height * grid.width
        self.register_buffer("anchor_class", anchor_spec.repeat(n_loc), persistent=False)
        matched = torch.tensor([s.matched_threshold for s in self.specs])[anchor_spec]
        unmatched = torch.tensor([s.unmatched_threshold for s in self.specs])[anchor_spec]
        self.register_buffer("matched", matched.repeat(n_loc), persistent=False)
        self.register_buffer("unmatched", unmatched.repeat(n_loc), persistent=False)
        # Constant per anchor: cached, not recomputed at every target assignment.
        self.register_buffer("anchor_footprints", anchor_targets.aligned_footprints(self.anchors), persistent=False)

        A = self.num_anchors_per_location
        self.conv_cls = nn.Conv2d(in_channels, A * self.num_class, kernel_size=1)
        self.conv_box = nn.Conv2d(in_channels, A * self.coder.code_size, kernel_size=1)
        self.conv_dir_cls = nn.Conv2d(in_channels, A * num_dir_bins, kernel_size=1) if num_dir_bins > 0 else None
        self._init_weights()

    @staticmethod
    def _select_specs(anchors: Sequence[Any], class_names: list[str]) -> list[AnchorSpec]:
        by_name = {str(cfg["class_name"]): cfg for cfg in anchors}
        missing = [c for c in class_names if c not in by_name]
        if missing:
            raise ValueError(f"anchor head: no anchors configured for classes {missing} "
                             f"(model.head.anchors has {sorted(by_name)})")
        return [AnchorSpec.from_config(by_name[c]) for c in class_names]

    def _init_weights(self) -> None:
        # OpenPCDet's init: prior probability 0.01 for every class, near-zero residuals.
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - 0.01) / 0.01))
        nn.init.normal_(self.conv_box.weight, mean=0.0, std=0.001)

    def forward(self, features: Tensor) -> AnchorHeadOutput:
        """(B, C_in, H, W) BEV features -> raw maps (see :class:`AnchorHeadOutput`)."""
        self.check_grid(features)
        if features.device.type == "cpu" and features.is_contiguous(memory_format=torch.channels_last) \
                and not features.is_contiguous():
            return self._forward_channels_last(features)
        dir_map = self.conv_dir_cls(features) if self.conv_dir_cls is not None else None
        return AnchorHeadOutput(self.conv_cls(features), self.conv_box(features), dir_map)

    def _forward_channels_last(self, features: Tensor) -> AnchorHeadOutput:
        """The three 1x1 convolutions as one GEMM over the channels of an NHWC tensor, the same
        maps (as NCHW views of NHWC storage). Why: for a 1x1 convolution on one thread with a
        batch under 16, ATen takes its THNN kernel (``use_mkldnn`` in ``Convolution.cpp``): 81 of
        580 ms of self CPU time in a profile of four steps of a one-thread DDP rank of SECOND-lite.
        The GEMM costs most of that as well; the step gains about 2 %
        (``results/benchmarks/train_speed.md``, 2026-12-24)."""
        convs = [c for c in (self.conv_cls, self.conv_box, self.conv_dir_cls) if c is not None]
        weight = torch.cat([c.weight.reshape(c.out_channels, -1) for c in convs])
        bias = torch.cat([c.bias for c in convs])
        out = F.linear(features.permute(0, 2, 3, 1), weight, bias)       # (B, H, W, sum of C_out)
        maps = [m.permute(0, 3, 1, 2) for m in out.split([c.out_channels for c in convs], dim=-1)]
        return AnchorHeadOutput(maps[0], maps[1], maps[2] if self.conv_dir_cls is not None else None)

    @staticmethod
    def openpcdet_layout(output: AnchorHeadOutput) -> tuple[Tensor, Tensor, Tensor | None]:
        """The maps as OpenPCDet's ``forward_ret_dict`` holds them: (B, H, W, A*C), (B, H, W, A*7),
        (B, H, W, A*2)."""
        def nhwc(t: Tensor | None) -> Tensor | None:
            return None if t is None else t.permute(0, 2, 3, 1).contiguous()
        return nhwc(output.cls), nhwc(output.box), nhwc(output.dir)

    def _flat(self, output: AnchorHeadOutput) -> tuple[Tensor, Tensor, Tensor | None]:
        """Per-anchor views: (B, N, C), (B, N, code_size), (B, N, bins) with N = H * W * A."""
        cls, box, dir_map = self.openpcdet_layout(output)
        B = cls.shape[0]
        cls = cls.view(B, -1, self.num_class)
        box = box.view(B, -1, self.coder.code_size)
        dir_map = dir_map.view(B, -1, self.num_dir_bins) if dir_map is not None else None
        return cls, box, dir_map

    batch_targets: bool = False  # True: the whole batch in one dense pass (train.speed.batch_targets; slower)
    dense_box_loss: bool = False  # True: box and direction losses over every anchor (the code until 2026-12-23; slower)

    @torch.no_grad()
    def assign_targets(self, gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor],
                       device: torch.device | None = None) -> AnchorTargets:
        """Assign every frame's anchors (:func:`models.heads.anchor_targets.assign_targets`; with
        the nearest-BEV IoU each box's grid window only, ``assign_targets_local``, or with
        ``batch_targets`` the whole batch in one dense pass: the same targets either way)."""
        if self.batch_targets and self.iou_fn is anchor_targets.nearest_bev_iou:
            t = anchor_targets.assign_targets_batch(
                self.anchors, self.anchor_class, self.matched, self.unmatched,
                [b.to(self.anchors) for b in gt_boxes], [lb.to(self.anchors.device).long() for lb in gt_labels],
                self.coder, self.anchor_footprints)
            return AnchorTargets(t.labels, t.reg_targets)
        if self.iou_fn is anchor_targets.nearest_bev_iou:
            per_frame = [anchor_targets.assign_targets_local(
                self.anchors, self.anchor_class, self.matched, self.unmatched, b.to(self.anchors),
                lb.to(self.anchors.device).long(), self.coder, (self.grid.height, self.grid.width),
                self.anchor_footprints) for b, lb in zip(gt_boxes, gt_labels)]
        else:
            per_frame = [anchor_targets.assign_targets(
                self.anchors, self.anchor_class, self.matched, self.unmatched, b.to(self.anchors),
                lb.to(self.anchors.device).long(), self.coder, self.iou_fn) for b, lb in zip(gt_boxes, gt_labels)]
        return AnchorTargets(torch.stack([t.labels for t in per_frame]), torch.stack([t.reg_targets for t in per_frame]))

    def loss(self, output: AnchorHeadOutput, gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor]) -> dict[str, Tensor]:
        """Focal + smooth-L1 (+ direction) losses of a batch, OpenPCDet's normalisation.

        Returns 'loss' (total), 'loss_cls', 'loss_loc', 'loss_dir' (0 without direction bins),
        'num_pos' (mean positive anchors a frame, for logging).
        """
        cls, box, dir_logits = self._flat(output)
        labels, reg_targets = self.assign_targets(gt_boxes, gt_labels)
        B = cls.shape[0]
        pos = labels > 0
        pos_norm = pos.sum(1, keepdim=True).to(cls.dtype).clamp(min=1.0)       # (B, 1)
        cls_w = ((labels >= 0).to(cls.dtype)) / pos_norm                       # ignored anchors weigh 0
        reg_w = pos.to(cls.dtype) / pos_norm
        one_hot = F.one_hot(labels.clamp(min=0), self.num_class + 1)[..., 1:].to(cls.dtype)
        loss_cls = (sigmoid_focal_loss(cls, one_hot, self.focal_alpha, self.focal_gamma)
                    * cls_w[..., None]).sum() / B * self.cls_weight
        loss_loc, loss_dir = self._box_and_dir_losses(box, dir_logits, reg_targets, reg_w, pos)
        return {"loss": loss_cls + loss_loc + loss_dir, "loss_cls": loss_cls, "loss_loc": loss_loc,
                "loss_dir": loss_dir, "num_pos": pos.sum().to(cls.dtype).detach() / B}

    def _box_and_dir_losses(self, box: Tensor, dir_logits: Tensor | None, reg_targets: Tensor, reg_w: Tensor,
                            pos: Tensor) -> tuple[Tensor, Tensor]:
        """Smooth-L1 box loss and direction loss of a batch: box, reg_targets (B, N, code_size),
        dir_logits (B, N, bins), reg_w (B, N) (0 off the positives), pos (B, N) bool."""
        B = box.shape[0]
        if self.dense_box_loss:
            frame, anchor = slice(None), slice(None)
            w, tgt, anchor_yaw = reg_w, reg_targets, self.anchors[None, :, 6]
        else:
            # reg_w is 0 off the positive anchors (as in OpenPCDet), so computing on those rows
            # alone gives the same loss and gradients at ~1/1000 of the elements (a few hundred
            # of SECOND-lite's 4 x 52,800).
            frame, anchor = pos.nonzero(as_tuple=True)
            w, tgt, anchor_yaw = reg_w[frame, anchor], reg_targets[frame, anchor], self.anchors[anchor, 6]
        box_sin, tgt_sin = add_sin_difference(box[frame, anchor], tgt)
        loss_loc = weighted_smooth_l1(box_sin, tgt_sin, w, self.code_weights, self.beta).sum() / B * self.loc_weight
        if dir_logits is None:
            return loss_loc, box.new_zeros(())
        dir_t = direction_target(tgt[..., 6] + anchor_yaw, self.dir_offset, self.num_dir_bins)
        return loss_loc, weighted_cross_entropy(dir_logits[frame, anchor], dir_t, w).sum() / B * self.dir_weight

    @torch.no_grad()
    def decode(self, output: AnchorHeadOutput, top_k: int) -> list[Detections]:
        """The ``top_k`` anchors of each frame by best class score, decoded to LiDAR boxes.

        Scores are sigmoid probabilities of the best class; yaw is put in the half-turn the
        direction classifier picks, then wrapped to [-pi, pi).
        """
        cls, box, dir_logits = self._flat(output)
        best, label = torch.sigmoid(cls).max(dim=-1)                            # (B, N)
        k = min(top_k, best.shape[1])
        scores, idx = best.topk(k, dim=1)
        out = []
        for b in range(cls.shape[0]):
            i = idx[b]
            boxes = self.coder.decode(box[b, i], self.anchors[i])
            if dir_logits is not None:
                dirs = dir_logits[b, i].argmax(dim=-1)
                boxes[:, 6] = apply_direction(boxes[:, 6], dirs, self.dir_offset, self.dir_limit_offset,
                                              self.num_dir_bins)
            boxes[:, 6] = limit_period(boxes[:, 6])
            out.append(Detections(boxes, scores[b], label[b, i]))
        return out
