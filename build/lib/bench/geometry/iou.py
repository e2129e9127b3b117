"""Exact overlaps of boxes: rotated bird's-eye-view IoU, 3D IoU and 2D image-box IoU.

Boxes follow :mod:`bench.geometry.boxes`: LiDAR rows ``(x, y, z, l, w, h, yaw)`` with the
geometric centre, z up. The BEV footprint is the rectangle ``bev_corners`` gives; the exact
intersection of two footprints is a convex polygon whose vertices are (a) corners of one box
inside the other and (b) crossings of their edges. We collect all 24 candidates per pair, mask
the invalid ones, order the valid ones by angle about their centroid and apply the shoelace
formula, all as batched tensor ops (no Python loop over boxes). Maths runs in float64 (the
KITTI devkit uses double precision) and results come back in the input's dtype.

``bev_iou`` / ``iou3d`` first prune pairs whose bounding circles (radius half the footprint's
diagonal) do not overlap, so only plausible pairs pay for the exact clipping.
"""
from __future__ import annotations

import torch
from torch import Tensor

from bench.geometry.boxes import bev_corners

_EPS = 1e-9
_PAIR_CHUNK = 1 << 16  # pairs clipped at once: bounds memory (~24 * 2 * 8 bytes * a few per pair)


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """z of the 2D cross product of (..., 2) vectors."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _inside(points: Tensor, poly: Tensor) -> Tensor:
    """(K, P, 2) points vs (K, 4, 2) counter-clockwise convex polygons -> (K, P) bool
    (on the boundary counts as inside, with a tolerance relative to the edge length)."""
    start = poly[:, None, :, :]                                   # (K, 1, 4, 2)
    edge = torch.roll(poly, -1, dims=1)[:, None] - start          # (K, 1, 4, 2)
    rel = points[:, :, None, :] - start                           # (K, P, 4, 2)
    tol = _EPS * edge.norm(dim=-1).clamp_min(1.0)
    return (_cross(edge, rel) >= -tol).all(dim=-1)


def _edge_crossings(pa: Tensor, pb: Tensor) -> tuple[Tensor, Tensor]:
    """Crossings of every edge of ``pa`` (K, 4, 2) with every edge of ``pb`` -> points
    (K, 16, 2) and validity (K, 16). Parallel edges give no crossing (their shared segment's
    end points are already corners-inside-the-other-box)."""
    p = pa[:, :, None, :]                                          # (K, 4, 1, 2)
    r = (torch.roll(pa, -1, dims=1) - pa)[:, :, None, :]
    q = pb[:, None, :, :]                                          # (K, 1, 4, 2)
    s = (torch.roll(pb, -1, dims=1) - pb)[:, None, :, :]
    denom = _cross(r, s)                                           # (K, 4, 4)
    qp = q - p
    ok = denom.abs() > _EPS
    safe = torch.where(ok, denom, torch.ones_like(denom))
    t = _cross(qp, s) / safe
    u = _cross(qp, r) / safe
    valid = ok & (t >= -_EPS) & (t <= 1 + _EPS) & (u >= -_EPS) & (u <= 1 + _EPS)
    pts = p + t[..., None] * r
    return pts.reshape(pa.shape[0], 16, 2), valid.reshape(pa.shape[0], 16)


def _polygon_area(points: Tensor, valid: Tensor) -> Tensor:
    """Area of the convex hull-ordered polygon of the valid rows of (K, P, 2) -> (K,)."""
    n_valid = valid.sum(dim=1)
    w = valid.to(points.dtype)
    centroid = (points * w[..., None]).sum(dim=1) / n_valid.clamp_min(1)[:, None].to(points.dtype)
    rel = points - centroid[:, None, :]
    angle = torch.atan2(rel[..., 1], rel[..., 0])
    angle = torch.where(valid, angle, torch.full_like(angle, 10.0))  # invalid rows sort last
    order = angle.argsort(dim=1)
    rel = torch.gather(rel, 1, order[..., None].expand_as(rel))
    valid_sorted = torch.gather(valid, 1, order)
    # Invalid rows repeat the first vertex: zero-length edges add nothing to the shoelace sum.
    rel = torch.where(valid_sorted[..., None], rel, rel[:, :1, :])
    area = 0.5 * _cross(rel, torch.roll(rel, -1, dims=1)).sum(dim=1).abs()
    return torch.where(n_valid >= 3, area, torch.zeros_like(area))


def _intersection_chunk(a: Tensor, b: Tensor) -> Tensor:
    ca, cb = bev_corners(a), bev_corners(b)                        # (K, 4, 2) ccw
    cross_pts, cross_ok = _edge_crossings(ca, cb)
    pts = torch.cat([ca, cb, cross_pts], dim=1)                    # (K, 24, 2)
    ok = torch.cat([_inside(ca, cb), _inside(cb, ca), cross_ok], dim=1)
    return _polygon_area(pts, ok)


def bev_intersection_pairs(a: Tensor, b: Tensor) -> Tensor:
    """Exact BEV intersection area of box pairs.

    Args:
        a, b: (K, 7) LiDAR boxes (only x, y, l, w, yaw are read); row i of ``a`` pairs with row i of ``b``.
    Returns:
        (K,) intersection areas in m^2, dtype of ``a``.
    """
    if a.shape != b.shape or a.dim() != 2 or a.shape[1] < 7:
        raise ValueError(f"bev_intersection_pairs wants two (K, 7) tensors, got {tuple(a.shape)} and {tuple(b.shape)}")
    out_dtype = a.dtype if a.is_floating_point() else torch.float32
    a64, b64 = a.to(torch.float64), b.to(torch.float64)
    parts = [_intersection_chunk(a64[i:i + _PAIR_CHUNK], b64[i:i + _PAIR_CHUNK])
             for i in range(0, a.shape[0], _PAIR_CHUNK)]
    if not parts:
        return a.new_zeros(0, dtype=out_dtype)
    return torch.cat(parts).to(out_dtype)


def _candidate_pairs(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Index pairs (i, j) whose BEV bounding circles overlap (the only ones that can intersect)."""
    ra = 0.5 * torch.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * torch.hypot(b[:, 3], b[:, 4])
    dist = (a[:, None, :2] - b[None, :, :2]).norm(dim=-1)          # (N, M)
    near = dist < (ra[:, None] + rb[None, :])
    idx = near.nonzero(as_tuple=True)
    return idx[0], idx[1]


