"""VectorPool aggregation (PV-RCNN++, Shi et al. 2022) in plain torch.

As OpenPCDet's ``VectorPoolAggregationModule`` / ``...MSG``
(``pcdet/ops/pointnet2/pointnet2_stack/pointnet2_modules.py``, kernels in
``pcdet/ops/pointnet2/pointnet2_stack/src/vector_pool_gpu.cu``): around each query point a cube
of half-size R is split into ``nx x ny x nz`` sub-voxels; each sub-voxel gets a feature from the
support points near it; the (sub-voxel, feature) vectors go through a grouped 1x1 conv (one group
per sub-voxel, so position is kept) and shared MLPs. Two ways to fill a sub-voxel:

* ``local_interpolation`` (keypoint features from points / voxels): the support points in the
  cube of half-size ``2R`` around the query (OpenPCDet's ``neighbor_distance_multiplier`` 2.0,
  at most 1000 of them) give each sub-voxel centre its three nearest neighbours; features are
  inverse-distance interpolated and the three offsets (centre - neighbour, 9 numbers) appended;
  a query with no neighbour gets zeros.
* ``voxel_random_choice`` (RoI-grid pooling): the support points inside the cube of half-size R
  fall into sub-voxels; each sub-voxel takes its lowest-index point's features and offset
  (OpenPCDet's kernel scans points in index order and keeps the first one of each sub-voxel, so
  "random" is the storage order); an empty sub-voxel is zeros.

Input channels are first reduced by summing groups of ``num_reduced_channels`` (as OpenPCDet).

When more than ``max_neighbors`` (1000) support points lie in a query's cube, OpenPCDet's kernel
keeps the first 1000 in storage order; ``neighbor_order="first"`` does the same, the default
``"nearest"`` keeps the 1000 nearest (order-free, and what a small cap such as ``pv_rcnn_pp_cpu``'s
32 needs). Among equally distant neighbours the earlier one in that list is taken, as the
kernel's strict comparisons do (both found by comparing with OpenPCDet's own modules,
results/openpcdet_equivalence/).
Neighbour search hashes the support points into cells (:func:`cube_pairs`), so only nearby pairs
are ever formed; everything is vectorized, with a loop over frames only.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

LOCAL_AGGREGATION_TYPES = ("local_interpolation", "voxel_random_choice")


def _chunks(total: int, per_row: int, budget: int = 1 << 23) -> list[tuple[int, int]]:
    """(start, end) row ranges, each holding about ``budget`` elements of ``per_row`` each (bounds
    the memory of the (queries, support) pair tensors)."""
    step = max(1, budget // max(1, per_row))
    return [(s, min(s + step, total)) for s in range(0, total, step)]


def cube_pairs(centers: Tensor, points: Tensor, half: float, budget: int = 1 << 24,
               by_point: bool = True, cells_per_cube: int = 2) -> tuple[Tensor, Tensor]:
    """Every (centre, point) pair with the point inside the axis-aligned cube of half-size
    ``half`` around the centre (|dx|, |dy|, |dz| <= half, as OpenPCDet's cube test).

    Points are hashed into cells of side ``2 * half / cells_per_cube``; only the points of the
    cells a cube overlaps are tested (no (M, N) temporary). Finer cells test fewer candidates
    (about ``((s + 1) / s) ** 3`` times the pairs for ``s`` cells per cube side: 8x at 1, 3.4x at
    2) at the price of more cells to look up. Each cube's cell range is taken with a margin of a
    few float ulps and tested exactly afterwards, so rounding at a cell boundary cannot drop a
    pair. Candidates are formed for runs of centres of about ``budget`` at a time (RoI grids
    crowded on the keypoints near proposals reach hundreds of millions of candidates otherwise).

    Args:
        centers: (M, 3); points: (N, 3).
        by_point: order each centre's pairs by point index (else by cell, then point index:
            enough for callers that do not depend on the order, and one sort of the pairs less).
    Returns:
        (P,) centre index and (P,) point index of the pairs, by centre (then point index when
        ``by_point``).
    """
    empty = centers.new_zeros(0, dtype=torch.long)
    if centers.shape[0] == 0 or points.shape[0] == 0:
        return empty, empty
    side = 2.0 * half / cells_per_cube
    margin = 1e-5 * max(abs(half), 1e-3)
    origin = torch.minimum(points.min(0).values, centers.min(0).values - half - margin)
    pc = torch.floor((points - origin) / side).long()                                # (N, 3)
    dims = pc.max(0).values + 1
    key = (pc[:, 0] * dims[1] + pc[:, 1]) * dims[2] + pc[:, 2]
    sorted_key, order = torch.sort(key, stable=True)
    lo_cell = torch.floor((centers - half - margin - origin) / side).long()           # (M, 3)
    hi_cell = torch.floor((centers + half + margin - origin) / side).long()
    span = cells_per_cube + 2                  # the most cells a cube (with margin) can touch
    r = torch.arange(span, device=centers.device)
    shift = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)      # (S, 3)
    S = shift.shape[0]
    cells = lo_cell[:, None, :] + shift[None]                                         # (M, S, 3)
    inside = ((cells <= hi_cell[:, None, :]) & (cells >= 0) & (cells < dims)).all(-1)
    ckey = ((cells[..., 0] * dims[1] + cells[..., 1]) * dims[2] + cells[..., 2]).reshape(-1)
    lo = torch.searchsorted(sorted_key, ckey, side="left")
    cnt = (torch.searchsorted(sorted_key, ckey, side="right") - lo) * inside.reshape(-1)   # (M * S,)
    per_centre = cnt.view(-1, S).sum(1).cumsum(0)
    qis, pjs = [], []
    start = 0
    while start < centers.shape[0]:
        before = int(per_centre[start - 1]) if start else 0
        end = max(start + 1, int(torch.searchsorted(per_centre, before + budget, side="right")))
        q, p = _pairs_of_slots(cnt[start * S:end * S], lo[start * S:end * S], order, S)
        q = q + start
        keep = ((points[p] - centers[q]).abs() <= half).all(-1)
        qis.append(q[keep]), pjs.append(p[keep])
        start = end
    qi, pj = torch.cat(qis), torch.cat(pjs)
    if not by_point:
        return qi, pj                           # runs, and slots within a run, are in centre order
    perm = torch.sort(qi * points.shape[0] + pj).indices
    return qi[perm], pj[perm]


def _pairs_of_slots(cnt: Tensor, lo: Tensor, order: Tensor, per_centre: int) -> tuple[Tensor, Tensor]:
    """Candidate (centre, point) pairs of a run of (centre, cell) slots, ``per_centre`` per
    centre: slot s holds ``cnt[s]`` points, ``order[lo[s]:lo[s] + cnt[s]]``. Centres counted from
    the run's first."""
    total = int(cnt.sum())
    if total == 0:
        return cnt.new_zeros(0), cnt.new_zeros(0)
    slot = torch.repeat_interleave(torch.arange(cnt.numel(), device=cnt.device), cnt)
    within = torch.arange(total, device=cnt.device) - torch.repeat_interleave(cnt.cumsum(0) - cnt, cnt)
    return slot // per_centre, order[lo[slot] + within]


