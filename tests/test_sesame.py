"""SeSame's input: the simulator's per-point SemanticKITTI labels, painting a root with them
(8-feature clouds, cached), the errors for missing or mismatched labels and for a model and a
dataset that disagree on features, and the SeSame configs training on painted points."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from bench.data import kitti
from bench.data.painting import PAINTED_FEATURES, ensure_painted, paint_root
from bench.geometry.boxes import points_in_boxes
from bench.synth.generate import generate, simulate_frame
from bench.synth.semantic import (
    SEMANTIC_KITTI_IDS,
    detection_classes,
    read_semantic_labels,
    semantic_labels,
)
from bench.synth.sensors import get_sensor
from models.build import build_detector, compose_model


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth_sem") / "root"
    generate(out, 4, sensor="hdl64", seed=0, workers=1, val_fraction=0.25, progress=False)
    return out


def test_label_files_match_their_clouds_and_what_the_rays_hit(root: Path):
    frame = simulate_frame(0, get_sensor("hdl64"), seed=0)
    pts = kitti.read_points(root / "training" / "velodyne" / "000000.bin")
    lab = read_semantic_labels(root / "training" / "labels" / "000000.label", len(pts))
    assert lab.dtype == np.uint32 and len(lab) == len(pts)
    assert np.array_equal(lab, semantic_labels(frame.scene, frame.scan.hit))
    sem, inst = lab & 0xFFFF, lab >> 16
    hit = frame.scan.hit
    assert np.all(sem[hit == -1] == SEMANTIC_KITTI_IDS["ground"]) and np.all(inst[hit == -1] == 0)
    cars = [i for i, o in enumerate(frame.scene.objects) if o.cls == "Car" and np.any(hit == i)]
    assert cars, "frame 0 has no car with returns"
    for i in cars:                       # each car's returns: class car, its own instance, inside its box
        on = hit == i
        assert np.all(sem[on] == 10) and np.all(inst[on] == i + 1)
        box = torch.from_numpy(frame.scene.objects[i].box[None]).float()
        box[:, 3:6] += 0.3                                    # room for the simulated range noise
        inside = points_in_boxes(torch.from_numpy(pts[on, :3]), box)
        assert inside.float().mean() > 0.99


def test_painting_writes_one_hot_classes_once(root: Path):
    cfg = OmegaConf.create({"root": str(root), "velodyne_dir": "velodyne_painted_gt", "num_features": 8,
                            "train_split": "train", "val_split": "val", "generate": None,
                            "paint": {"labels_dir": "labels", "source_velodyne_dir": "velodyne"}})
    assert ensure_painted(cfg) == root
    out = root / "training" / "velodyne_painted_gt"
    files = sorted(out.glob("*.bin"))
    assert len(files) == 4
    painted = kitti.read_points(files[0], PAINTED_FEATURES)
    src = kitti.read_points(root / "training" / "velodyne" / files[0].name)
    lab = read_semantic_labels(root / "training" / "labels" / f"{files[0].stem}.label")
    assert np.array_equal(painted[:, :4], src)
    assert np.all(painted[:, 4:].sum(1) == 1)
    assert np.array_equal(painted[:, 4:].argmax(1), detection_classes(lab))
    assert (painted[:, 5] == 1).sum() == ((lab & 0xFFFF) == 10).sum() > 0        # car column = class 10
    mtime = files[0].stat().st_mtime_ns
    ensure_painted(cfg)                                                           # cached: not rewritten
    assert files[0].stat().st_mtime_ns == mtime


def test_missing_or_mismatched_labels_name_the_file(root: Path, tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="labels_nope/000000.label"):
        paint_root(root, ["train", "val"], labels_dir="labels_nope", velodyne_dir="velodyne_x")
    assert not (root / "training" / "velodyne_x").exists()                     # nothing half-written
    bad = root / "training" / "labels_short"
    bad.mkdir()
    for f in (root / "training" / "labels").glob("*.label"):
        (bad / f.name).write_bytes(f.read_bytes()[:-4])
    with pytest.raises(ValueError, match=r"labels_short/\d+\.label: \d+ labels for \d+ points"):
        paint_root(root, ["train", "val"], labels_dir="labels_short", velodyne_dir="velodyne_y")


def test_model_and_dataset_features_must_agree():
    from bench.loop.run import _build_datasets
    cfg = OmegaConf.create({"model": {"name": "sesame_pillar_cpu", "num_point_features": 8},
                            "dataset": {"name": "synth_hdl64", "num_features": 4}})
    with pytest.raises(ValueError, match="reads 8 features.*has 4.*dataset=synth_painted_gt"):
        _build_datasets(cfg, None)


@pytest.mark.parametrize("name", ["sesame_pillar_cpu", "sesame_voxel_cpu"])
def test_sesame_configs_train_on_painted_points(root: Path, name: str):
    torch.manual_seed(0)
    det = build_detector(compose_model(name, ["model.point_cloud_range=[0.0,-12.8,-3.0,25.6,12.8,1.0]"]))
    first = det.encoder.pfn_layers[0].linear if name.startswith("sesame_pillar") else det.encoder.conv_input[0]
    assert (first.in_features if hasattr(first, "in_features") else first.in_channels) == \
        (14 if name.startswith("sesame_pillar") else 8)
    pts = torch.from_numpy(kitti.read_points(root / "training" / "velodyne_painted_gt" / "000000.bin", 8).copy())
    box = torch.tensor([[12.0, 1.0, -0.9, 3.9, 1.6, 1.56, 0.3]])
    loss = det.train().loss([pts], [box], [torch.tensor([0])])["loss"]
    loss.backward()
    assert torch.isfinite(loss)


@pytest.mark.slow
def test_smoke_training_on_the_painted_tiny_set(tmp_path: Path):
    """bench.train end to end on painted clouds: painting, the 8-column GT database, augmentation,
    evaluation and the speed block all take the 8 features."""
    import json
    import os
    import subprocess
    import sys
    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(repo), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "bench.train", "model=sesame_pillar_cpu", "train=smoke",
                           "dataset=synth_tiny_painted_gt", f"data_dir={tmp_path / 'data'}",
                           f"results_dir={tmp_path / 'results'}", "threads=1"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run = tmp_path / "results" / "runs" / "sesame_pillar_cpu_synth_tiny_painted_gt_s0__train=smoke"
    rec = json.loads((run / "metrics.json").read_text())
    assert rec["status"] == "completed" and rec["speed"]["latency_ms"]["median"] > 0
    root = tmp_path / "data" / "synth_tiny_n24_s0"
    assert len(list((root / "training" / "velodyne_painted_gt").glob("*.bin"))) == 24
    assert any("velodyne_painted_gt" in p.name for p in (root / "gt_database").iterdir())


def test_profile_clouds_for_a_painted_model_are_painted_with_the_simulators_semantics():
    from bench.loop.profiling import load_clouds
    (cloud,), _ = load_clouds(None, {"sensor": "hdl64", "seed": 0, "frames": 1}, [0, -40, -3, 70.4, 40, 1], 8)
    frame = simulate_frame(0, get_sensor("hdl64"), seed=0)
    assert cloud.shape == (len(frame.scan.points), 8) and torch.all(cloud[:, 4:].sum(1) == 1)
    cls = detection_classes(semantic_labels(frame.scene, frame.scan.hit))
    assert torch.equal(cloud[:, 4:].argmax(1), torch.from_numpy(cls))
    with pytest.raises(ValueError, match="num_point_features=6"):
        load_clouds(None, {"sensor": "hdl64", "seed": 0, "frames": 1}, [0, -40, -3, 70.4, 40, 1], 6)
