"""The written KITTI root: layout, determinism across seeds and worker counts, the data layer reads it."""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from bench.data import kitti
from bench.data.dataset import KittiDataset
from bench.geometry.boxes import points_in_boxes
from bench.synth.generate import generate

REPO = Path(__file__).resolve().parents[1]


def _digest(root: Path) -> dict[str, str]:
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.name != "synth_meta.json")
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


@pytest.fixture(scope="module")
def root_w1(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth") / "w1"
    generate(root, 6, sensor="ugv32", seed=7, workers=1, progress=False)
    return root


def test_layout_and_split(root_w1: Path):
    for d in ("velodyne", "label_2", "calib"):
        assert sorted(p.name for p in (root_w1 / "training" / d).iterdir()) == \
               [f"{i:06d}.{'bin' if d == 'velodyne' else 'txt'}" for i in range(6)]
    train = (root_w1 / "ImageSets" / "train.txt").read_text().split()
    val = (root_w1 / "ImageSets" / "val.txt").read_text().split()
    assert not set(train) & set(val) and sorted(train + val) == [f"{i:06d}" for i in range(6)]
    assert len(val) == round(0.25 * 6)
    meta = json.loads((root_w1 / "synth_meta.json").read_text())
    assert meta["sensor"]["name"] == "ugv32" and meta["frames"] == 6


def test_deterministic_whatever_the_worker_count(root_w1: Path, tmp_path: Path):
    generate(tmp_path / "w2", 6, sensor="ugv32", seed=7, workers=2, progress=False)
    generate(tmp_path / "s8", 6, sensor="ugv32", seed=8, workers=1, progress=False)
    ref = _digest(root_w1)
    assert _digest(tmp_path / "w2") == ref
    other = _digest(tmp_path / "s8")
    assert other.keys() == ref.keys()
    assert all(other[k] != ref[k] for k in ref if "velodyne" in k)


def test_data_layer_reads_the_root(root_w1: Path):
    for split in ("train", "val"):
        ds = KittiDataset(root_w1, split)
        assert len(ds) == len((root_w1 / "ImageSets" / f"{split}.txt").read_text().split())
        for i in range(len(ds)):
            sample = ds[i]
            assert sample.points.shape[1] == 4 and len(sample.points) > 1000
            assert torch.isfinite(sample.points).all()
            assert (sample.points[:, 3] >= 0).all() and (sample.points[:, 3] <= 1).all()


def test_every_labelled_car_box_holds_points(root_w1: Path):
    tr = root_w1 / "training"
    n_cars = 0
    for i in range(6):
        name = f"{i:06d}"
        pts = torch.from_numpy(kitti.read_points(tr / "velodyne" / f"{name}.bin"))
        objs = kitti.read_label(tr / "label_2" / f"{name}.txt")
        boxes, _ = kitti_to_lidar_cars(objs, kitti.read_calib(tr / "calib" / f"{name}.txt"))
        if len(boxes) == 0:
            continue
        grown = boxes.clone()
        grown[:, 3:6] += 0.2                 # range noise moves face points a few cm out of the box
        counts = points_in_boxes(pts, grown).sum(0)
        assert (counts >= 5).all(), counts
        n_cars += len(boxes)
    assert n_cars >= 6


def kitti_to_lidar_cars(objs, calib):
    return kitti.kitti_to_lidar(objs, calib, ["Car"])


def test_cli_writes_a_root_with_images(tmp_path: Path):
    out = tmp_path / "cli"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, "-m", "bench.synth", f"out_dir={out}", "num_frames=2", "sensor=ugv32",
                          "seed=1", "workers=1", "write_images=true", "progress=false",
                          f"hydra.run.dir={tmp_path / 'hydra'}"],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads(res.stdout.strip().splitlines()[-1])["frames"] == 2
    import cv2

    img = cv2.imread(str(out / "training" / "image_2" / "000001.png"))
    assert img.shape == (375, 1242, 3) and img.any()
    bad = subprocess.run([sys.executable, "-m", "bench.synth", f"out_dir={out}", "num_frames=1", "sensor=vlp16",
                          f"hydra.run.dir={tmp_path / 'hydra2'}"],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "vlp16" in bad.stderr


def test_config_mirrors_the_python_defaults():
    """configs/synth.yaml shows the sampler's and the labeller's defaults; they must not drift apart."""
    from dataclasses import asdict

    from omegaconf import OmegaConf

    from bench.synth.labels import MIN_HEIGHT_PX, MIN_POINTS
    from bench.synth.sampling import SceneConfig

    cfg = OmegaConf.load(REPO / "configs" / "synth.yaml")
    assert OmegaConf.to_container(cfg.scene) == asdict(SceneConfig())
    assert (cfg.min_points, cfg.min_height_px) == (MIN_POINTS, MIN_HEIGHT_PX)
    assert cfg.sensor == "hdl64" and cfg.seed == 0
    import inspect

    from bench.synth.generate import generate
    assert cfg.beam_order == inspect.signature(generate).parameters["beam_order"].default == "top_first"
