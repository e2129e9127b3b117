"""Points -> voxels (or pillars, voxels one cell high), batched, with no Python loop over points.

Semantics follow spconv's ``PointToVoxel`` (what OpenPCDet and mmdetection3d use):

* a point's cell is ``floor((p - range_min) / voxel_size)`` per axis; points whose cell falls
  outside ``[0, grid)`` are dropped (so a point exactly on the upper bound is out);
* voxels are numbered in *first-seen* order: the voxel holding the earliest input point is 0;
* a voxel keeps at most ``max_points_per_voxel`` points, the first ones in input order, the
  rest are dropped; at most ``max_voxels`` voxels are kept per frame, the first-seen ones.

The selection is the same in train and eval mode (only the voxel cap differs, ``max_voxels``
is (train, test)). Train-time *random* sampling of crowded voxels comes from the training
dataset, which shuffles each frame's points with the frame's own generator
(``KittiDataset(shuffle_points=True)``, OpenPCDet's ``shuffle_points``): first-k of a random
order is a uniform random k-subset, and it depends on the frame alone - not on the batch it is
in or on the DDP rank that holds it, which a ``randperm`` over the concatenated batch would.

Features keep the clouds' floating dtype (float64 clouds give float64 voxels).
"""
from __future__ import annotations

import logging
from typing import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from models.types import Voxels

log = logging.getLogger(__name__)


def grid_shape_of(point_cloud_range: Sequence[float], voxel_size: Sequence[float]) -> tuple[int, int, int]:
    """(nz, ny, nx) cells of a range, rounded as spconv rounds them."""
    if len(point_cloud_range) != 6 or len(voxel_size) != 3:
        raise ValueError(f"point_cloud_range needs 6 values and voxel_size 3, got "
                         f"{list(point_cloud_range)} and {list(voxel_size)}")
    n = [round((point_cloud_range[i + 3] - point_cloud_range[i]) / voxel_size[i]) for i in range(3)]
    if min(n) <= 0:
        raise ValueError(f"point_cloud_range={list(point_cloud_range)} with voxel_size={list(voxel_size)} "
                         f"gives an empty grid {n[::-1]} (nz, ny, nx)")
    return n[2], n[1], n[0]


