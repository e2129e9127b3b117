"""Point and box operations of two-stage detectors, in plain vectorized torch (CPU and CUDA).

OpenPCDet builds these as compiled CUDA kernels (``pcdet/ops/pointnet2/pointnet2_stack``,
``pcdet/ops/roiaware_pool3d``, ``pcdet/ops/iou3d_nms``); here each is a few tensor operations,
with the kernel's selection rules kept so that a checkpoint reads the same neighbours:

* :func:`points_in_boxes` / :func:`points_in_boxes_first` -- which points lie in which boxes;
* :func:`farthest_point_sample` -- keypoints spread over a cloud (PV-RCNN's keypoint sampling);
* :func:`ball_query` -- the first ``k`` points within a radius of each centre (set abstraction);
* :func:`roi_grid_points` -- the ``g x g x g`` grid points of each RoI (RoI-grid pooling);
* :func:`boxes_iou3d` / :func:`boxes_bev_iou` -- the exact rotated IoU of :mod:`bench.geometry.iou`
  under OpenPCDet's names (one implementation, two spellings).

Boxes are LiDAR boxes ``(x, y, z, l, w, h, yaw)`` with the geometric centre, as
:mod:`bench.geometry.boxes` defines them. Queries over (points x boxes) or (centres x points) run
in chunks so that no temporary exceeds about ``_PAIRS`` elements; the ball query compares each
centre only with the points in its x window.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from bench.geometry.boxes import points_in_boxes, rotate_z
from bench.geometry.iou import bev_iou, iou3d

__all__ = ["points_in_boxes", "points_in_boxes_first", "farthest_point_sample", "ball_query", "roi_grid_points",
           "boxes_iou3d", "boxes_bev_iou"]

_PAIRS = 1 << 24  # elements of one (rows x columns) temporary: ~16 M (64 MiB as float32)

boxes_iou3d = iou3d
"""(N, 7), (M, 7) -> (N, M) exact 3D IoU; :func:`bench.geometry.iou.iou3d` under OpenPCDet's name."""
boxes_bev_iou = bev_iou
"""(N, 7), (M, 7) -> (N, M) exact rotated BEV IoU; :func:`bench.geometry.iou.bev_iou`."""


def _check_points(name: str, t: Tensor, min_cols: int = 3) -> None:
    if t.dim() != 2 or t.shape[1] < min_cols:
        raise ValueError(f"{name} must be (N, {min_cols}+), got {tuple(t.shape)}")


