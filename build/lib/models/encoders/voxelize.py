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

How, without a loop: (1) each point's cell key; (2) each point's *first point of its cell* - a
min-reduced table over the grid for pillar-sized grids, a stable sort of the keys for big 3D
grids (:func:`first_point_of_cell`); (3) the points that are their cell's first, counted in
input order, number the voxels first-seen (a cumsum); (4) one stable 16-bit radix sort of the
voxel ids groups the points, a point's rank in its group is its slot. spconv does this in one
C++ pass with a hash table; this is ~40 torch ops, each O(N).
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
        nz, ny, nx = self.grid_shape

        pts = points[0] if batch_size == 1 else torch.cat(list(points), dim=0)
        if not pts.is_floating_point():
            pts = pts.float()
        n_pts = len(pts)
        if n_pts == 0:
            return self._empty(pts, batch_size, num_feat)
        # Per-axis (N,) ops: below torch's parallel grain for one frame (no thread-pool round
        # trips). The range test is on the floored floats, so NaN and huge coordinates are out
        # before the int32 cast (int32: half the memory traffic of int64, measurable at 19k points).
        (x0, y0, z0), (dx, dy, dz) = self.point_cloud_range[:3], self.voxel_size
        fx = torch.floor((pts[:, 0] - x0) / dx)
        fy = torch.floor((pts[:, 1] - y0) / dy)
        fz = torch.floor((pts[:, 2] - z0) / dz)
        inside = (fx >= 0) & (fx < nx) & (fy >= 0) & (fy < ny) & (fz >= 0) & (fz < nz)
        cx, cy, cz = fx.int(), fy.int(), fz.int()
        lin = ((cz * ny + cy) * nx + cx).long()
        frame_of_point = None
        if batch_size > 1:
            sizes = torch.tensor([len(p) for p in points], device=device)
            frame_of_point = torch.repeat_interleave(torch.arange(batch_size, device=device), sizes)
            lin = lin + frame_of_point * (nz * ny * nx)
        # Points outside the range share one sentinel cell after every real one.
        sentinel = batch_size * nz * ny * nx
        lin = torch.where(inside, lin, sentinel)

        first = first_point_of_cell(lin, sentinel)                        # (N,)
        vid, num_vox, vox_before = _first_seen_ids(first)                 # (N,)
        if num_vox == 0:
            return self._empty(pts, batch_size, num_feat)
        frame_ends = None if batch_size == 1 else torch.cumsum(sizes, 0)
        vid, kept = self._cap(vid, num_vox, vox_before, frame_ends, cap_v)
        features, num_points, at = _fill_voxels(pts, vid, kept, self.max_points_per_voxel)

        # A voxel's cell is its first point's: gathers, not int64 divisions of the linear index.
        coords = torch.zeros((kept, 4), dtype=torch.long, device=device)
        if frame_of_point is not None:
            coords[:, 0] = frame_of_point.index_select(0, at)
        coords[:, 1] = cz.index_select(0, at)
        coords[:, 2] = cy.index_select(0, at)
        coords[:, 3] = cx.index_select(0, at)
        return Voxels(features, num_points, coords, batch_size, self.grid_shape)

    def _cap(self, vid: Tensor, num_vox: int, vox_before: Tensor, frame_ends: Tensor | None,
             cap_v: int) -> tuple[Tensor, int]:
        """Keep each frame's first ``cap_v`` voxels: renumber the kept ones 0..kept-1 (still
        first-seen, frames in order) and send the rest, and the outside sentinel, to ``kept``."""
        if frame_ends is None:                                # one frame: ids are already ranks
            self._count_caps(torch.tensor([num_vox]), cap_v)
            kept = min(num_vox, cap_v)
            return (vid.clamp(max=kept) if kept < num_vox else vid), kept
        # Frames come in order, so a frame's voxels are a run of ids: count them at the frames'
        # (exclusive) ends.
        upto = vox_before.index_select(0, frame_ends).long()
        frame_counts = torch.diff(upto, prepend=upto.new_zeros(1))
        self._count_caps(frame_counts, cap_v)
        if int(frame_counts.max()) <= cap_v:
            return vid, num_vox
        frame_of_vox = torch.repeat_interleave(torch.arange(len(upto), device=vid.device), frame_counts)
        keep = (torch.arange(num_vox, device=vid.device) - (upto - frame_counts)[frame_of_vox]) < cap_v
        kept = int(keep.sum())
        slot = torch.full((num_vox + 1,), kept, dtype=vid.dtype, device=vid.device)
        slot[:num_vox] = torch.where(keep, torch.cumsum(keep, 0, dtype=vid.dtype) - 1, kept)
        return slot.index_select(0, vid), kept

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
    comparison sort: 1.7x slower on frame 000134's cell keys (median 360 against 216 us,
    ``tests/bench_models.py::test_voxel_key_sort``, results/benchmarks/voxel_key_sort.json).
    Elsewhere (CUDA) torch's own sort. Keys may be int32 or int64.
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


