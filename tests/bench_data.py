"""Speed of the data layer (pytest-benchmark; target: one frame with labels and calib <= 5 ms).

Run the timings with ``pytest tests/bench_data.py --benchmark-enable``; under the default
``--benchmark-disable`` each body runs once as a test.
"""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from bench.data import kitti
from bench.data.dataset import KittiDataset
from bench.data.types import CLASS_NAMES

RANGE = (0, -39.68, -3, 69.12, 39.68, 1)


def _read_frame(paths: dict[str, Path]):
    return kitti.read_points(paths["points"]), kitti.read_label(paths["label"]), kitti.read_calib(paths["calib"])


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    """One frame of the real simulator (HDL-64E preset: ~115k points, a full 64-beam scan)."""
    from bench.synth import generate

    root = tmp_path_factory.mktemp("synth1")
    generate(out_dir=root, num_frames=2, sensor="hdl64", seed=0, workers=1, progress=False)
    return root


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # a data-loader worker's setting
    yield
    torch.set_num_threads(n)


@pytest.mark.benchmark(group="data-read")
def test_read_real_frame(benchmark, kitti_root):
    paths = kitti.frame_paths(kitti_root, "val", "000134", "velodyne_reduced")
    points, objs, calib = benchmark(_read_frame, paths)
    assert points.shape == (19097, 4) and len(objs) == 17 and calib.P2.shape == (3, 4)


@pytest.mark.benchmark(group="data-read")
def test_read_synth_frame(benchmark, synth_root):
    frame_id = kitti.read_split(synth_root, "train")[0]
    points, objs, _ = benchmark(_read_frame, kitti.frame_paths(synth_root, "train", frame_id))
    assert len(points) > 50_000 and len(objs) > 0


@pytest.mark.benchmark(group="data-sample")
def test_sample_real_frame(benchmark, kitti_root):
    ds = KittiDataset(kitti_root, "val", CLASS_NAMES, RANGE, velodyne_dir="velodyne_reduced")
    s = benchmark(ds.__getitem__, 0)
    assert s.boxes.shape == (15, 7)


@pytest.mark.benchmark(group="data-sample")
def test_sample_synth_frame(benchmark, synth_root):
    ds = KittiDataset(synth_root, "train", CLASS_NAMES, RANGE)
    s = benchmark(ds.__getitem__, 0)
    assert len(s.points) > 50_000


@pytest.mark.benchmark(group="data-sample")
def test_sample_synth_frame_augmented(benchmark, synth_root):
    """Train-time sample: GT sampling + flip/rotate/scale + crop (informational, no target)."""
    from bench.data.augment import GlobalAugment

    ds = KittiDataset(synth_root, "train", CLASS_NAMES, RANGE, augment=GlobalAugment(), seed=0,
                      gt_sampling={"sample_counts": {"Car": 15, "Pedestrian": 10, "Cyclist": 10},
                                   "min_points": {"Car": 5, "Pedestrian": 5, "Cyclist": 5}})
    s = benchmark(ds.__getitem__, 0)
    assert s.boxes.shape[1] == 7
