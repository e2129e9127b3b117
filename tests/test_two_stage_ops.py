"""models.two_stage.ops against direct references (Python loops over points / boxes / samples).

Each reference is the textbook statement of the operation, written the slow way, so the
vectorized code is checked on random data rather than against a copy of itself.
"""
from __future__ import annotations

import math

import pytest
import torch

from bench.geometry.iou import bev_iou, iou3d
from models.two_stage import ops

pytestmark = pytest.mark.usefixtures("one_thread")

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _boxes(gen: torch.Generator, m: int, spread: float = 4.0) -> torch.Tensor:
    centre = (torch.rand(m, 3, generator=gen) - 0.5) * 2 * spread
    size = torch.rand(m, 3, generator=gen) * 3 + 0.5
    yaw = (torch.rand(m, 1, generator=gen) - 0.5) * 2 * math.pi
    return torch.cat([centre, size, yaw], dim=1)


def _inside_ref(p: torch.Tensor, b: torch.Tensor) -> bool:
    """Point in box, one pair: rotate the offset by -yaw and compare with the half sizes."""
    dx, dy, dz = (p[:3] - b[:3]).tolist()
    c, s = math.cos(float(b[6])), math.sin(float(b[6]))
    lx, ly = dx * c + dy * s, -dx * s + dy * c
    return abs(lx) <= b[3] / 2 and abs(ly) <= b[4] / 2 and abs(dz) <= b[5] / 2


@pytest.mark.parametrize("device", DEVICES)
def test_points_in_boxes_and_first_box_match_a_pair_loop(device):
    gen = torch.Generator().manual_seed(0)
    boxes = _boxes(gen, 7)
    points = (torch.rand(600, 4, generator=gen) - 0.5) * 8
    # Overlapping boxes, so "first box" is tested where two boxes hold a point.
    boxes[1, :3] = boxes[0, :3] + 0.3
    ref = torch.tensor([[_inside_ref(p, b) for b in boxes] for p in points])
    assert ref.any(dim=1).sum() > 20 and (ref.sum(dim=1) > 1).any()
    got = ops.points_in_boxes(points.to(device), boxes.to(device)).cpu()
    assert torch.equal(got, ref)
    first_ref = torch.tensor([next((j for j in range(len(boxes)) if row[j]), -1) for row in ref.tolist()])
    assert torch.equal(ops.points_in_boxes_first(points.to(device), boxes.to(device)).cpu(), first_ref)


def test_points_in_boxes_first_chunks_and_empty(monkeypatch):
    gen = torch.Generator().manual_seed(1)
    boxes, points = _boxes(gen, 5), (torch.rand(300, 3, generator=gen) - 0.5) * 10
    whole = ops.points_in_boxes_first(points, boxes)
    monkeypatch.setattr(ops, "_PAIRS", 7)          # chunks of one point: same answer
    assert torch.equal(ops.points_in_boxes_first(points, boxes), whole)
    assert torch.equal(ops.points_in_boxes_first(points, boxes[:0]), torch.full((300,), -1))
    with pytest.raises(ValueError, match="boxes must be"):
        ops.points_in_boxes_first(points, boxes[:, :6])


def _fps_ref(points: torch.Tensor, k: int) -> list[int]:
    """Farthest point sampling, loops over samples and points; distances start at 1e10."""
    pts = points[:, :3].tolist()
    nearest = [1e10] * len(pts)
    chosen, last = [0], 0
    while len(chosen) < min(k, len(pts)):
        for i, p in enumerate(pts):
            d = sum((p[a] - pts[last][a]) ** 2 for a in range(3))
            nearest[i] = min(nearest[i], d)
        last = max(range(len(pts)), key=lambda i: (nearest[i], -i))   # largest, lowest index on ties
        chosen.append(last)
    while len(chosen) < k:                                           # tiled as VoxelSetAbstraction does
        chosen.append(chosen[len(chosen) % len(pts)])
    return chosen


@pytest.mark.parametrize("device", DEVICES)
def test_farthest_point_sample_matches_the_loop(device):
    gen = torch.Generator().manual_seed(2)
    points = torch.randn(200, 3, generator=gen, dtype=torch.float64) * 5
    got = ops.farthest_point_sample(points.to(device), 40).cpu()
    assert got.tolist() == _fps_ref(points, 40)
    assert got[0] == 0 and len(set(got.tolist())) == 40


