"""Box coders and direction helpers: the one home for how heads encode boxes.

* :class:`ResidualCoder` - the anchor residual code of SECOND/PointPillars (OpenPCDet's
  ``ResidualCoder``): centre offsets over the anchor's BEV diagonal (z over its height),
  log size ratios, yaw difference (or cos/sin differences).
* :func:`direction_target` / :func:`apply_direction` - the direction classifier that resolves the
  pi ambiguity the sin(a - b) regression loss leaves (OpenPCDet's ``get_direction_target`` and
  the ``DIR_OFFSET`` / ``DIR_LIMIT_OFFSET`` decode).
* :class:`CenterCoder` - CenterPoint's per-cell code: sub-cell offset, absolute z, log size,
  (cos, sin) of yaw.

Boxes are LiDAR boxes ``(x, y, z, l, w, h, yaw)`` (:mod:`bench.geometry.boxes`).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from bench.geometry.boxes import limit_period
from models.types import BEVGrid


class ResidualCoder:
    """Anchor residual coder with diagonal normalisation.

    ``encode(boxes, anchors)`` and ``decode(codes, anchors)`` take (..., 7) tensors that broadcast.
    Code: ``((xg-xa)/d, (yg-ya)/d, (zg-za)/ha, log(lg/la), log(wg/wa), log(hg/ha), yg-ya)`` with
    ``d = sqrt(la^2 + wa^2)``; with ``encode_angle_by_sincos`` the last entry is replaced by
    ``(cos yg - cos ya, sin yg - sin ya)`` (code size 8).
    """

    def __init__(self, encode_angle_by_sincos: bool = False) -> None:
        self.encode_angle_by_sincos = encode_angle_by_sincos
        self.code_size = 8 if encode_angle_by_sincos else 7

    def encode(self, boxes: Tensor, anchors: Tensor) -> Tensor:
        """(..., 7) ground-truth boxes against (..., 7) anchors -> (..., code_size) codes."""
        anchors_size = anchors[..., 3:6].clamp(min=1e-5)
        boxes_size = boxes[..., 3:6].clamp(min=1e-5)
        diagonal = torch.sqrt(anchors_size[..., 0] ** 2 + anchors_size[..., 1] ** 2)
        xt = (boxes[..., 0] - anchors[..., 0]) / diagonal
        yt = (boxes[..., 1] - anchors[..., 1]) / diagonal
        zt = (boxes[..., 2] - anchors[..., 2]) / anchors_size[..., 2]
        size_t = torch.log(boxes_size / anchors_size)
        if self.encode_angle_by_sincos:
            rot = [torch.cos(boxes[..., 6]) - torch.cos(anchors[..., 6]),
                   torch.sin(boxes[..., 6]) - torch.sin(anchors[..., 6])]
        else:
            rot = [boxes[..., 6] - anchors[..., 6]]
        return torch.stack([xt, yt, zt, *size_t.unbind(-1), *rot], dim=-1)

    def decode(self, codes: Tensor, anchors: Tensor) -> Tensor:
        """(..., code_size) codes on (..., 7) anchors -> (..., 7) boxes."""
        diagonal = torch.sqrt(anchors[..., 3] ** 2 + anchors[..., 4] ** 2)
        x = codes[..., 0] * diagonal + anchors[..., 0]
        y = codes[..., 1] * diagonal + anchors[..., 1]
        z = codes[..., 2] * anchors[..., 5] + anchors[..., 2]
        size = torch.exp(codes[..., 3:6]) * anchors[..., 3:6]
        if self.encode_angle_by_sincos:
            yaw = torch.atan2(codes[..., 7] + torch.sin(anchors[..., 6]), codes[..., 6] + torch.cos(anchors[..., 6]))
        else:
            yaw = codes[..., 6] + anchors[..., 6]
        return torch.cat([torch.stack([x, y, z], -1), size, yaw[..., None]], dim=-1)


def add_sin_difference(pred: Tensor, target: Tensor, dim: int = 6) -> tuple[Tensor, Tensor]:
    """Replace the yaw code of both by ``sin(p) cos(t)`` and ``cos(p) sin(t)``.

    Their difference is ``sin(p - t)``, so the regression loss ignores a flip by pi (the
    direction classifier settles that) - the SECOND trick OpenPCDet's anchor head uses.
    """
    p, t = pred[..., dim:dim + 1], target[..., dim:dim + 1]
    p_new = torch.sin(p) * torch.cos(t)
    t_new = torch.cos(p) * torch.sin(t)
    pred = torch.cat([pred[..., :dim], p_new, pred[..., dim + 1:]], dim=-1)
    target = torch.cat([target[..., :dim], t_new, target[..., dim + 1:]], dim=-1)
    return pred, target


def direction_target(yaw: Tensor, dir_offset: float, num_bins: int = 2) -> Tensor:
    """Direction bin of each yaw (...,) -> (...,) int64 in 0..num_bins-1.

    ``floor(limit_period(yaw - dir_offset, 0, 2 pi) / (2 pi / num_bins))``.
    """
    rot = limit_period(yaw - dir_offset, 0.0, 2 * math.pi)
    bins = torch.floor(rot / (2 * math.pi / num_bins)).long()
    return bins.clamp(0, num_bins - 1)


def apply_direction(yaw: Tensor, dir_labels: Tensor, dir_offset: float, dir_limit_offset: float,
                    num_bins: int = 2) -> Tensor:
    """Move a regressed yaw (...,) into the half-turn (for 2 bins) its direction bin names.

    ``limit_period(yaw - dir_offset, dir_limit_offset, P) + dir_offset + P * label`` with
    ``P = 2 pi / num_bins``, as OpenPCDet's ``generate_predicted_boxes``.
    """
    period = 2 * math.pi / num_bins
    rot = limit_period(yaw - dir_offset, dir_limit_offset, period)
    return rot + dir_offset + period * dir_labels.to(yaw.dtype)


class CenterCode(NamedTuple):
    """CenterPoint targets of M boxes on a BEV grid.

    row, col: (M,) int64 cell holding each centre.
    code:     (M, 8) float: (dx, dy) in cells in [0, 1), z, log l, log w, log h, cos yaw, sin yaw.
    inside:   (M,) bool, centre lies inside the grid (others get no target).
    """

    row: Tensor
    col: Tensor
    code: Tensor
    inside: Tensor


class CenterCoder:
    """CenterPoint's box code on a BEV grid (OpenPCDet's ``CenterHead`` targets).

    The centre's continuous cell coordinate is ``u = (x - x_min) / cell_x`` (``v`` alike); the
    box is assigned to cell ``(floor(v), floor(u))`` and regresses ``(u - floor u, v - floor v)``.
    """

    code_size = 8

    def __init__(self, grid: BEVGrid) -> None:
        self.grid = grid

    def encode(self, boxes: Tensor) -> CenterCode:
        """(M, 7) LiDAR boxes -> :class:`CenterCode`."""
        g = self.grid
        u = (boxes[:, 0] - g.x_min) / g.cell_x
        v = (boxes[:, 1] - g.y_min) / g.cell_y
        col, row = torch.floor(u), torch.floor(v)
        inside = (col >= 0) & (col < g.width) & (row >= 0) & (row < g.height)
        code = torch.cat([torch.stack([u - col, v - row, boxes[:, 2]], -1),
                          torch.log(boxes[:, 3:6].clamp(min=1e-5)),
                          torch.stack([torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])], -1)], dim=-1)
        return CenterCode(row.long(), col.long(), code, inside)

    def decode(self, row: Tensor, col: Tensor, code: Tensor) -> Tensor:
        """Cells (...,) and their codes (..., 8) (log sizes, unnormalised cos/sin) -> (..., 7) boxes."""
        g = self.grid
        x = (col.to(code.dtype) + code[..., 0]) * g.cell_x + g.x_min
        y = (row.to(code.dtype) + code[..., 1]) * g.cell_y + g.y_min
        yaw = torch.atan2(code[..., 7], code[..., 6])
        return torch.cat([torch.stack([x, y, code[..., 2]], -1), torch.exp(code[..., 3:6]), yaw[..., None]], -1)
