"""The second stage: the contract of a RoI head, and PV-RCNN's RoI-grid head.

A RoI head reads one feature vector per RoI and says, for each, how confident it is and how to
move the box. The detector drives it (OpenPCDet's ``pv_rcnn_plusplus.py`` order)::

    rois = proposal_layer(first_stage.decode(...))                  # RoIs (B, R)
    if training:
        targets = roi_head.assign_targets(rois, gt_boxes, gt_labels)  # samples S RoIs per frame
        rois = targets.rois
    features = pool(rois)                                           # the detector's business
    output = roi_head(features)
    losses = roi_head.loss(output, targets)                         # training
    detections = roi_head.decode(output, rois)                      # evaluation, before NMS

Box code (OpenPCDet ``roi_head_template.py``): each ground truth is moved into its RoI's
*canonical frame* -- centre at the RoI's centre, x along the RoI's heading -- its heading folded
into (-pi/2, pi/2] so a RoI pointing backwards is not asked to turn round, and encoded with the
anchor residual code (:class:`~models.heads.coders.ResidualCoder`) against the RoI's size with
zero centre and heading. Decoding keeps the RoI's heading: the decoded yaw is code + RoI yaw,
the centre is rotated back by the RoI yaw and moved to the RoI centre.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any, NamedTuple, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bench.geometry.boxes import rotate_z
from models.heads.coders import ResidualCoder
from models.heads.losses import corner_loss, weighted_smooth_l1
from models.two_stage.proposals import RoIs
from models.two_stage.roi_targets import RoITargets, RoITargetSampler
from models.types import Detections


def to_roi_frame(boxes: Tensor, rois: Tensor) -> Tensor:
    """(..., 7) LiDAR boxes -> the same boxes in the canonical frame of (..., 7) ``rois``
    (``RoIHeadTemplate.assign_targets``): centre relative to the RoI centre, rotated by minus
    the RoI yaw (taken mod 2 pi); heading relative to it, folded into [-pi/2, pi/2]."""
    roi_yaw = torch.remainder(rois[..., 6], 2 * math.pi)
    centre = rotate_z((boxes[..., None, 0:3] - rois[..., None, 0:3]), -roi_yaw)[..., 0, :]
    heading = torch.remainder(boxes[..., 6] - roi_yaw, 2 * math.pi)                 # [0, 2 pi)
    opposite = (heading > math.pi / 2) & (heading < 1.5 * math.pi)
    heading = torch.where(opposite, torch.remainder(heading + math.pi, 2 * math.pi), heading)
    heading = torch.where(heading > math.pi, heading - 2 * math.pi, heading).clamp(-math.pi / 2, math.pi / 2)
    return torch.cat([centre, boxes[..., 3:6], heading[..., None]], dim=-1)


def roi_anchors(rois: Tensor, keep_yaw: bool) -> Tensor:
    """(..., 7) RoIs with their centre set to 0 (and their yaw too unless ``keep_yaw``): the
    anchors of the canonical code (yaw 0 to encode targets, the RoI's yaw to decode)."""
    out = rois[..., :7].clone()
    out[..., 0:3] = 0
    if not keep_yaw:
        out[..., 6] = 0
    return out


class RoIHeadOutput(NamedTuple):
    """Raw outputs of a RoI head for B*R RoIs (frame-major, RoI order).

    cls: (B*R,) confidence logits (the IoU-guided score before the sigmoid).
    reg: (B*R, 7) residual box codes in each RoI's canonical frame.
    """

    cls: Tensor
    reg: Tensor


class RoIHead(nn.Module, ABC):
    """Base of the RoI heads: what a two-stage detector calls.

    Args:
        class_names: names of label indices 0..C-1 (RoIs keep the first stage's labels).
        target_sampler: the :class:`RoITargetSampler` that picks and labels training RoIs.
    """

    def __init__(self, class_names: Sequence[str], target_sampler: RoITargetSampler | None = None) -> None:
        super().__init__()
        self.class_names, self.num_class = list(class_names), len(class_names)
        self.target_sampler = target_sampler if target_sampler is not None else RoITargetSampler()

    @abstractmethod
    def forward(self, features: Tensor) -> Any:
        """Pooled RoI features (head-specific shape, B*R rows frame-major) -> raw outputs."""

    def assign_targets(self, rois: RoIs, gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor],
                       generator: torch.Generator | None = None) -> RoITargets:
        """Training RoIs and their targets: per frame (M_b, 7) boxes and (M_b,) labels. The
        detector pools features for ``result.rois``, not for the proposals it passed in."""
        return self.target_sampler(rois, gt_boxes, gt_labels, generator=generator)

    @abstractmethod
    def loss(self, output: Any, targets: RoITargets) -> dict[str, Tensor]:
        """Losses of a batch; key ``'loss'`` holds the total to back-propagate."""

    @abstractmethod
    def decode(self, output: Any, rois: RoIs) -> list[Detections]:
        """Refined boxes of each frame's valid RoIs, before the final NMS."""


