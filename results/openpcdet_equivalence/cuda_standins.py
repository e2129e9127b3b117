"""CPU versions of the OpenPCDet CUDA kernels PV-RCNN++ calls at test time, written here from
their sources (``pcdet/ops/pointnet2/pointnet2_stack/src/{sampling,vector_pool,interpolate}_gpu.cu``)
with the same argument contract (they fill the preallocated outputs), so that OpenPCDet's own
Python modules run end to end on a CPU. The kernels' per-thread loops over support points in
index order become masks and first-index reductions over chunks of query points. Scaffolding
for compare_pv_rcnn_pp.py, not harness code; these are slow (minutes a frame).
"""
from __future__ import annotations

import torch

CHUNK = 128


def _segments(cnt):
    starts = torch.cumsum(torch.as_tensor(cnt).long(), 0) - torch.as_tensor(cnt).long()
    return [(int(s), int(c)) for s, c in zip(starts, torch.as_tensor(cnt).long())]


def stack_farthest_point_sampling_wrapper(xyz, temp, xyz_batch_cnt, output, npoint):
    """stack_farthest_point_sampling_kernel: per segment, start at its first point, then the
    point farthest from the chosen set (first index on ties)."""
    out_off = 0
    for (s, n), m in zip(_segments(xyz_batch_cnt), torch.as_tensor(npoint).long().tolist()):
        pts = xyz[s:s + n].float()
        dist = torch.full((n,), 1e10, dtype=torch.float32)
        old = 0
        idx = [0]
        for _ in range(1, m):
            d = ((pts - pts[old]) ** 2).sum(1)
            dist = torch.minimum(d, dist)
            old = int(torch.argmax(dist))
            idx.append(old)
        output[out_off:out_off + m] = torch.tensor(idx[:m], dtype=output.dtype) + s
        out_off += m


def _pair_blocks(support_xyz, xyz_batch_cnt, new_xyz, new_xyz_batch_cnt):
    """(query rows, support slice start, support xyz) per chunk of query points of one frame."""
    for (qs, qn), (ss, sn) in zip(_segments(new_xyz_batch_cnt), _segments(xyz_batch_cnt)):
        sup = support_xyz[ss:ss + sn]
        for a in range(qs, qs + qn, CHUNK):
            rows = torch.arange(a, min(a + CHUNK, qs + qn))
            yield rows, ss, sup


def _inside(local, d, neighbor_type):
    if neighbor_type == 1:
        return (local * local).sum(-1) <= d * d
    return (local.abs() <= d).all(-1)


def _limit(mask, nsample):
    """Keep, per row, only the first nsample True entries (the kernels' break)."""
    if nsample is None or nsample <= 0:
        return mask
    return mask & (torch.cumsum(mask.int(), 1) <= nsample)


