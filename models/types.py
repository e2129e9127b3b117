"""Typed data contracts between the detector's stages.

Stage order (OpenPCDet's topology, without its untyped ``batch_dict``):

    points ─ Voxelizer ─> Voxels ─ encoder ─> BEV features ─ backbone ─> BEV features
           ─ head ─> head output (head-specific NamedTuple) ─ head.decode ─> candidates
           ─ PostProcessor ─> FramePredictions

Frames: every box here is a LiDAR-frame box ``(x, y, z, l, w, h, yaw)`` as defined in
:mod:`bench.geometry.boxes`. BEV tensors are ``(B, C, H, W)`` with H along +y and W along +x,
row 0 at ``y_min`` and column 0 at ``x_min`` (OpenPCDet's layout).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import Tensor


class Voxels(NamedTuple):
    """A batch of voxels (pillars are voxels one cell high).

    features:   (V, P, C) float, the first ``num_points[v]`` rows of voxel v are real points
                (x, y, z, reflectance, ...), the rest zero padding.
    num_points: (V,) int64, points kept in each voxel (1 <= n <= P).
    coords:     (V, 4) int64, (batch index, z, y, x) cell indices, as spconv orders them.
    batch_size: frames in the batch.
    grid_shape: (nz, ny, nx) cells of the voxel grid.
    rulebook:   the sparse encoder's rulebook for these ``coords``, computed ahead
                (:meth:`models.detector.TrainSpeedStages.preparer`, e.g. in a loader worker), or None
                (the encoder builds its own; always None for pillars).
    """

    features: Tensor
    num_points: Tensor
    coords: Tensor
    batch_size: int
    grid_shape: tuple[int, int, int]
    rulebook: Any = None


class BEVGrid(NamedTuple):
    """Geometry of a BEV feature map: metres of the range it covers and its cell size.

    Cell (row i, column j) has its centre at
    ``(x_min + (j + 0.5) * cell_x, y_min + (i + 0.5) * cell_y)``.
    """

    x_min: float
    y_min: float
    x_max: float
    y_max: float
    cell_x: float
    cell_y: float
    width: int   # W, cells along x
    height: int  # H, cells along y

    @staticmethod
    def from_range(point_cloud_range: list[float], voxel_size: list[float], stride: int) -> "BEVGrid":
        """The grid of a feature map ``stride`` times coarser than the voxel grid."""
        x0, y0, _, x1, y1, _ = point_cloud_range
        cx, cy = voxel_size[0] * stride, voxel_size[1] * stride
        nx = round((x1 - x0) / voxel_size[0]) // stride
        ny = round((y1 - y0) / voxel_size[1]) // stride
        return BEVGrid(x0, y0, x1, y1, cx, cy, nx, ny)

    def cell_centres(self, device: torch.device | str = "cpu") -> tuple[Tensor, Tensor]:
        """(H, W) x and y of every cell centre."""
        xs = self.x_min + (torch.arange(self.width, device=device, dtype=torch.float32) + 0.5) * self.cell_x
        ys = self.y_min + (torch.arange(self.height, device=device, dtype=torch.float32) + 0.5) * self.cell_y
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")
        return xx, yy


class Detections(NamedTuple):
    """Scored boxes of one frame.

    boxes:  (K, 7) LiDAR boxes.
    scores: (K,) confidence in [0, 1].
    labels: (K,) int64 index into the detector's ``class_names``.
    """

    boxes: Tensor
    scores: Tensor
    labels: Tensor

    @staticmethod
    def empty(device: torch.device | str = "cpu") -> "Detections":
        return Detections(torch.zeros((0, 7), device=device), torch.zeros(0, device=device),
                          torch.zeros(0, dtype=torch.long, device=device))


class FramePredictions(NamedTuple):
    """What a detector says of one frame.

    detections: after score threshold, NMS and the detection cap (what is evaluated).
    candidates: the top-K candidates before NMS, sorted by score (what RoI recall reads).
    proposals:  a two-stage detector's RoIs, the first stage's boxes kept for refinement in
                their rank order (what the recall-against-RoIs study reads); None otherwise.
    """

    detections: Detections
    candidates: Detections
    proposals: Detections | None = None