class Voxelizer(nn.Module):
    """Group points into voxels.

    Args:
        point_cloud_range: (x_min, y_min, z_min, x_max, y_max, z_max), metres, LiDAR frame.
        voxel_size: (dx, dy, dz) metres; ``dz = z_max - z_min`` makes pillars.
        max_points_per_voxel: P, points kept per voxel (zero padding below).
        max_voxels: (train, test) caps on voxels per frame, or one int for both.

    Call: list of B clouds, each (N_i, C) float (x, y, z, reflectance, ...) -> :class:`Voxels`
    with features (V, P, C), num_points (V,), coords (V, 4) as (batch, z, y, x).

    Counters (read them to report caps): ``capped_frames`` frames that had more voxels than the
    cap, ``dropped_voxels`` voxels dropped by it, since construction.
    """

    def __init__(self, point_cloud_range: Sequence[float], voxel_size: Sequence[float],
                 max_points_per_voxel: int, max_voxels: int | Sequence[int]) -> None:
        super().__init__()
        self.point_cloud_range = [float(v) for v in point_cloud_range]
        self.voxel_size = [float(v) for v in voxel_size]
        self.grid_shape = grid_shape_of(self.point_cloud_range, self.voxel_size)
        if max_points_per_voxel < 1:
            raise ValueError(f"max_points_per_voxel must be >= 1, got {max_points_per_voxel}")
        self.max_points_per_voxel = int(max_points_per_voxel)
        if isinstance(max_voxels, int):
            max_voxels = (max_voxels, max_voxels)
        if len(max_voxels) != 2 or min(max_voxels) < 1:
            raise ValueError(f"max_voxels must be an int or (train, test) ints >= 1, got {max_voxels}")
        self.max_voxels = (int(max_voxels[0]), int(max_voxels[1]))
        self.capped_frames = 0
        self.dropped_voxels = 0

    def extra_repr(self) -> str:
        return (f"range={self.point_cloud_range}, voxel_size={self.voxel_size}, grid(z,y,x)={self.grid_shape}, "
                f"max_points={self.max_points_per_voxel}, max_voxels(train,test)={self.max_voxels}")

    def forward(self, points: Sequence[Tensor]) -> Voxels:
        num_feat = self._check(points)
        device = points[0].device
        batch_size = len(points)
        cap_v = self.max_voxels[0] if self.training else self.max_voxels[1]
        cap_p = self.max_points_per_voxel
        nz, ny, nx = self.grid_shape
        cells = nz * ny * nx

        pts = points[0] if batch_size == 1 else torch.cat(list(points), dim=0)
        if not pts.is_floating_point():
            pts = pts.float()
        n_pts = len(pts)
        if n_pts == 0:
            return self._empty(pts, batch_size, num_feat)
        # Per-axis (N,) ops rather than (N, 3) ones: below torch's parallel grain for one frame,
        # so they run without thread-pool round trips.
        (x0, y0, z0), (dx, dy, dz) = self.point_cloud_range[:3], self.voxel_size
        cx = torch.floor((pts[:, 0] - x0) / dx).long()
        cy = torch.floor((pts[:, 1] - y0) / dy).long()
        cz = torch.floor((pts[:, 2] - z0) / dz).long()
        inside = (cx >= 0) & (cx < nx) & (cy >= 0) & (cy < ny) & (cz >= 0) & (cz < nz)
        lin = (cz * ny + cy) * nx + cx
        frame_of_point = None
        if batch_size > 1:
            sizes = torch.tensor([len(p) for p in points], device=device)
            frame_of_point = torch.repeat_interleave(torch.arange(batch_size, device=device), sizes)
            lin = lin + frame_of_point * cells
        # Points outside the range get a sentinel cell that sorts after every real one, so they
        # need no boolean-mask gather; the sentinel segment is dropped below.
        sentinel = batch_size * cells
        lin = torch.where(inside, lin, sentinel)

        # Sort points by cell; ties stay in input order (the first points of a voxel lead).
        perm = stable_argsort(lin, sentinel + 1)
        lin_s = lin.index_select(0, perm)
        new_seg = torch.empty_like(lin_s, dtype=torch.bool)
        new_seg[0] = True
        torch.ne(lin_s[1:], lin_s[:-1], out=new_seg[1:])
        seg_id = torch.cumsum(new_seg, 0) - 1                                 # (N,) segment of each sorted point
        seg_start = torch.nonzero(new_seg).squeeze(1)                         # (S,)
        rank = torch.arange(n_pts, device=device) - seg_start.index_select(0, seg_id)  # position in the voxel
        counts = torch.diff(seg_start, append=seg_start.new_tensor([n_pts]))
        seg_lin = lin_s.index_select(0, seg_start)
        num_seg = len(seg_start) - int(seg_lin[-1] == sentinel)               # real voxels
        if num_seg == 0:
            return self._empty(pts, batch_size, num_feat)

        # First-seen order: a voxel's key is the input position of its earliest point, which the
        # stable sort put at the segment's start.
        first = perm.index_select(0, seg_start[:num_seg])
        vox_order = _order_of_distinct(first, n_pts)                          # segment ids, first-seen
        if batch_size == 1:
            self._count_caps(torch.tensor([num_seg]), cap_v)
            kept = min(num_seg, cap_v)
            new_slot = torch.arange(num_seg, device=device).clamp(max=kept)   # slot = first-seen rank
            kept_segs = vox_order[:kept]
        else:
            seg_frame = seg_lin[vox_order] // cells                           # frames come in order
            frame_counts = torch.bincount(seg_frame, minlength=batch_size)
            self._count_caps(frame_counts, cap_v)
            frame_start = torch.cumsum(frame_counts, 0) - frame_counts
            keep_vox = (torch.arange(num_seg, device=device) - frame_start[seg_frame]) < cap_v
            kept = int(keep_vox.sum())
            new_slot = torch.where(keep_vox, torch.cumsum(keep_vox, 0) - 1, kept)
            kept_segs = vox_order[keep_vox]
        # Each segment's voxel row; dropped voxels and the sentinel map to row ``kept`` (a dump).
        slot_of_seg = torch.full((len(seg_start),), kept, device=device, dtype=torch.long)
        slot_of_seg[vox_order] = new_slot
        slot = slot_of_seg.index_select(0, seg_id)
        # Points past a cap go to one dump row after the real ones.
        ok = (slot < kept) & (rank < cap_p)
        dst = torch.where(ok, slot * cap_p + rank, kept * cap_p)
        flat = pts.new_zeros((kept * cap_p + 1, num_feat))
        flat.index_copy_(0, dst, pts.index_select(0, perm))
        features = flat[:-1].view(kept, cap_p, num_feat)

        num_points = counts.index_select(0, kept_segs).clamp(max=cap_p)
        # A voxel's cell is its first point's: gathers, not int64 divisions of the linear index.
        at = first.index_select(0, kept_segs)
        frame = frame_of_point.index_select(0, at) if frame_of_point is not None else torch.zeros_like(at)
        coords = torch.stack([frame, cz.index_select(0, at), cy.index_select(0, at), cx.index_select(0, at)], dim=1)
        return Voxels(features, num_points, coords, batch_size, self.grid_shape)

    def _check(self, points: Sequence[Tensor]) -> int:
        if len(points) == 0:
            raise ValueError("Voxelizer got an empty batch (no point clouds)")
        num_feat = points[0].shape[1] if points[0].dim() == 2 else -1
        for i, p in enumerate(points):
            if p.dim() != 2 or p.shape[1] != num_feat or p.shape[1] < 3:
                raise ValueError(f"point cloud {i} has shape {tuple(p.shape)}; expected (N, C) with the same "
                                 f"C >= 3 in every cloud (x, y, z, reflectance, ...)")
        return num_feat

    def _count_caps(self, frame_counts: Tensor, cap_v: int) -> None:
        over = frame_counts > cap_v
        if bool(over.any()):
            dropped = int((frame_counts[over] - cap_v).sum())
            self.capped_frames += int(over.sum())
            self.dropped_voxels += dropped
            log.warning("Voxelizer: %d frame(s) had more than max_voxels=%d voxels; dropped %d voxel(s) "
                        "(totals since start: %d frames, %d voxels)", int(over.sum()), cap_v, dropped,
                        self.capped_frames, self.dropped_voxels)

    def _empty(self, like: Tensor, batch_size: int, num_feat: int) -> Voxels:
        device = like.device
        return Voxels(like.new_zeros((0, self.max_points_per_voxel, num_feat)),
                      torch.zeros(0, dtype=torch.long, device=device),
                      torch.zeros((0, 4), dtype=torch.long, device=device), batch_size, self.grid_shape)