def _rows_per_chunk(columns: int) -> int:
    return max(1, _PAIRS // max(1, columns))


def points_in_boxes_first(points: Tensor, boxes: Tensor) -> Tensor:
    """Index of the first box (lowest index) holding each point, as OpenPCDet's
    ``points_in_boxes_gpu`` returns it (``box_idxs_of_pts``).

    Args:
        points: (N, 3+) LiDAR points; only x, y, z are read.
        boxes: (M, 7) LiDAR boxes.
    Returns:
        (N,) int64: the box index, -1 where no box holds the point. Runs over chunks of points so
        that the (chunk, M) mask stays bounded whatever N.
    """
    _check_points("points", points)
    _check_points("boxes", boxes, 7)
    out = torch.full((points.shape[0],), -1, dtype=torch.long, device=points.device)
    if boxes.shape[0] == 0:
        return out
    step = _rows_per_chunk(boxes.shape[0])
    for start in range(0, points.shape[0], step):
        mask = points_in_boxes(points[start:start + step], boxes)            # (n, M) bool
        # argmax of a 0/1 row is its first 1 (torch documents the first maximal index).
        first = mask.to(torch.uint8).argmax(dim=1)
        out[start:start + step] = torch.where(mask.any(dim=1), first, out[start:start + step])
    return out


def farthest_point_sample(points: Tensor, k: int) -> Tensor:
    """Farthest point sampling as OpenPCDet's ``farthest_point_sample`` (pointnet2_stack
    ``sampling_gpu.cu``): start at index 0, then repeatedly take the point whose squared distance
    to the nearest chosen point is largest (distances start at 1e10, as the kernel's buffer).

    Args:
        points: (N, 3+) points; only x, y, z are read.
        k: samples wanted (>= 0).
    Returns:
        (k,) int64 indices into ``points``. When N < k the first N samples (every point, in
        sampling order) are tiled to length k, as ``VoxelSetAbstraction.get_sampled_points``
        does after the kernel (the bare kernel would repeat index 0 instead).

    One step per sample (the method is sequential), each vectorized over the points. Ties
    (exactly equal distances) go to the lowest index (``torch.argmax``); the CUDA kernel gives
    them to the lowest thread (index mod block size), so the two agree except on exact ties.
    """
    _check_points("points", points)
    if k < 0:
        raise ValueError(f"farthest_point_sample: k={k} must be >= 0")
    n = points.shape[0]
    if k == 0:
        return torch.zeros(0, dtype=torch.long, device=points.device)
    if n == 0:
        raise ValueError(f"farthest_point_sample: no points to sample {k} from")
    m = min(k, n)
    x, y, z = (points[:, i].contiguous() for i in range(3))
    nearest = torch.full((n,), 1e10, dtype=x.dtype, device=x.device)
    d2, tmp = torch.empty_like(x), torch.empty_like(x)
    idx, last = [0], 0
    for _ in range(1, m):
        # In-place into two buffers: a step costs a few passes over N floats, no allocation.
        torch.sub(x, x[last], out=d2).mul_(d2)                    # x, y, z summed in the kernel's order
        d2.add_(torch.sub(y, y[last], out=tmp).mul_(tmp))
        d2.add_(torch.sub(z, z[last], out=tmp).mul_(tmp))
        torch.minimum(nearest, d2, out=nearest)
        last = int(nearest.argmax())
        idx.append(last)
    out = torch.tensor(idx, dtype=torch.long, device=points.device)
    return out.repeat(math.ceil(k / m))[:k] if m < k else out


def ball_query(centers: Tensor, points: Tensor, radius: float, k: int) -> tuple[Tensor, Tensor]:
    """The first ``k`` points (in index order) strictly within ``radius`` of each centre, as
    OpenPCDet's pointnet2_stack ``ball_query`` (``ball_query_gpu.cu`` and its Python wrapper).

    Args:
        centers: (M, 3+) query centres; points: (N, 3+) points (x, y, z read).
        radius: a point counts when its squared distance is < radius**2.
        k: neighbours per centre (``nsample``).
    Returns:
        idx: (M, k) int64; a centre with c < k neighbours repeats its first one in slots c..k-1;
        one with none gets index 0 everywhere (the wrapper's ``idx[empty_ball_mask] = 0``).
        valid: (M, k) bool, True on the slots that hold a real neighbour (slot < c). The kernel
        itself only says which balls are empty (``valid[:, 0]`` is its ``~empty_ball_mask``).
    """
    _check_points("centers", centers)
    _check_points("points", points)
    if k < 1:
        raise ValueError(f"ball_query: k={k} must be >= 1")
    m, n = centers.shape[0], points.shape[0]
    first = torch.full((m, k), n, dtype=torch.long, device=centers.device)     # n = "no neighbour"
    count = torch.zeros(m, dtype=torch.long, device=centers.device)
    if m and n:
        _ball_query_windows(centers[:, :3], points[:, :3], float(radius), first, count)
    valid = torch.arange(k, device=centers.device)[None, :] < count[:, None]
    # Pad with the first neighbour; empty balls get index 0.
    first = torch.where(valid, first, torch.where(count[:, None] > 0, first[:, :1], torch.zeros_like(first)))
    return first, valid


def _ball_query_windows(centers: Tensor, points: Tensor, radius: float, first: Tensor, count: Tensor) -> None:
    """Fill ``first`` (M, k) with the k smallest neighbour indices of each centre and ``count``
    (M,) with its neighbour count (capped at k).

    Only points within ``radius`` along x of a centre can be its neighbours, so points are
    sorted by x once and centres, taken in x order in chunks, are each compared with the x
    window their chunk spans (on a 70 m scene with a 0.8 m radius, a few per cent of all pairs)
    -- then the exact distance test, and the k smallest *original* indices among the hits (a
    top-k), which is the kernel's "first k in index order".
    """
    n, k = points.shape[0], first.shape[1]
    xs, perm = points[:, 0].sort(stable=True)
    sorted_pts = points[perm]
    r2 = torch.tensor(radius, dtype=points.dtype) ** 2                      # the kernel's float radius**2
    pad = abs(radius) * (1 + 1e-5) + 1e-6                                   # never cut a pair by rounding
    order = centers[:, 0].argsort()
    chunk = max(1, min(128, _PAIRS // n))
    for start in range(0, centers.shape[0], chunk):
        ci = order[start:start + chunk]
        c = centers[ci]
        lo = int(torch.searchsorted(xs, c[:, 0].min() - pad))
        hi = int(torch.searchsorted(xs, c[:, 0].max() + pad, right=True))
        if hi <= lo:
            continue
        q = sorted_pts[lo:hi]
        d2 = (c[:, 0:1] - q[:, 0]).square_()                                # (c, W), x, y, z in order
        d2.add_((c[:, 1:2] - q[:, 1]).square_()).add_((c[:, 2:3] - q[:, 2]).square_())
        inside = d2 < r2.to(d2.device)
        key = torch.where(inside, perm[lo:hi], n)                           # original index, or n
        take = min(k, hi - lo)
        first[ci, :take] = key.topk(take, dim=1, largest=False, sorted=True).values
        count[ci] = inside.sum(dim=1).clamp(max=k)


def roi_grid_points(rois: Tensor, grid_size: int) -> Tensor:
    """LiDAR-frame centres of the ``grid_size**3`` cells of each RoI, as OpenPCDet's PV-RCNN RoI
    head (``pvrcnn_head.py``: ``get_dense_grid_points`` then ``rotate_points_along_z`` and the
    RoI centre).

    Args:
        rois: (R, 7+) LiDAR boxes; columns past 7 are ignored.
        grid_size: cells along each box axis (6 in PV-RCNN / PV-RCNN++).
    Returns:
        (R, grid_size**3, 3). Cell (i, j, l) along (l, w, h) is row ``(i * g + j) * g + l``
        (x index slowest, z fastest: the order of ``nonzero()`` on a (g, g, g) tensor), at
        ``((i, j, l) + 0.5) / g * (l, w, h) - (l, w, h) / 2`` in the box frame.
    """
    _check_points("rois", rois, 7)
    if grid_size < 1:
        raise ValueError(f"roi_grid_points: grid_size={grid_size} must be >= 1")
    g = torch.arange(grid_size, device=rois.device, dtype=rois.dtype)
    cells = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), dim=-1).reshape(-1, 3)   # (G, 3)
    size = rois[:, None, 3:6]                                                             # (R, 1, 3)
    local = (cells[None] + 0.5) / grid_size * size - size / 2                             # (R, G, 3)
    return rotate_z(local, rois[:, 6]) + rois[:, None, 0:3]
