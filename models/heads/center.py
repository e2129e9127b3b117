"""Center head: CenterPoint (Yin et al. 2021) as OpenPCDet's ``CenterHead`` with one class group.

A shared 3x3 conv, then one small conv branch per output (OpenPCDet's ``SeparateHead``):

* ``hm``       C channels, per-class centre heatmap logits,
* ``center``   2 channels, sub-cell offset of the centre (cells, in [0, 1)),
* ``center_z`` 1 channel, centre z (metres, LiDAR frame),
* ``dim``      3 channels, log(l, w, h),
* ``rot``      2 channels, (cos yaw, sin yaw).

Targets: a Gaussian per object on its class's heatmap, radius CenterPoint's ``gaussian_radius``
(min_overlap 0.1, at least ``min_radius`` cells); regression at the cell holding the centre.
Losses: CenterNet focal loss on the heatmap, L1 on the 8 regression codes.
Decode: sigmoid heatmap, 3x3 max-pool peaks, top-k over classes and cells.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.heads.base import DenseHead
from models.heads.coders import CenterCoder
from models.heads.losses import centernet_focal_loss, masked_l1
from models.types import BEVGrid, Detections

_BRANCHES = (("center", 2), ("center_z", 1), ("dim", 3), ("rot", 2))


class CenterHeadOutput(NamedTuple):
    """Raw maps of the center head, each (B, k, H, W): heatmap logits (k = C), offset (2),
    z (1), log size (3), (cos, sin) yaw (2)."""

    heatmap: Tensor
    center: Tensor
    center_z: Tensor
    dim: Tensor
    rot: Tensor

    def codes(self) -> Tensor:
        """(B, 8, H, W) regression maps in :class:`~models.heads.coders.CenterCoder` order."""
        return torch.cat([self.center, self.center_z, self.dim, self.rot], dim=1)


def gaussian_radius(size_x: Tensor, size_y: Tensor, min_overlap: float = 0.1) -> Tensor:
    """CenterPoint's Gaussian radius (cells) of boxes ``size_x`` x ``size_y`` (cells), (M,) -> (M,).

    The smallest of CornerNet's three corner-shift cases, kept exactly as CenterPoint and
    OpenPCDet compute it (including its ``(b + sqrt) / 2`` form) so heatmaps match theirs.
    """
    h, w = size_x, size_y
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt(b1 ** 2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + torch.sqrt(b2 ** 2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (h + w)
    c3 = (min_overlap - 1) * w * h
    r3 = (b3 + torch.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return torch.minimum(torch.minimum(r1, r2), r3)


def draw_heatmaps(num_classes: int, height: int, width: int, row: Tensor, col: Tensor, labels: Tensor,
                  radius: Tensor) -> Tensor:
    """Gaussian heatmaps of M objects, element-wise max where they overlap.

    Args:
        row, col: (M,) int64 centre cells; labels: (M,) class index; radius: (M,) int64 cells.
    Returns:
        (C, H, W) heatmap; the value at ``(label, row, col)`` is exactly 1; sigma = (2r + 1) / 6.
    """
    heat = torch.zeros(num_classes * height * width, dtype=torch.float32, device=row.device)
    if row.numel() == 0:
        return heat.view(num_classes, height, width)
    r_max = int(radius.max())
    offs = torch.arange(-r_max, r_max + 1, device=row.device)
    dy, dx = torch.meshgrid(offs, offs, indexing="ij")
    dy, dx = dy.reshape(1, -1), dx.reshape(1, -1)                               # (1, K)
    r = radius[:, None]
    sigma = (2 * r + 1).float() / 6
    value = torch.exp(-(dx * dx + dy * dy).float() / (2 * sigma * sigma))      # (M, K)
    rr, cc = row[:, None] + dy, col[:, None] + dx
    keep = (dx.abs() <= r) & (dy.abs() <= r) & (rr >= 0) & (rr < height) & (cc >= 0) & (cc < width)
    flat = (labels[:, None] * height + rr) * width + cc
    heat.scatter_reduce_(0, flat[keep], value[keep], reduce="amax", include_self=True)
    return heat.view(num_classes, height, width)


def _branch(channels: int, out_channels: int, num_conv: int, head_bias: float | None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for _ in range(num_conv - 1):
        layers += [nn.Conv2d(channels, channels, 3, padding=1, bias=True), nn.BatchNorm2d(channels), nn.ReLU()]
    layers.append(nn.Conv2d(channels, out_channels, 3, padding=1, bias=True))
    seq = nn.Sequential(*layers)
    if head_bias is not None:
        nn.init.constant_(seq[-1].bias, head_bias)
    else:
        for m in seq.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight)
                nn.init.zeros_(m.bias)
    return seq


class CenterTargets(NamedTuple):
    """Targets of a batch: ``heatmap`` (B, C, H, W) Gaussians, and for the M objects inside the
    grid their ``frame``, ``row``, ``col`` (M,) and regression ``code`` (M, 8)."""

    heatmap: Tensor
    frame: Tensor
    row: Tensor
    col: Tensor
    code: Tensor


class CenterHead(DenseHead):
    """CenterPoint head with one shared set of per-class heatmaps.

    Args:
        in_channels, grid, class_names: from the detector.
        shared_channels: channels of the shared 3x3 conv (OpenPCDet: 64).
        num_conv: convs per branch, the last one the output (OpenPCDet: 2).
        gaussian_overlap, min_radius: heatmap Gaussian radius (CenterPoint: 0.1, 2).
        cls_weight, loc_weight, code_weights: loss weights (8 codes: dx, dy, z, log l, w, h, cos, sin).
        peak_kernel: max-pool window of peak extraction in decode (1 disables it).
        center_limit_range: (x0, y0, z0, x1, y1, z1): decode drops boxes whose centre lies outside
            (OpenPCDet's ``POST_CENTER_LIMIT_RANGE``); None keeps every peak.
    """

    def __init__(self, in_channels: int, grid: BEVGrid, class_names: Sequence[str], shared_channels: int = 64,
                 num_conv: int = 2, gaussian_overlap: float = 0.1, min_radius: int = 2, cls_weight: float = 1.0,
                 loc_weight: float = 2.0, code_weights: Sequence[float] | None = None, peak_kernel: int = 3,
                 center_limit_range: Sequence[float] | None = None) -> None:
        super().__init__(grid, class_names)
        self.coder = CenterCoder(grid)
        self.gaussian_overlap, self.min_radius = gaussian_overlap, min_radius
        self.cls_weight, self.loc_weight = cls_weight, loc_weight
        self.code_weights = list(code_weights) if code_weights is not None else [1.0] * CenterCoder.code_size
        if len(self.code_weights) != CenterCoder.code_size:
            raise ValueError(f"center head: code_weights needs {CenterCoder.code_size} entries, "
                             f"got {len(self.code_weights)}")
        if peak_kernel < 1 or peak_kernel % 2 == 0:
            raise ValueError(f"center head: peak_kernel must be odd and >= 1, got {peak_kernel}")
        self.peak_kernel = peak_kernel
        if center_limit_range is not None and len(center_limit_range) != 6:
            raise ValueError(f"center head: center_limit_range needs 6 numbers, got {list(center_limit_range)}")
        self.center_limit_range = None if center_limit_range is None else [float(v) for v in center_limit_range]
        self.shared_conv = nn.Sequential(nn.Conv2d(in_channels, shared_channels, 3, padding=1, bias=True),
                                         nn.BatchNorm2d(shared_channels), nn.ReLU())
        # -2.19 = logit of 0.1: CenterPoint's heatmap prior.
        self.hm = _branch(shared_channels, self.num_class, num_conv, head_bias=-2.19)
        for name, ch in _BRANCHES:
            self.add_module(name, _branch(shared_channels, ch, num_conv, head_bias=None))

    def forward(self, features: Tensor) -> CenterHeadOutput:
        """(B, C_in, H, W) -> :class:`CenterHeadOutput`."""
        self.check_grid(features)
        x = self.shared_conv(features)
        return CenterHeadOutput(self.hm(x), *(getattr(self, n)(x) for n, _ in _BRANCHES))

    def assign_frame(self, boxes: Tensor, labels: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Targets of one frame.

        Boxes whose centre lies outside the grid get no target (OpenPCDet clamps them to the
        border, which would regress a wrong offset); the data pipeline normally drops them first.

        Returns:
            heatmap (C, H, W), row (M',), col (M',), code (M', 8) of the M' boxes inside.
        """
        g = self.grid
        enc = self.coder.encode(boxes)
        keep = enc.inside & (boxes[:, 3] > 0) & (boxes[:, 4] > 0)
        row, col, code, lab = enc.row[keep], enc.col[keep], enc.code[keep], labels[keep]
        radius = gaussian_radius(boxes[keep, 3] / g.cell_x, boxes[keep, 4] / g.cell_y, self.gaussian_overlap)
        radius = radius.int().clamp(min=self.min_radius).long()
        heat = draw_heatmaps(self.num_class, g.height, g.width, row, col, lab, radius)
        return heat, row, col, code

    @torch.no_grad()
    def assign_targets(self, gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor],
                       device: torch.device) -> CenterTargets:
        """Every frame's targets (:meth:`assign_frame`; a loop over frames, not boxes), stacked."""
        heats, rows, cols, codes, frames = [], [], [], [], []
        for b, (boxes, labels) in enumerate(zip(gt_boxes, gt_labels)):
            h, r, c, code = self.assign_frame(boxes.to(device, torch.float32), labels.to(device).long())
            heats.append(h), rows.append(r), cols.append(c), codes.append(code)
            frames.append(torch.full_like(r, b))
        return CenterTargets(torch.stack(heats), torch.cat(frames), torch.cat(rows), torch.cat(cols),
                             torch.cat(codes))

    def loss(self, output: CenterHeadOutput, gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor]) -> dict[str, Tensor]:
        """'loss' = cls_weight * focal(heatmap) + loc_weight * sum_k w_k L1_k; also 'loss_hm',
        'loss_loc' and 'num_pos' (objects a frame)."""
        B = output.heatmap.shape[0]
        heat, f, r, c, code = self.assign_targets(gt_boxes, gt_labels, output.heatmap.device)
        prob = torch.sigmoid(output.heatmap).clamp(1e-4, 1 - 1e-4)
        loss_hm = centernet_focal_loss(prob, heat) * self.cls_weight
        pred = output.codes()[f, :, r, c]                                          # (M, 8)
        per_code = masked_l1(pred, code, code.shape[0])
        loss_loc = (per_code * per_code.new_tensor(self.code_weights)).sum() * self.loc_weight
        return {"loss": loss_hm + loss_loc, "loss_hm": loss_hm, "loss_loc": loss_loc,
                "num_pos": heat.new_tensor(code.shape[0] / B)}

    @torch.no_grad()
    def decode(self, output: CenterHeadOutput, top_k: int) -> list[Detections]:
        """The ``top_k`` heatmap peaks of each frame (over all classes) decoded to LiDAR boxes
        (fewer where ``center_limit_range`` drops some)."""
        heat = torch.sigmoid(output.heatmap)
        B, C, H, W = heat.shape
        if self.peak_kernel > 1:
            hmax = F.max_pool2d(heat, self.peak_kernel, stride=1, padding=self.peak_kernel // 2)
            heat = heat * (hmax == heat)
        # reshape, not view: in training the map may be channels-last (train.speed.channels_last).
        scores, idx = heat.reshape(B, -1).topk(min(top_k, C * H * W), dim=1)
        label, cell = idx // (H * W), idx % (H * W)
        row, col = cell // W, cell % W
        codes = output.codes().flatten(2)                                           # (B, 8, H*W)
        picked = codes.gather(2, cell[:, None, :].expand(-1, codes.shape[1], -1)).transpose(1, 2)
        boxes = self.coder.decode(row, col, picked)
        if self.center_limit_range is None:
            return [Detections(boxes[b], scores[b], label[b]) for b in range(B)]
        lo, hi = boxes.new_tensor(self.center_limit_range[:3]), boxes.new_tensor(self.center_limit_range[3:])
        keep = ((boxes[..., :3] >= lo) & (boxes[..., :3] <= hi)).all(-1)             # (B, k)
        return [Detections(boxes[b][keep[b]], scores[b][keep[b]], label[b][keep[b]]) for b in range(B)]
