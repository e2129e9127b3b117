"""Speed of the detectors on the real KITTI frame 000134 (pytest-benchmark).

Targets (CPU, batch 1, KITTI PointPillars 432 x 496 grid, 2 threads): network forward (voxelize ->
head maps) <= 0.5 s in fp32 and <= 0.25 s in bf16; Pillar-Bin within 10 % of PointPillars;
voxelization no slower than spconv's PointToVoxel; a pointpillars_cpu training step at batch 2
~0.2-0.4 s. Run the timings with

    pytest tests/bench_models.py --benchmark-enable

Under the default ``--benchmark-disable`` each body runs once as a test (shapes only).
"""
from __future__ import annotations

import dataclasses

import pytest
import torch

from bench.synth.generate import simulate_frame
from bench.synth.sensors import get_sensor
from models.build import build_detector, compose_model
from models.encoders import voxelize
from models.encoders.voxelize import Voxelizer
from models.inference import InferenceDetector

PP_RANGE = [0.0, -39.68, -3.0, 69.12, 39.68, 1.0]


@pytest.fixture
def points(kitti_points: torch.Tensor) -> torch.Tensor:
    """KITTI frame 000134, (N, 4) x, y, z, r (skips when the shared samples are absent)."""
    return kitti_points


@pytest.fixture(autouse=True)
def _two_threads():
    n = torch.get_num_threads()
    torch.set_num_threads(2)      # the 2-core reference machine
    yield
    torch.set_num_threads(n)


def _fast(name: str, precision: str) -> InferenceDetector:
    torch.manual_seed(0)
    return InferenceDetector(build_detector(compose_model(name)).eval(), precision)


@pytest.mark.benchmark(group="voxelize-kitti-0.16m")
def test_voxelize_ours(benchmark, points):
    vz = Voxelizer(PP_RANGE, [0.16, 0.16, 4.0], 32, (16000, 40000)).eval()
    out = benchmark(vz, [points])
    assert out.features.shape[1:] == (32, 4) and len(out.coords) > 5000


@pytest.mark.benchmark(group="voxelize-kitti-0.16m")
def test_voxelize_spconv_reference(benchmark, points):
    pv = pytest.importorskip("spconv.pytorch.utils", reason="spconv not installed")
    gen = pv.PointToVoxel(vsize_xyz=[0.16, 0.16, 4.0], coors_range_xyz=PP_RANGE, num_point_features=4,
                          max_num_voxels=40000, max_num_points_per_voxel=32)
    v, _, _ = benchmark(gen, points)
    assert v.shape[1:] == (32, 4)


# SECOND's 3D voxels (5 points each): second_lite_cpu's 0.1 x 0.1 x 0.4 m and SECOND's own
# 0.05 x 0.05 x 0.1 m. These grids (5.6M, 90M cells) take the voxelizer's sort path.
SECOND_RANGE = [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]
SECOND_GRIDS = {"0.1x0.1x0.4": ([0.1, 0.1, 0.4], 20000), "0.05x0.05x0.1": ([0.05, 0.05, 0.1], 40000)}


@pytest.mark.benchmark(group="voxelize-kitti-second")
@pytest.mark.parametrize("grid, impl", [(g, i) for g in SECOND_GRIDS for i in ("ours", "spconv")]
                         + [("0.1x0.1x0.4", "ours-table")])
def test_voxelize_second_grid(benchmark, points, grid, impl, monkeypatch):
    """``ours-table`` forces the grid table at 5.6M cells: why the sort path takes grids over
    ``DENSE_TABLE_MAX_CELLS`` (the 90M-cell grid would need a 360 MB table)."""
    vs, cap = SECOND_GRIDS[grid]
    if impl.startswith("ours"):
        if impl == "ours-table":
            monkeypatch.setattr(voxelize, "DENSE_TABLE_MAX_CELLS", 1 << 30)
        run = Voxelizer(SECOND_RANGE, vs, 5, cap).eval()
        out = benchmark(run, [points])
        assert out.features.shape[1:] == (5, 4)
    else:
        pv = pytest.importorskip("spconv.pytorch.utils", reason="spconv not installed")
        gen = pv.PointToVoxel(vsize_xyz=vs, coors_range_xyz=SECOND_RANGE, num_point_features=4,
                              max_num_voxels=cap, max_num_points_per_voxel=5)
        v, _, _ = benchmark(gen, points)
        assert v.shape[1:] == (5, 4)


@pytest.mark.benchmark(group="forward-kitti-pointpillars", min_rounds=5, warmup=True)
@pytest.mark.parametrize("model, precision", [("pointpillars", "fp32"), ("pointpillars", "bf16"),
                                              ("pillarbin", "fp32"), ("pillarbin", "bf16")])