NEIGHBOR_ORDERS = ("nearest", "first")


def cube_neighbors(centers: Tensor, points: Tensor, half: float, max_neighbors: int = 1000,
                   order: str = "nearest") -> tuple[Tensor, Tensor]:
    """The support points inside the cube of half-size ``half`` around each centre, nearest first
    (``order="nearest"``) or in index order (``"first"``, OpenPCDet's kernel), at most ``max_neighbors``.

    Args:
        centers: (M, 3); points: (N, 3).
    Returns:
        idx (M, K) int64 into ``points``, valid (M, K) bool, with K = min(max_neighbors, the
        largest count over the centres) (K = 0 when no centre has a neighbour).
    """
    M = centers.shape[0]
    if order not in NEIGHBOR_ORDERS:
        raise ValueError(f"cube_neighbors: order={order!r}: choose from {NEIGHBOR_ORDERS}")
    # One int64 key a pair orders each centre's candidates, ties going to the lower point index (the
    # kernel's strict comparisons): the index itself ("first"); for "nearest" the squared
    # distance's float32 bits (which order as the values do, for values >= 0) above the index,
    # or, in other dtypes, the distance's rank in a stable sort of the index-ordered pairs.
    float_bits = order == "nearest" and points.dtype == torch.float32
    qi, pj = cube_pairs(centers, points, half, by_point=not float_bits)
    if qi.numel() == 0:
        return centers.new_zeros((M, 0), dtype=torch.long), centers.new_zeros((M, 0), dtype=torch.bool)
    if order == "first":
        key = pj
    else:
        d2 = ((points[pj] - centers[qi]) ** 2).sum(-1)
        if float_bits:
            key = (d2.view(torch.int32).long() << 32) | pj
        else:
            key = torch.empty_like(pj)
            key[torch.sort(d2, stable=True).indices] = torch.arange(pj.numel(), device=pj.device)
    pair, valid = _smallest_per_centre(qi, key, M, int(max_neighbors))
    return pj[pair].masked_fill(~valid, 0), valid