def _pairwise(a: Tensor, b: Tensor, with_height: bool) -> Tensor:
    if a.dim() != 2 or b.dim() != 2 or a.shape[-1] < 7 or b.shape[-1] < 7:
        raise ValueError(f"IoU wants (N, 7) and (M, 7) boxes, got {tuple(a.shape)} and {tuple(b.shape)}")
    out_dtype = a.dtype if a.is_floating_point() else torch.float32
    a64, b64 = a.to(torch.float64), b.to(torch.float64)
    out = torch.zeros((a.shape[0], b.shape[0]), dtype=torch.float64, device=a.device)
    i, j = _candidate_pairs(a64, b64)
    if i.numel() == 0:
        return out.to(out_dtype)
    pa, pb = a64[i], b64[j]
    inter = bev_intersection_pairs(pa, pb)
    if with_height:
        top = torch.minimum(pa[:, 2] + pa[:, 5] / 2, pb[:, 2] + pb[:, 5] / 2)
        bottom = torch.maximum(pa[:, 2] - pa[:, 5] / 2, pb[:, 2] - pb[:, 5] / 2)
        inter = inter * (top - bottom).clamp_min(0)
        size_a = pa[:, 3] * pa[:, 4] * pa[:, 5]
        size_b = pb[:, 3] * pb[:, 4] * pb[:, 5]
    else:
        size_a = pa[:, 3] * pa[:, 4]
        size_b = pb[:, 3] * pb[:, 4]
    union = (size_a + size_b - inter).clamp_min(1e-12)
    out[i, j] = (inter / union).clamp(0.0, 1.0)
    return out.to(out_dtype)


def bev_iou(a: Tensor, b: Tensor) -> Tensor:
    """Exact rotated bird's-eye-view IoU.

    Args:
        a: (N, 7) LiDAR boxes; b: (M, 7) LiDAR boxes.
    Returns:
        (N, M) IoU of the footprints in [0, 1], dtype of ``a``, device of ``a``.
    """
    return _pairwise(a, b, with_height=False)


def iou3d(a: Tensor, b: Tensor) -> Tensor:
    """Exact 3D IoU of upright boxes: BEV intersection area x overlap along z over the union volume.

    Args:
        a: (N, 7) LiDAR boxes; b: (M, 7) LiDAR boxes (z is the geometric centre, h along +z).
    Returns:
        (N, M) IoU in [0, 1], dtype and device of ``a``.
    """
    return _pairwise(a, b, with_height=True)


def image_iou(a: Tensor, b: Tensor, criterion: int = -1) -> Tensor:
    """Overlap of axis-aligned image boxes as the KITTI devkit's ``boxoverlap`` computes it.

    Args:
        a: (N, 4) boxes (left, top, right, bottom) in pixels; b: (M, 4).
        criterion: -1 intersection over union; 0 intersection over the area of ``a``;
            1 intersection over the area of ``b``.
    Returns:
        (N, M) overlap in the dtype of ``a`` (pass float64 to reproduce the devkit's doubles).
        Pairs with no intersection give 0 (the devkit returns 0 before dividing).
    """
    if criterion not in (-1, 0, 1):
        raise ValueError(f"criterion must be -1, 0 or 1, got {criterion}")
    a = a if a.is_floating_point() else a.to(torch.float32)
    b = b.to(a)
    left = torch.maximum(a[:, None, 0], b[None, :, 0])
    top = torch.maximum(a[:, None, 1], b[None, :, 1])
    right = torch.minimum(a[:, None, 2], b[None, :, 2])
    bottom = torch.minimum(a[:, None, 3], b[None, :, 3])
    w, h = right - left, bottom - top
    inter = w * h
    area_a = ((a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]))[:, None]
    area_b = ((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]))[None, :]
    if criterion == -1:
        denom = area_a + area_b - inter
    elif criterion == 0:
        denom = area_a.expand_as(inter)
    else:
        denom = area_b.expand_as(inter)
    ok = (w > 0) & (h > 0)
    safe = torch.where(ok, denom, torch.ones_like(denom))
    return torch.where(ok, inter / safe, torch.zeros_like(inter))
