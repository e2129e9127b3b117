"""Voxelizer: equals spconv's PointToVoxel (first-seen voxel order, first points kept), batching,
train-time random sampling, caps with counted warnings, empty and out-of-range clouds."""
from __future__ import annotations

import logging
from contextlib import contextmanager

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import models.encoders.voxelize as voxelize_module
from models.encoders.voxelize import Voxelizer, first_point_of_cell, grid_shape_of

PP_RANGE = [0.0, -39.68, -3.0, 69.12, 39.68, 1.0]
PILLAR = [0.16, 0.16, 4.0]


# The two ways to find each cell's first point: a table over the grid (pillar grids) and a sort
# of the cell keys (big 3D grids). Every equality test below runs both.
STRATEGIES = ["table", "sort"]


@contextmanager
def _strategy(name: str):
    saved = voxelize_module.DENSE_TABLE_MAX_CELLS
    voxelize_module.DENSE_TABLE_MAX_CELLS = saved if name == "table" else 0
    try:
        yield
    finally:
        voxelize_module.DENSE_TABLE_MAX_CELLS = saved


def _spconv(points, vs, rng, max_points, max_voxels):
    pv = pytest.importorskip("spconv.pytorch.utils", reason="spconv not installed (pip install spconv)")
    gen = pv.PointToVoxel(vsize_xyz=vs, coors_range_xyz=rng, num_point_features=points.shape[1],
                          max_num_voxels=max_voxels, max_num_points_per_voxel=max_points)
    v, c, n = gen(points)
    return v, c.long(), n.long()


def _assert_same(ours, ref):
    v, c, n = ref
    assert ours.features.shape == v.shape
    assert torch.equal(ours.coords[:, 1:], c)
    assert torch.equal(ours.num_points, n)
    assert torch.equal(ours.features, v)


@pytest.mark.parametrize("strategy", STRATEGIES)
@pytest.mark.parametrize("max_voxels", [40000, 2500])
def test_equals_spconv_on_real_frame(max_voxels, strategy, caplog, kitti_points):
    pts = kitti_points
    vz = Voxelizer(PP_RANGE, PILLAR, 32, (16000, max_voxels)).eval()
    with caplog.at_level(logging.WARNING), _strategy(strategy):
        out = vz([pts])
    _assert_same(out, _spconv(pts, PILLAR, PP_RANGE, 32, max_voxels))
    assert out.grid_shape == (1, 496, 432)
    assert (out.coords[:, 0] == 0).all()
    capped = len(out.coords) == max_voxels
    assert capped == (max_voxels == 2500)          # the real frame has ~6k pillars
    assert vz.capped_frames == int(capped)
    assert ("max_voxels=2500" in caplog.text) == capped


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_equals_spconv_voxels_small_cap_per_voxel(strategy, kitti_points):
    """3D voxels (SECOND grid) and a per-voxel cap that bites: the first points in input order stay."""
    pts = kitti_points
    rng, vs = [0.0, -40.0, -3.0, 70.4, 40.0, 1.0], [0.2, 0.2, 0.4]
    with _strategy(strategy):
        out = Voxelizer(rng, vs, 3, 40000).eval()([pts])
    ref = _spconv(pts, vs, rng, 3, 40000)
    assert (ref[2] == 3).any()
    _assert_same(out, ref)


@settings(max_examples=25, deadline=None)
@given(n=st.integers(0, 400), seed=st.integers(0, 2**16), max_points=st.integers(1, 6),
       max_voxels=st.integers(1, 300), strategy=st.sampled_from(STRATEGIES))
def test_equals_spconv_random(n, seed, max_points, max_voxels, strategy):
    g = torch.Generator().manual_seed(seed)
    rng, vs = [-2.0, -2.0, -1.0, 2.0, 2.0, 1.0], [0.5, 0.5, 1.0]
    # Points on a coarse lattice of cell centres and beyond the range (some out), many collisions.
    pts = torch.cat([(torch.randint(-10, 10, (n, 3), generator=g).float() * 0.25 + 0.125),
                     torch.rand(n, 1, generator=g)], dim=1)
    with _strategy(strategy):
        out = Voxelizer(rng, vs, max_points, max_voxels).eval()([pts])
    if n == 0:
        assert out.features.shape == (0, max_points, 4)
        return
    ref = _spconv(pts, vs, rng, max_points, max_voxels)
    _assert_same(out, ref)


@pytest.mark.parametrize("strategy", STRATEGIES)
@pytest.mark.parametrize("ns, capped", [((300, 0, 500), 4), ((0, 300, 500, 0), 4), ((20, 500), 2)])
def test_batch_equals_frames_one_by_one(strategy, ns, capped):
    g = torch.Generator().manual_seed(0)
    rng, vs = [0.0, -4.0, -2.0, 8.0, 4.0, 2.0], [0.5, 0.5, 4.0]
    clouds = [torch.rand(n, 4, generator=g) * torch.tensor([9.0, 9.0, 4.0, 1.0]) - torch.tensor([0.5, 4.5, 2.0, 0.0])
              for n in ns]
    vz = Voxelizer(rng, vs, 4, 40).eval()
    with _strategy(strategy):
        batch = vz(clouds)
    start = 0
    for b, cloud in enumerate(clouds):
        one = vz([cloud])
        sel = batch.coords[:, 0] == b
        idx = torch.nonzero(sel).squeeze(1)
        assert torch.equal(idx, torch.arange(start, start + len(idx)))   # frames stay contiguous
        start += len(idx)
        assert torch.equal(batch.coords[sel, 1:], one.coords[:, 1:])
        assert torch.equal(batch.features[sel], one.features)
        assert torch.equal(batch.num_points[sel], one.num_points)
    assert batch.batch_size == len(ns)
    assert vz.capped_frames == capped   # frames over 40 voxels, counted in the batch and alone