def _smallest_per_centre(qi: Tensor, key: Tensor, M: int, k: int, budget: int = 1 << 23) -> tuple[Tensor, Tensor]:
    """Per centre the pairs of the ``k`` smallest keys, ascending: (M, K) indices into the pairs
    and (M, K) valid, K = min(k, the largest count). Keys are unique within a centre (so the
    order is exact) and ``qi`` is non-decreasing. Each centre's keys are laid out in a row of a
    (centres, largest count) table and ``topk`` picks from it (linear in the row, where sorting
    every pair by its key costs two sorts of all pairs); the rows go in chunks of about ``budget``
    table cells."""
    count = torch.bincount(qi, minlength=M)
    C = int(count.max())
    k = min(k, C)
    first = count.cumsum(0) - count
    pos = torch.arange(qi.numel(), device=qi.device) - first[qi]
    big = torch.iinfo(torch.long).max
    pair = torch.zeros((M, k), dtype=torch.long, device=qi.device)
    valid = torch.zeros((M, k), dtype=torch.bool, device=qi.device)
    bounds = torch.cat([first, first.new_tensor([qi.numel()])])
    for s, e in _chunks(M, C, budget):
        lo, hi = int(bounds[s]), int(bounds[e])
        rows, cols = qi[lo:hi] - s, pos[lo:hi]
        table = torch.full((e - s, C), big, dtype=torch.long, device=qi.device)
        table[rows, cols] = key[lo:hi]
        vals, at = table.topk(k, dim=1, largest=False, sorted=True)
        valid[s:e] = vals != big
        pair[s:e] = (first[s:e, None] + at).clamp(max=qi.numel() - 1)
    return pair, valid


def sub_voxel_centres(num_voxels: Sequence[int], radius: float, device: torch.device | str = "cpu") -> Tensor:
    """(T, 3) offsets of the sub-voxel centres of a cube of half-size ``radius``, x-major then y
    then z (the order of OpenPCDet's ``get_dense_voxels_by_center``, ``meshgrid`` 'ij')."""
    axes = [(-radius + radius / n) + torch.arange(n, device=device, dtype=torch.float32) * (2 * radius / n)
            for n in num_voxels]
    gx, gy, gz = torch.meshgrid(*axes, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1), gz.reshape(-1)], dim=1)


