"""Box conventions: the one place that says what a 3D box is.

LiDAR frame (KITTI Velodyne): x forward, y left, z up, metres.
A LiDAR box is a row ``(x, y, z, l, w, h, yaw)``:

* ``(x, y, z)`` is the box's *geometric centre* (not its bottom);
* ``l`` runs along the heading, ``w`` across it, ``h`` along +z;
* ``yaw`` is the heading, a rotation about +z measured from +x towards +y.

KITTI camera labels use the rectified camera frame (x right, y down, z forward), dimensions
``(h, w, l)``, the *bottom centre* as location and ``rotation_y`` about the camera's +y axis.
:mod:`bench.geometry.calib` converts between the two exactly through the frame's calibration;
the heading relation ``yaw = -rotation_y - pi/2`` is OpenPCDet's and mmdetection3d's, so
checkpoints trained there read our boxes the same way.

All functions take ``torch.Tensor`` s, are batched over leading dimensions and run on any device.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

BOX_DIM = 7
"""Columns of a LiDAR box: x, y, z, l, w, h, yaw."""

# Unit-cube corner signs, in the order OpenPCDet uses: bottom face counter-clockwise seen
# from above starting at front-left (+x, +y), then the top face in the same order.
_CORNER_SIGNS = torch.tensor(
    [[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
     [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]], dtype=torch.float32) * 0.5


def limit_period(angle: Tensor, offset: float = 0.5, period: float = 2 * math.pi) -> Tensor:
    """Wrap ``angle`` into ``[-offset * period, (1 - offset) * period)``."""
    return angle - torch.floor(angle / period + offset) * period


def rotate_z(points: Tensor, yaw: Tensor) -> Tensor:
    """Rotate ``points`` (..., K, 3+) about +z by ``yaw`` (...,); extra columns pass through."""
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    x, y = points[..., 0], points[..., 1]
    # clone + column writes: half the time of stack + cat on a 120k-point cloud; autograd-safe.
    out = points.clone()
    out[..., 0] = x * c - y * s
    out[..., 1] = x * s + y * c
    return out


def box_corners(boxes: Tensor) -> Tensor:
    """Corners of LiDAR boxes (..., 7) -> (..., 8, 3), order as in ``_CORNER_SIGNS``."""
    signs = _CORNER_SIGNS.to(boxes)
    local = boxes[..., None, 3:6] * signs
    return rotate_z(local, boxes[..., 6]) + boxes[..., None, 0:3]


def bev_corners(boxes: Tensor) -> Tensor:
    """Bird's-eye-view corners of boxes (..., 7) (or (..., 5) as x, y, l, w, yaw) -> (..., 4, 2),
    counter-clockwise seen from above."""
    if boxes.shape[-1] == BOX_DIM:
        boxes = boxes[..., [0, 1, 3, 4, 6]]
    signs = boxes.new_tensor([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
    local = boxes[..., None, 2:4] * signs
    c, s = torch.cos(boxes[..., 4])[..., None], torch.sin(boxes[..., 4])[..., None]
    x = local[..., 0] * c - local[..., 1] * s + boxes[..., None, 0]
    y = local[..., 0] * s + local[..., 1] * c + boxes[..., None, 1]
    return torch.stack([x, y], dim=-1)


def points_in_boxes(points: Tensor, boxes: Tensor) -> Tensor:
    """Which points lie inside which boxes.

    Args:
        points: (N, 3+) LiDAR-frame points; only x, y, z are read.
        boxes: (M, 7) LiDAR boxes.
    Returns:
        (N, M) bool mask; a point on a face counts as inside.

    Two phases, both vectorized: an axis-aligned bound of each box (only (N, M) *bool*
    comparisons) picks the candidate pairs, and the exact test in each box's frame runs on those
    pairs only. On a 120k-point scan with 20 boxes this is ~10x faster than the exact test on
    all pairs, which builds several (N, M) float temporaries.
    """
    n, m = points.shape[0], boxes.shape[0]
    out = torch.zeros((n, m), dtype=torch.bool, device=points.device)
    if n == 0 or m == 0:
        return out
    boxes = boxes.to(points.dtype)
    c, s = torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])
    half = boxes[:, 3:6] * 0.5
    # Half extents of the axis-aligned bound, widened a little so rounding never drops a pair
    # the exact test would keep.
    ext = torch.stack([half[:, 0] * c.abs() + half[:, 1] * s.abs(), half[:, 0] * s.abs() + half[:, 1] * c.abs(),
                       half[:, 2]], dim=1) * (1 + 1e-5) + 1e-5
    lo, hi = boxes[:, :3] - ext, boxes[:, :3] + ext
    cand = torch.ones((n, m), dtype=torch.bool, device=points.device)
    for d in range(3):  # three axes, each an (N, M) bool comparison
        col = points[:, d, None]
        cand &= (col >= lo[:, d]) & (col <= hi[:, d])
    pi, bi = cand.nonzero(as_tuple=True)
    local = points[pi, :3] - boxes[bi, :3]
    lx = local[:, 0] * c[bi] + local[:, 1] * s[bi]               # rotate by -yaw
    ly = -local[:, 0] * s[bi] + local[:, 1] * c[bi]
    hb = half[bi]
    out[pi, bi] = (lx.abs() <= hb[:, 0]) & (ly.abs() <= hb[:, 1]) & (local[:, 2].abs() <= hb[:, 2])
    return out


def flip_y(boxes: Tensor) -> Tensor:
    """Mirror boxes (..., 7) across the x-z plane (y -> -y), as the global flip augmentation does."""
    out = boxes.clone()
    out[..., 1] = -out[..., 1]
    out[..., 6] = -out[..., 6]
    return out