def _fc_stack(in_channels: int, widths: Sequence[int], dropout: float, dropout_after: Sequence[int],
              zero_dropout_kept: bool) -> list[nn.Module]:
    """Conv1d(k=1, no bias) + BN + ReLU per width, dropout after the layers named in
    ``dropout_after`` -- the same module order (so the same state-dict indices) as OpenPCDet,
    whose shared layers add dropout only for a ratio > 0 and whose branches (``make_fc_layers``)
    for a ratio >= 0 (``zero_dropout_kept``)."""
    layers: list[nn.Module] = []
    for k, w in enumerate(widths):
        layers += [nn.Conv1d(in_channels, w, kernel_size=1, bias=False), nn.BatchNorm1d(w), nn.ReLU()]
        in_channels = w
        if k in dropout_after and (dropout > 0 or (zero_dropout_kept and dropout == 0)):
            layers.append(nn.Dropout(dropout))
    return layers


class RoIGridHead(RoIHead):
    """PV-RCNN's RoI head after RoI-grid pooling (``pcdet/models/roi_heads/pvrcnn_head.py``).

    Input: ``features`` (B*R, C, G) -- C = ``in_channels`` pooled channels at each of the
    G = ``grid_size**3`` grid points of :func:`models.two_stage.ops.roi_grid_points` (in that
    order), B*R RoIs frame-major. They are flattened channel-major to C*G values per RoI, as
    OpenPCDet's ``pooled_features.permute(0, 2, 1).view(B*R, -1, 1)``.

    Layers (PV-RCNN++ KITTI config): shared FC 256, 256 (dropout 0.3 between them), then a
    classification branch FC 256, 256 -> 1 and a regression branch FC 256, 256 -> 7 (dropout
    after the first FC of each branch, OpenPCDet's ``make_fc_layers``). Module names and order
    are OpenPCDet's (``shared_fc_layer``, ``cls_layers``, ``reg_layers``), so its state-dict keys
    carry over unchanged. Class-agnostic: one score and one box per RoI.

    Losses (``roi_head_template.py``): BCE of the sigmoid score against the ``roi_iou`` target
    over the sampled RoIs; smooth L1 (beta 1/9) of the codes on RoIs with IoU > 0.55, summed
    and divided by their count; corner loss of the decoded boxes on those RoIs, averaged.
    """

    def __init__(self, in_channels: int, class_names: Sequence[str], grid_size: int = 6,
                 shared_fc: Sequence[int] = (256, 256), cls_fc: Sequence[int] = (256, 256),
                 reg_fc: Sequence[int] = (256, 256), dropout: float = 0.3,
                 target_sampler: RoITargetSampler | None = None, cls_weight: float = 1.0, reg_weight: float = 1.0,
                 corner_weight: float = 1.0, code_weights: Sequence[float] = (1.0,) * 7) -> None:
        super().__init__(class_names, target_sampler)
        if in_channels < 1 or grid_size < 1 or not shared_fc:
            raise ValueError(f"RoIGridHead: in_channels={in_channels}, grid_size={grid_size} and shared_fc={list(shared_fc)} "
                             f"must be positive / non-empty")
        self.in_channels, self.grid_size = int(in_channels), int(grid_size)
        self.coder = ResidualCoder()
        if len(code_weights) != self.coder.code_size:
            raise ValueError(f"RoIGridHead: code_weights has {len(code_weights)} entries, the code has {self.coder.code_size}")
        self.cls_weight, self.reg_weight, self.corner_weight = float(cls_weight), float(reg_weight), float(corner_weight)
        self.register_buffer("code_weights", torch.tensor([float(w) for w in code_weights]), persistent=False)
        flat = self.in_channels * self.grid_size ** 3
        self.shared_fc_layer = nn.Sequential(*_fc_stack(flat, shared_fc, dropout, range(len(shared_fc) - 1), False))
        width = shared_fc[-1]
        self.cls_layers = nn.Sequential(*_fc_stack(width, cls_fc, dropout, (0,), True),
                                        nn.Conv1d(cls_fc[-1] if cls_fc else width, 1, kernel_size=1))
        self.reg_layers = nn.Sequential(*_fc_stack(width, reg_fc, dropout, (0,), True),
                                        nn.Conv1d(reg_fc[-1] if reg_fc else width, self.coder.code_size, kernel_size=1))
        self._init_weights()

    def _init_weights(self) -> None:
        """Xavier-normal convolutions with zero bias, the last regression layer N(0, 0.001)
        (``PVRCNNHead.init_weights('xavier')``): the first refinements are near zero."""
        for m in self.modules():
            if isinstance(m, nn.Conv1d):
                nn.init.xavier_normal_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.reg_layers[-1].weight, mean=0.0, std=0.001)

    def forward(self, features: Tensor) -> RoIHeadOutput:
        """(B*R, C, G) pooled grid features -> :class:`RoIHeadOutput`."""
        g = self.grid_size ** 3
        if features.dim() != 3 or features.shape[1:] != (self.in_channels, g):
            raise ValueError(f"RoIGridHead: features must be (B*R, {self.in_channels}, {g}), got {tuple(features.shape)}")
        x = self.shared_fc_layer(features.reshape(features.shape[0], -1, 1))
        return RoIHeadOutput(self.cls_layers(x).view(-1), self.reg_layers(x).squeeze(-1))

    # -- boxes ---------------------------------------------------------------------------------
    def encode_targets(self, targets: RoITargets) -> Tensor:
        """(B, S, 7) regression targets: matched ground truth in each RoI's canonical frame,
        residual-coded against the RoI's size."""
        rois = targets.rois.boxes
        return self.coder.encode(to_roi_frame(targets.gt_boxes, rois), roi_anchors(rois, keep_yaw=False))

    def decode_boxes(self, reg: Tensor, rois: Tensor) -> Tensor:
        """(N, 7) codes on (N, 7) RoIs -> (N, 7) LiDAR boxes (``generate_predicted_boxes``)."""
        local = self.coder.decode(reg, roi_anchors(rois, keep_yaw=True))
        centre = rotate_z(local[:, None, 0:3], rois[:, 6])[:, 0] + rois[:, 0:3]
        return torch.cat([centre, local[:, 3:]], dim=-1)

    # -- training ------------------------------------------------------------------------------
    def loss(self, output: RoIHeadOutput, targets: RoITargets) -> dict[str, Tensor]:
        """``rcnn_cls`` + ``rcnn_reg`` + ``rcnn_corner`` (each weighted) and their sum ``loss``."""
        cls_target = targets.cls_target.reshape(-1).to(output.cls)
        if output.cls.shape != cls_target.shape:
            raise ValueError(f"RoIGridHead.loss: {output.cls.shape[0]} outputs but {cls_target.shape[0]} sampled RoIs")
        cls_valid = (cls_target >= 0).to(output.cls)
        bce = F.binary_cross_entropy_with_logits(output.cls, cls_target.clamp(min=0), reduction="none")
        loss_cls = (bce * cls_valid).sum() / cls_valid.sum().clamp(min=1.0) * self.cls_weight

        fg = targets.reg_valid.reshape(-1)
        reg_target = self.encode_targets(targets).reshape(-1, self.coder.code_size).to(output.reg)
        per_code = weighted_smooth_l1(output.reg, reg_target, code_weights=self.code_weights)
        loss_reg = (per_code.sum(dim=1) * fg.to(per_code)).sum() / fg.sum().clamp(min=1) * self.reg_weight

        rois = targets.rois.boxes.reshape(-1, 7).to(output.reg)
        if fg.any():
            refined = self.decode_boxes(output.reg[fg], rois[fg])
            gt = targets.gt_boxes.reshape(-1, 7)[fg].to(refined)
            loss_corner = corner_loss(refined, gt).mean() * self.corner_weight
        else:                                     # OpenPCDet adds no corner term without foreground
            loss_corner = output.reg.sum() * 0.0
        return {"loss": loss_cls + loss_reg + loss_corner, "rcnn_cls": loss_cls.detach(),
                "rcnn_reg": loss_reg.detach(), "rcnn_corner": loss_corner.detach()}

    # -- evaluation ----------------------------------------------------------------------------
    @torch.no_grad()
    def decode(self, output: RoIHeadOutput, rois: RoIs) -> list[Detections]:
        """Per frame: refined boxes of the valid RoIs, score sigmoid(cls), the RoI's label."""
        b, r = rois.valid.shape
        if output.cls.shape[0] != b * r:
            raise ValueError(f"RoIGridHead.decode: {output.cls.shape[0]} outputs for {b} x {r} RoIs")
        boxes = self.decode_boxes(output.reg, rois.boxes.reshape(-1, 7).to(output.reg)).view(b, r, 7)
        scores = torch.sigmoid(output.cls).view(b, r)
        return [Detections(boxes[i][v], scores[i][v], rois.labels[i][v]) for i, v in enumerate(rois.valid)]