def _three_nearest_(d2: Tensor) -> tuple[Tensor, Tensor]:
    """The min(3, K) smallest of (m, T, K) along K, ascending; on ties the lower position (the
    kernel keeps the earlier neighbour: strict ``<``). ``topk`` orders ties as it likes.
    Overwrites the picked entries of ``d2`` (a temporary of the caller's: no copy on this path)."""
    vals, pos = [], []
    for _ in range(min(3, d2.shape[2])):          # three passes over K, not a loop over points
        v, i = d2.min(dim=2, keepdim=True)        # torch.min returns the first minimal index
        vals.append(v), pos.append(i)
        d2.scatter_(2, i, float("inf"))
    return torch.cat(vals, 2), torch.cat(pos, 2)


def local_interpolation(query: Tensor, support: Tensor, features: Tensor, num_voxels: Sequence[int],
                        radius: float, distance_multiplier: float = 2.0, max_neighbors: int = 1000,
                        neighbor_order: str = "nearest") -> Tensor:
    """One frame's local-interpolation vectors.

    Args:
        query: (M, 3); support: (N, 3); features: (N, C).
        neighbor_order: which ``max_neighbors`` of a crowded cube are kept (:func:`cube_neighbors`).
    Returns:
        (M, T, C + 9): per sub-voxel the interpolated feature, then the three offsets.
    """
    offsets = sub_voxel_centres(num_voxels, radius, query.device)                  # (T, 3)
    T, C = offsets.shape[0], features.shape[1]
    out = features.new_zeros((query.shape[0], T, C + 9))
    idx, valid = cube_neighbors(query, support, radius * distance_multiplier, max_neighbors, neighbor_order)
    K = idx.shape[1]
    if K == 0:
        return out
    for s, e in _chunks(query.shape[0], T * K * 3):
        centres = query[s:e, None, :] + offsets[None]                               # (m, T, 3)
        cand = support[idx[s:e]]                                                    # (m, K, 3)
        d2 = sum((centres[:, :, None, a] - cand[:, None, :, a]) ** 2 for a in range(3))   # (m, T, K)
        d2 = d2.masked_fill(~valid[s:e, None, :], float("inf"))
        best, pos = _three_nearest_(d2)                                        # d2 is spent
        if K < 3:
            pad = 3 - K
            best = torch.cat([best, best[..., :1].expand(-1, -1, pad)], dim=2)
            pos = torch.cat([pos, pos[..., :1].expand(-1, -1, pad)], dim=2)
        # A missing 2nd / 3rd neighbour repeats the 1st, as OpenPCDet's kernel does.
        missing = torch.isinf(best)
        best = torch.where(missing, best[..., :1], best)
        pos = torch.where(missing, pos[..., :1], pos)
        nn_idx = idx[s:e].gather(1, pos.reshape(e - s, -1)).view(e - s, T, 3)        # (m, T, 3)
        empty = torch.isinf(best[..., 0])                                            # no neighbour
        dist = best.clamp(max=1e30).sqrt()
        recip = 1.0 / (dist + 1e-8)
        weight = recip / recip.sum(-1, keepdim=True).clamp(min=1e-8)
        interp = (features[nn_idx] * weight[..., None]).sum(2)                        # (m, T, C)
        local = (centres[:, :, None, :] - support[nn_idx]).reshape(e - s, T, 9)
        vec = torch.cat([interp, local], dim=-1)
        out[s:e] = vec.masked_fill(empty[..., None], 0.0)
    return out