def test_network_forward(benchmark, points, model, precision):
    fast = _fast(model, precision)
    fast([points])                     # warm-up: oneDNN picks kernels on the first call
    out = benchmark(fast, [points])
    assert out[0].shape[0] == 1 and out[0].dtype == torch.float32


@pytest.mark.benchmark(group="forward-kitti-pointpillars", min_rounds=3)
def test_network_forward_eager_fp32(benchmark, points):
    """The plain module (BN unfolded, NCHW weights), for comparison with the fast path."""
    torch.manual_seed(0)
    det = build_detector(compose_model("pointpillars")).eval()

    def run():
        with torch.no_grad():
            return det([points])
    run()
    assert benchmark(run).cls.shape == (1, 18, 248, 216)


@pytest.mark.benchmark(group="train-step-pointpillars_cpu-b2", min_rounds=3)
def pointpillars_cpu_train_step(points: torch.Tensor):
    """One pointpillars_cpu training step at batch 2 (the frame and its mirror, one Car box),
    as a closure returning the detached loss."""
    torch.manual_seed(0)
    det = build_detector(compose_model("pointpillars_cpu")).train()
    opt = torch.optim.AdamW(det.parameters(), lr=1e-3)
    boxes, labels = torch.tensor([[20.0, 2.0, -0.9, 3.9, 1.6, 1.56, 0.3]]), torch.tensor([0])

    def step():
        loss = det.loss([points, points.flip(0)], [boxes, boxes], [labels, labels])["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.detach()
    return step


def test_train_step_pointpillars_cpu(benchmark, points):
    step = pointpillars_cpu_train_step(points)
    step()
    assert torch.isfinite(benchmark(step))


@pytest.mark.benchmark(group="train-step-memory-sampler")
@pytest.mark.parametrize("sampler", ["off", "list_children_every_sample", "list_children_every_1s"])
def test_train_step_under_peak_memory(benchmark, points, sampler):
    """What the loop's RSS sampler (bench.loop.memory.PeakMemory, open for the whole training
    phase) costs a pointpillars_cpu training step: listing the children at every 10 ms sample (the
    old sampler: a scan of every process on the machine) against once a second (the sampler now)."""
    from contextlib import nullcontext

    from bench.loop.memory import PeakMemory

    step = pointpillars_cpu_train_step(points)
    every = {"off": None, "list_children_every_sample": 0.0, "list_children_every_1s": 1.0}[sampler]
    with nullcontext() if every is None else PeakMemory(children_every_s=every):
        step()
        assert torch.isfinite(benchmark(step))


@pytest.mark.benchmark(group="voxelize-sort-kitti")
@pytest.mark.parametrize("impl", ["radix", "torch"])
def test_voxel_key_sort(benchmark, points, impl):
    """The voxelizer's largest step: stably sorting the frame's linear cell keys (0.16 m pillars)."""
    from models.encoders.voxelize import stable_argsort
    c = torch.floor((points[:, :2] - torch.tensor(PP_RANGE[:2])) / 0.16).long()
    keys = (c[:, 1] * 432 + c[:, 0]).clamp(0, 432 * 496)
    sort = (lambda: stable_argsort(keys, 432 * 496 + 1)) if impl == "radix" else \
        (lambda: torch.sort(keys, stable=True).indices)
    assert torch.equal(benchmark(sort), torch.sort(keys, stable=True).indices)


# SeSame's segmentation network on a whole 360-degree cloud (its painting stage): a simulated
# HDL-64E frame at KITTI's density cast all round (the shared KITTI frame is velodyne_reduced,
# cropped to the camera: nothing there to skip). Eval-mode predict classifies the points inside
# the front-facing range alone; "all points" is the same network classifying every point
# (forward's logits), the path before 2026-12-24.
@pytest.fixture(scope="module")
def cloud_360() -> torch.Tensor:
    sensor = dataclasses.replace(get_sensor("hdl64_10hz"), azimuth_fov_deg=360.0)   # the preset casts 162 deg
    return torch.from_numpy(simulate_frame(0, sensor, seed=0).scan.points[:, :4].copy())


def _segmenter():
    torch.manual_seed(0)
    return build_detector(compose_model("seg_pillar_cpu")).eval()


@pytest.mark.benchmark(group="segment-360")
def test_segment_predict_in_range_points(benchmark, cloud_360):
    net = _segmenter()
    inside = int(net._cells([cloud_360])[2].sum())
    assert len(cloud_360) > 50_000 and inside < 0.8 * len(cloud_360)   # a 360-degree cloud
    out = torch.no_grad()(benchmark)(net.predict, [cloud_360])
    assert out[0].shape == (len(cloud_360),)


@pytest.mark.benchmark(group="segment-360")
def test_segment_classify_all_points(benchmark, cloud_360):
    net = _segmenter()
    out = torch.no_grad()(benchmark)(lambda p: net.decode(p, *net._logits(p)), [cloud_360])
    assert out[0].shape == (len(cloud_360),)