def test_train_mode_keeps_the_first_points_too():
    # 50 points in one pillar, cap 8: both modes keep the first 8 in input order (train-time
    # randomness is the training dataset's point shuffle; see test_dataset), so a shuffled
    # cloud keeps a random 8 of the 50.
    pts = torch.zeros(50, 4)
    pts[:, 0] = 0.05 + 0.001 * torch.arange(50)
    pts[:, 3] = torch.arange(50).float()
    vz = Voxelizer([0.0, 0.0, -1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 2.0], 8, (4, 4))
    assert vz.eval()([pts]).features[0, :, 3].tolist() == list(range(8))
    assert vz.train()([pts]).features[0, :, 3].tolist() == list(range(8))
    g = torch.Generator().manual_seed(0)
    draws = [vz([pts[torch.randperm(50, generator=g)]]).features[0, :, 3] for _ in range(5)]
    assert all(d.unique().numel() == 8 for d in draws)
    assert len({tuple(sorted(d.tolist())) for d in draws}) > 1


def test_features_keep_the_cloud_dtype():
    pts = torch.rand(100, 4, dtype=torch.float64) * 4
    vz = Voxelizer([0.0, 0.0, 0.0, 4.0, 4.0, 4.0], [1.0, 1.0, 4.0], 3, 100)
    v64, v32 = vz([pts]), vz([pts.float()])
    assert v64.features.dtype == torch.float64 and v32.features.dtype == torch.float32
    assert torch.equal(v64.coords, v32.coords) and torch.allclose(v64.features.float(), v32.features)


def test_train_mode_keeps_voxel_order_and_coords():
    g = torch.Generator().manual_seed(1)
    pts = torch.rand(400, 4, generator=g) * 4
    vz = Voxelizer([0.0, 0.0, 0.0, 4.0, 4.0, 4.0], [1.0, 1.0, 4.0], 3, 100)
    a = vz.eval()([pts])
    b = vz.train()([pts])
    assert torch.equal(a.coords, b.coords) and torch.equal(a.num_points, b.num_points)


def test_empty_and_out_of_range_clouds_give_no_voxels():
    vz = Voxelizer(PP_RANGE, PILLAR, 32, (16000, 40000)).eval()
    # Out of range, on the upper bound, NaN, and far enough to overflow an int32 cell index.
    far = torch.tensor([[-5.0, 0.0, 0.0, 0.5], [100.0, 0.0, 0.0, 0.1], [10.0, 0.0, 5.0, 0.2], [69.12, 0.0, 0.0, 0.0],
                        [float("nan"), 0.0, 0.0, 0.0], [10.0, float("nan"), 0.0, 0.0],
                        [0.16 * 2**32 + 1.0, 0.0, 0.0, 0.0], [1e30, 1e30, 0.0, 0.0]])
    for clouds in ([torch.zeros(0, 4)], [far], [torch.zeros(0, 4), far]):
        out = vz(clouds)
        assert out.features.shape == (0, 32, 4) and out.coords.shape == (0, 4) and out.num_points.shape == (0,)
        assert out.batch_size == len(clouds)


def test_bad_input_is_named():
    vz = Voxelizer(PP_RANGE, PILLAR, 32, 100)
    with pytest.raises(ValueError, match="point cloud 1 has shape"):
        vz([torch.zeros(3, 4), torch.zeros(3, 5)])
    with pytest.raises(ValueError, match="empty batch"):
        vz([])
    with pytest.raises(ValueError, match="empty grid"):
        grid_shape_of([0, 0, 0, 0, 1, 1], [0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="max_voxels"):
        Voxelizer(PP_RANGE, PILLAR, 32, (1, 2, 3))


@pytest.mark.parametrize("n, bound", [(1, 1), (50, 3), (2000, 300), (5000, 70_000)])
def test_first_point_of_cell_both_ways(n, bound):
    g = torch.Generator().manual_seed(n)
    lin = torch.randint(0, bound + 1, (n,), generator=g)          # bound: the sentinel cell
    want = torch.tensor([n if k == bound else int(torch.nonzero(lin == k)[0]) for k in lin.tolist()])
    for strategy in STRATEGIES:
        with _strategy(strategy):
            assert torch.equal(first_point_of_cell(lin, bound).long(), want), strategy


@pytest.mark.parametrize("bound", [2, 300, 70_000, 5_000_000_000])
def test_stable_argsort_equals_torch_stable_sort(bound):
    from models.encoders.voxelize import stable_argsort
    g = torch.Generator().manual_seed(bound % 1000)
    keys = torch.randint(0, bound, (5000,), generator=g)
    keys[::7] = keys[0]                                       # many ties: their order must be kept
    assert torch.equal(stable_argsort(keys, bound), torch.sort(keys, stable=True).indices)