def voxel_random_choice(query: Tensor, support: Tensor, features: Tensor, num_voxels: Sequence[int],
                        radius: float) -> Tensor:
    """One frame's voxel-query vectors.

    Args:
        query: (M, 3); support: (N, 3); features: (N, C).
    Returns:
        (M, T, 3 + C): per sub-voxel the offset (point - query) of its lowest-index support
        point, then that point's features; zeros for an empty sub-voxel.
    """
    nx, ny, nz = num_voxels
    T, C, N, M = nx * ny * nz, features.shape[1], support.shape[0], query.shape[0]
    out = features.new_zeros((M * T, 3 + C))
    qi, pj = cube_pairs(query, support, radius)
    if qi.numel() == 0:
        return out.view(M, T, 3 + C)
    local = support[pj] - query[qi]                                                 # (P, 3)
    size = support.new_tensor([2 * radius / nx, 2 * radius / ny, 2 * radius / nz])
    cell = torch.floor((local + radius) / size).long()
    # OpenPCDet clamps the combined index, not each axis (a point on the far face wraps).
    sub = (cell[:, 0] * ny * nz + cell[:, 1] * nz + cell[:, 2]).clamp(0, T - 1)
    slot = qi * T + sub
    first = torch.full((M * T,), N, dtype=torch.long, device=support.device)
    first.scatter_reduce_(0, slot, pj, reduce="amin", include_self=True)
    hit = torch.nonzero(first < N).squeeze(1)
    p = first[hit]
    out[hit] = torch.cat([support[p] - query[hit // T], features[p]], dim=-1)
    return out.view(M, T, 3 + C)


def _conv_bn_relu(c_in: int, c_out: int, groups: int = 1) -> list[nn.Module]:
    return [nn.Conv1d(c_in, c_out, 1, groups=groups, bias=False), nn.BatchNorm1d(c_out), nn.ReLU()]


class VectorPool(nn.Module):
    """One VectorPool group: (query, support, features) -> (M, post_mlps[-1]).

    Args:
        input_channels: C of the support features; ``num_reduced_channels`` must divide it.
        num_local_voxel: (nx, ny, nz) sub-voxels; radius: R (OpenPCDet's MAX_NEIGHBOR_DISTANCE).
        local_aggregation_type: ``local_interpolation`` or ``voxel_random_choice``.
        num_channels_of_local_aggregation: channels per sub-voxel after the grouped conv.
        post_mlps: widths of the 1x1 conv + BN + ReLU layers after it.
        max_neighbors, neighbor_order: the cap on a query's cube and which points it keeps
            (:func:`cube_neighbors`; local interpolation only).
    Module names (``separate_local_aggregation_layer``, ``post_mlps``) are OpenPCDet's, so its
    weights load one to one.
    """

    def __init__(self, input_channels: int, num_local_voxel: Sequence[int], radius: float,
                 local_aggregation_type: str = "local_interpolation", num_reduced_channels: int | None = None,
                 num_channels_of_local_aggregation: int = 32, post_mlps: Sequence[int] = (128,),
                 max_neighbors: int = 1000, neighbor_order: str = "nearest") -> None:
        super().__init__()
        if local_aggregation_type not in LOCAL_AGGREGATION_TYPES:
            raise ValueError(f"local_aggregation_type={local_aggregation_type!r}: choose from {LOCAL_AGGREGATION_TYPES}")
        self.reduced = int(num_reduced_channels or input_channels)
        if input_channels % self.reduced:
            raise ValueError(f"VectorPool: input_channels={input_channels} is not a multiple of "
                             f"num_reduced_channels={self.reduced}")
        self.num_local_voxel = [int(n) for n in num_local_voxel]
        if neighbor_order not in NEIGHBOR_ORDERS:
            raise ValueError(f"neighbor_order={neighbor_order!r}: choose from {NEIGHBOR_ORDERS}")
        self.radius, self.kind, self.max_neighbors = float(radius), local_aggregation_type, int(max_neighbors)
        self.neighbor_order = neighbor_order
        self.total_voxels = self.num_local_voxel[0] * self.num_local_voxel[1] * self.num_local_voxel[2]
        extra = 9 if local_aggregation_type == "local_interpolation" else 3
        c_in = (self.reduced + extra) * self.total_voxels
        c_out = self.total_voxels * num_channels_of_local_aggregation
        self.separate_local_aggregation_layer = nn.Sequential(*_conv_bn_relu(c_in, c_out, self.total_voxels))
        layers: list[nn.Module] = []
        for c in post_mlps:
            layers += _conv_bn_relu(c_out, c)
            c_out = c
        self.post_mlps = nn.Sequential(*layers)
        self.out_channels = c_out
        for m in self.modules():
            if isinstance(m, nn.Conv1d):
                nn.init.kaiming_normal_(m.weight)

    def vectors(self, query: Tensor, support: Tensor, features: Tensor) -> Tensor:
        """One frame: (M, T * (C_red + 9 or 3)) vectors, sub-voxel major."""
        feats = features.view(features.shape[0], features.shape[1] // self.reduced, self.reduced).sum(1)
        if self.kind == "local_interpolation":
            vec = local_interpolation(query, support, feats, self.num_local_voxel, self.radius,
                                      max_neighbors=self.max_neighbors, neighbor_order=self.neighbor_order)
        else:
            vec = voxel_random_choice(query, support, feats, self.num_local_voxel, self.radius)
        return vec.reshape(query.shape[0], -1)

    def forward(self, query: Sequence[Tensor], support: Sequence[Tensor], features: Sequence[Tensor]) -> Tensor:
        """Per-frame lists of query (M_b, 3), support (N_b, 3), features (N_b, C) -> (sum M_b, C_out)."""
        vec = torch.cat([self.vectors(q, s, f) for q, s, f in zip(query, support, features)])
        x = self.separate_local_aggregation_layer(vec.t()[None])
        return self.post_mlps(x)[0].t()


class VectorPoolMSG(nn.Module):
    """Several :class:`VectorPool` groups (``layer_0``, ``layer_1``, ...), their outputs and the
    query xyz concatenated, then ``msg_post_mlps`` (OpenPCDet's ``VectorPoolAggregationModuleMSG``).

    Args:
        input_channels: C of the support features.
        groups: per group the :class:`VectorPool` keywords (``num_local_voxel``, ``radius``,
            ``post_mlps``); the shared ones (aggregation type, reduced channels, ...) are given here.
        msg_post_mlps: widths after the concatenation; ``out_channels`` is the last.
    """

    def __init__(self, input_channels: int, groups: Sequence[dict], msg_post_mlps: Sequence[int] = (128,),
                 local_aggregation_type: str = "local_interpolation", num_reduced_channels: int | None = None,
                 num_channels_of_local_aggregation: int = 32, max_neighbors: int = 1000,
                 neighbor_order: str = "nearest") -> None:
        super().__init__()
        if not groups:
            raise ValueError("VectorPoolMSG needs at least one group")
        self.num_groups, self.input_channels = len(groups), int(input_channels)
        c = 3
        for k, g in enumerate(groups):
            layer = VectorPool(input_channels, g["num_local_voxel"], g["radius"], local_aggregation_type,
                               num_reduced_channels, num_channels_of_local_aggregation, g["post_mlps"], max_neighbors,
                               neighbor_order)
            self.add_module(f"layer_{k}", layer)
            c += layer.out_channels
        layers: list[nn.Module] = []
        for w in msg_post_mlps:
            layers += _conv_bn_relu(c, w)
            c = w
        self.msg_post_mlps = nn.Sequential(*layers)
        self.out_channels = c

    def forward(self, query: Sequence[Tensor], support: Sequence[Tensor], features: Sequence[Tensor]) -> Tensor:
        """Per-frame lists (see :meth:`VectorPool.forward`) -> (sum M_b, out_channels)."""
        parts = [getattr(self, f"layer_{k}")(query, support, features) for k in range(self.num_groups)]
        x = torch.cat([torch.cat(list(query)), *parts], dim=1)          # xyz first, as OpenPCDet
        return self.msg_post_mlps(x.t()[None])[0].t()