def stable_argsort(keys: Tensor, bound: int) -> Tensor:
    """Indices that sort the int64 ``keys`` (all in ``[0, bound)``), ties kept in input order.

    On CPU: least-significant-digit radix sort in 16-bit digits through numpy, whose stable sort
    *is* a radix sort for integers of 16 bits or less - O(N) a pass. torch's CPU sort is a
    comparison sort, the voxelizer's largest cost: 1.7x slower on frame 000134's cell keys
    (median 360 against 216 us, ``tests/bench_models.py::test_voxel_key_sort``,
    results/benchmarks/voxel_key_sort.json). Elsewhere (CUDA) torch's own sort.
    """
    if keys.device.type != "cpu" or len(keys) < 2:
        return torch.sort(keys, stable=True).indices
    k = keys.numpy()
    order = np.argsort((k & 0xFFFF).astype(np.uint16), kind="stable")
    shift = 16
    while bound > (1 << shift):
        digit = ((k[order] >> shift) & 0xFFFF).astype(np.uint16)
        order = order[np.argsort(digit, kind="stable")]
        shift += 16
    return torch.from_numpy(order)


def _order_of_distinct(positions: Tensor, n: int) -> Tensor:
    """argsort of distinct ints in ``[0, n)`` without a sort: mark them, count the marks before
    each (a cumsum over n), and scatter - O(n) where a sort of them would be O(k log k) and slower."""
    mark = torch.zeros(n, dtype=torch.long, device=positions.device)
    mark[positions] = 1
    rank = (torch.cumsum(mark, 0) - 1).index_select(0, positions)
    order = torch.empty_like(positions)
    order[rank] = torch.arange(len(positions), device=positions.device)
    return order


def voxel_centres(coords: Tensor, point_cloud_range: Sequence[float], voxel_size: Sequence[float],
                  dtype: torch.dtype = torch.float32) -> Tensor:
    """Centres (V, 3) x, y, z in metres of voxels with ``coords`` (V, 4) (batch, z, y, x)."""
    lo = torch.tensor(point_cloud_range[:3], dtype=dtype, device=coords.device)
    vs = torch.tensor(voxel_size, dtype=dtype, device=coords.device)
    return (coords[:, [3, 2, 1]].to(dtype) + 0.5) * vs + lo


__all__ = ["Voxelizer", "grid_shape_of", "stable_argsort", "voxel_centres"]