def vector_pool_wrapper(support_xyz, xyz_batch_cnt, support_features, new_xyz, new_xyz_batch_cnt,
                        new_features, new_local_xyz, point_cnt_of_grid, grouped_idxs,
                        nx, ny, nz, max_d, use_xyz, num_max_sum_points, nsample, neighbor_type, pooling_type):
    """vector_pool_kernel_stack. Returns the kernel's cum_sum (pairs recorded)."""
    T = nx * ny * nz
    c_in = support_features.shape[1]
    c_each = new_features.shape[1] // T
    gs = torch.tensor([max_d * 2 / nx, max_d * 2 / ny, max_d * 2 / nz], dtype=torch.float32)
    total = 0
    # channel i goes to slot i % c_each: avg sums channel groups; random choice assigns in i order (last group wins)
    group_sum = support_features.view(len(support_features), c_in // c_each, c_each).sum(1) if c_in % c_each == 0 else None
    last_group = support_features[:, c_in - c_each:] if c_in >= c_each else None
    for rows, ss, sup in _pair_blocks(support_xyz, xyz_batch_cnt, new_xyz, new_xyz_batch_cnt):
        local = sup[None, :, :] - new_xyz[rows][:, None, :]                     # (q, n, 3)
        mask = _inside(local, max_d, neighbor_type)
        g = torch.floor((local + max_d) / gs).long()
        gi = (g[..., 0] * ny * nz + g[..., 1] * nz + g[..., 2]).clamp(0, T - 1)   # (q, n)
        if pooling_type == 0:
            mask = _limit(mask, nsample)
            q, k = mask.nonzero(as_tuple=True)
            cell = gi[q, k]
            flat = rows[q] * T + cell
            cnt = point_cnt_of_grid.view(-1)
            cnt.index_add_(0, flat, torch.ones_like(flat, dtype=cnt.dtype))
            nf = new_features.view(-1, c_each)
            nf.index_add_(0, flat, group_sum[ss + k])
            if use_xyz:
                new_local_xyz.view(-1, 3).index_add_(0, flat, local[q, k])
            total += len(q)
        else:
            # the first point (index order) of each sub-voxel; the kernel also stops a row once
            # nsample or all T sub-voxels are taken, which does not change the first-per-cell choice
            n = sup.shape[0]
            key = torch.where(mask, gi, torch.full_like(gi, T))                   # T = outside
            first = torch.full((len(rows), T + 1), n, dtype=torch.long)
            first.scatter_reduce_(1, key, torch.arange(n).expand(len(rows), n), reduce="amin")
            first = first[:, :T]
            q, cell = (first < n).nonzero(as_tuple=True)
            k = first[q, cell]
            flat = rows[q] * T + cell
            point_cnt_of_grid.view(-1)[flat] = 1
            new_features.view(-1, c_each)[flat] = last_group[ss + k]
            if use_xyz:
                new_local_xyz.view(-1, 3)[flat] = local[q, k]
            total += len(q)
    return total


def query_stacked_local_neighbor_idxs_wrapper_stack(support_xyz, xyz_batch_cnt, new_xyz, new_xyz_batch_cnt,
                                                    stack_neighbor_idxs, start_len, cumsum, avg_len, max_d,
                                                    nsample, neighbor_type):
    """query_stacked_local_neighbor_idxs_kernel: per query point, the support points within the
    cube (or ball) in index order, at most 1000 (the kernel's temp buffer) and nsample."""
    lists = {}
    for rows, ss, sup in _pair_blocks(support_xyz, xyz_batch_cnt, new_xyz, new_xyz_batch_cnt):
        local = sup[None, :, :] - new_xyz[rows][:, None, :]
        mask = _inside(local, max_d, neighbor_type)
        mask = mask & (torch.cumsum(mask.int(), 1) <= 1000)
        mask = _limit(mask, nsample)
        for r, m in zip(rows.tolist(), mask):
            lists[r] = m.nonzero().flatten() + ss
    M = new_xyz.shape[0]
    max_thresh = avg_len * M
    off = 0
    for r in range(M):
        n = len(lists[r])
        start_len[r, 0], start_len[r, 1] = off, n
        if off < max_thresh:
            keep = min(n, max_thresh - off)
            stack_neighbor_idxs[off:off + keep] = lists[r][:keep].to(stack_neighbor_idxs.dtype)
        off += n
    cumsum[0] = off


def query_three_nn_by_stacked_local_idxs_wrapper_stack(support_xyz, new_xyz, grid_centers, grid_idxs, grid_dist2,
                                                       stack_neighbor_idxs, start_len, M, T):
    """query_three_nn_by_stacked_local_idxs_kernel: the 3 nearest of each query point's neighbour
    list to each grid centre (strict <: the earlier one in the list wins ties); fewer than 3:
    the nearest repeated; none: index -1, distance 1e40 (stored as float: inf)."""
    for r in range(M):
        s, n = int(start_len[r, 0]), int(start_len[r, 1])
        if n == 0:
            grid_idxs[r] = -1
            grid_dist2[r] = float(1e40)
            continue
        nb = stack_neighbor_idxs[s:s + n].long()
        d = ((grid_centers[r][:, None, :] - support_xyz[nb][None, :, :]) ** 2).sum(-1)   # (T, n)
        k = min(3, n)
        # stable sort = first in list order on ties, as the kernel's strict comparisons
        order = torch.sort(d, dim=1, stable=True).indices[:, :k]
        dd = torch.gather(d, 1, order)
        ii = nb[order]
        if k < 3:
            dd = torch.cat([dd, dd[:, :1].expand(-1, 3 - k)], 1)
            ii = torch.cat([ii, ii[:, :1].expand(-1, 3 - k)], 1)
        grid_dist2[r] = dd
        grid_idxs[r] = ii.to(grid_idxs.dtype)


def three_interpolate_wrapper(features, idx, weight, output):
    """three_interpolate_kernel_stack: output = sum_k weight[:, k] * features[idx[:, k]]."""
    output.copy_((features[idx.long()] * weight[..., None]).sum(1))


def install(module):
    for name in ("stack_farthest_point_sampling_wrapper", "vector_pool_wrapper",
                 "query_stacked_local_neighbor_idxs_wrapper_stack",
                 "query_three_nn_by_stacked_local_idxs_wrapper_stack", "three_interpolate_wrapper"):
        setattr(module, name, globals()[name])
    torch.cuda.IntTensor = lambda *size: torch.zeros(*size, dtype=torch.int32)
    torch.cuda.FloatTensor = lambda *size: torch.zeros(*size, dtype=torch.float32)