def test_farthest_point_sample_with_fewer_points_than_samples_tiles_them():
    points = torch.tensor([[0.0, 0, 0], [10, 0, 0], [0, 3, 0]])
    got = ops.farthest_point_sample(points, 8)
    # 0 first, then the farthest (1), then 2; then that order again.
    assert got.tolist() == [0, 1, 2, 0, 1, 2, 0, 1] == _fps_ref(points, 8)
    assert ops.farthest_point_sample(points, 0).numel() == 0
    with pytest.raises(ValueError, match="no points"):
        ops.farthest_point_sample(points[:0], 4)


def _ball_ref(centers: torch.Tensor, points: torch.Tensor, radius: float, k: int):
    idx, valid = [], []
    for c in centers.tolist():
        hits = [i for i, p in enumerate(points.tolist())
                if sum((c[a] - p[a]) ** 2 for a in range(3)) < radius ** 2][:k]
        idx.append(hits + [hits[0] if hits else 0] * (k - len(hits)))
        valid.append([True] * len(hits) + [False] * (k - len(hits)))
    return torch.tensor(idx), torch.tensor(valid)


@pytest.mark.parametrize("device", DEVICES)
def test_ball_query_matches_the_loop(device, monkeypatch):
    gen = torch.Generator().manual_seed(3)
    points = torch.rand(300, 4, generator=gen) * 6
    centers = torch.cat([torch.rand(40, 3, generator=gen) * 6, torch.full((2, 3), 100.0)])   # two empty balls
    ref_idx, ref_valid = _ball_ref(centers, points, 1.0, 8)
    assert ref_valid.all(dim=1).any() and (~ref_valid.all(dim=1) & ref_valid[:, 0]).any()   # full and partial
    idx, valid = ops.ball_query(centers.to(device), points.to(device), 1.0, 8)
    assert torch.equal(idx.cpu(), ref_idx) and torch.equal(valid.cpu(), ref_valid)
    assert not valid[-2:].any() and (idx[-2:] == 0).all()
    monkeypatch.setattr(ops, "_PAIRS", 1)            # one centre per chunk: same answer
    idx1, valid1 = ops.ball_query(centers.to(device), points.to(device), 1.0, 8)
    assert torch.equal(idx1, idx) and torch.equal(valid1, valid)


def test_ball_query_over_many_chunks_matches_a_dense_reference():
    """Centres in many x-ordered chunks (and on a scene wider than a window): same as the dense test."""
    gen = torch.Generator().manual_seed(6)
    points = torch.rand(3000, 3, generator=gen, dtype=torch.float64) * torch.tensor([40.0, 10.0, 2.0], dtype=torch.float64)
    centers = points[torch.randperm(3000, generator=gen)[:700]] + 0.05
    idx, valid = ops.ball_query(centers, points, 0.6, 5)
    inside = ((centers[:, None, :] - points[None]) ** 2).sum(-1) < 0.36            # all pairs, no window
    count = inside.sum(1).clamp(max=5)
    first = torch.where(inside, torch.arange(3000), 3000).sort(dim=1).values[:, :5]   # first 5 hits in index order
    want = torch.where(torch.arange(5) < count[:, None], first, torch.where(count[:, None] > 0, first[:, :1], 0))
    assert torch.equal(idx, want) and torch.equal(valid.sum(1), count)
    assert (count == 5).sum() > 100 and (count < 5).sum() > 10


def test_roi_grid_points_match_the_box_frame_loop():
    gen = torch.Generator().manual_seed(4)
    rois = _boxes(gen, 3)
    g = 3
    got = ops.roi_grid_points(rois, g)
    assert got.shape == (3, 27, 3)
    for r, roi in enumerate(rois.tolist()):
        c, s = math.cos(roi[6]), math.sin(roi[6])
        row = 0
        for i in range(g):
            for j in range(g):
                for l in range(g):
                    lx, ly, lz = [((n + 0.5) / g - 0.5) * roi[3 + a] for a, n in enumerate((i, j, l))]
                    want = [roi[0] + lx * c - ly * s, roi[1] + lx * s + ly * c, roi[2] + lz]
                    assert got[r, row].tolist() == pytest.approx(want, abs=1e-5)
                    row += 1
    # Every grid point lies inside its own RoI.
    assert all(ops.points_in_boxes(got[r], rois[r:r + 1]).all() for r in range(3))


def test_iou_names_are_the_geometry_ones():
    gen = torch.Generator().manual_seed(5)
    a, b = _boxes(gen, 4, spread=1.0), _boxes(gen, 5, spread=1.0)
    assert ops.boxes_iou3d is iou3d and ops.boxes_bev_iou is bev_iou
    assert (ops.boxes_iou3d(a, b) > 0).any()