# Cells up to this many (frames x grid) get a dense first-point table; bigger grids (SECOND's 3D
# voxels: 5.6M cells at 0.1 x 0.1 x 0.4 m, 90M at 0.05 x 0.05 x 0.1 m) sort the points' keys.
DENSE_TABLE_MAX_CELLS = 1 << 22


def first_point_of_cell(lin: Tensor, sentinel: int) -> Tensor:
    """For each point, the input index of the first point in its cell; ``N`` for the sentinel cell.

    Args:
        lin: (N,) int64 linear cell keys in ``[0, sentinel]``; ``sentinel`` marks points to drop.
    """
    n = len(lin)
    if sentinel + 1 <= DENSE_TABLE_MAX_CELLS:
        # A table over the grid, min-reduced: no sort at all (O(N + cells), cells small for pillars).
        table = torch.full((sentinel + 1,), n, dtype=torch.int32, device=lin.device)
        table.scatter_reduce_(0, lin, torch.arange(n, dtype=torch.int32, device=lin.device), "amin")
        table[sentinel] = n
        return table.index_select(0, lin)
    # Sort points by cell (stable: a cell's first point leads its run) and spread each run's lead.
    perm = stable_argsort(lin, sentinel + 1)
    lin_s = lin.index_select(0, perm)
    new_run = torch.empty(n, dtype=torch.bool, device=lin.device)
    new_run[0] = True
    torch.ne(lin_s[1:], lin_s[:-1], out=new_run[1:])
    lead = perm.index_select(0, torch.nonzero(new_run).squeeze(1)).int()
    first = torch.empty(n, dtype=torch.int32, device=lin.device)
    first[perm] = lead.index_select(0, torch.cumsum(new_run, 0) - 1)
    return first.masked_fill_(lin == sentinel, n)


def _first_seen_ids(first: Tensor) -> tuple[Tensor, int, Tensor]:
    """Number the cells in first-seen order. ``first`` (N,) from :func:`first_point_of_cell`.

    Returns ``vid`` (N,) int32, each point's voxel id (``num_vox`` for dropped points),
    ``num_vox``, and ``before`` (N + 1,) int32, the voxels first seen before each position.
    """
    n = len(first)
    is_first = torch.empty(n + 1, dtype=torch.bool, device=first.device)
    torch.eq(first, torch.arange(n, dtype=first.dtype, device=first.device), out=is_first[:n])
    is_first[n] = True                           # index n: the sentinel voxel, numbered last
    before = torch.cumsum(is_first, 0, dtype=torch.int32) - is_first.int()
    return before.index_select(0, first), int(before[n]), before


def _fill_voxels(pts: Tensor, vid: Tensor, kept: int, cap_p: int) -> tuple[Tensor, Tensor, Tensor]:
    """Scatter points into (kept, cap_p, C) zero-padded voxels, each voxel's first points in input
    order; ``vid`` (N,) in ``[0, kept]``, ``kept`` meaning dropped.

    Returns features, num_points (kept,) and the input index (kept,) of each voxel's first point.
    """
    perm = stable_argsort(vid, kept + 1)         # grouped by voxel, input order inside a group
    vid_s = vid.index_select(0, perm)
    counts = torch.bincount(vid, minlength=kept + 1)
    starts = (torch.cumsum(counts, 0) - counts).int()
    rank = torch.arange(len(vid), dtype=torch.int32, device=vid.device) - starts.index_select(0, vid_s)
    # Row ``kept`` is a dump for dropped points, its last slot for points past the per-voxel cap.
    dst = torch.where(rank < cap_p, vid_s * cap_p + rank, (kept + 1) * cap_p - 1).long()
    flat = pts.new_zeros(((kept + 1) * cap_p, pts.shape[1]))
    flat.index_copy_(0, dst, pts.index_select(0, perm))
    features = flat[: kept * cap_p].view(kept, cap_p, pts.shape[1])
    return features, counts[:kept].clamp(max=cap_p), perm.index_select(0, starts[:kept])


def voxel_centres(coords: Tensor, point_cloud_range: Sequence[float], voxel_size: Sequence[float],
                  dtype: torch.dtype = torch.float32) -> Tensor:
    """Centres (V, 3) x, y, z in metres of voxels with ``coords`` (V, 4) (batch, z, y, x)."""
    lo = torch.tensor(point_cloud_range[:3], dtype=dtype, device=coords.device)
    vs = torch.tensor(voxel_size, dtype=dtype, device=coords.device)
    return (coords[:, [3, 2, 1]].to(dtype) + 0.5) * vs + lo


__all__ = ["Voxelizer", "first_point_of_cell", "grid_shape_of", "stable_argsort", "voxel_centres"]
