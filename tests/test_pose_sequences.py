"""Leader-follower sequences and the ugv_leader training set, on the simulator's API."""
import hashlib

import numpy as np
import pytest
import torch

from bench.data.kitti import read_label, read_points
from bench.geometry.boxes import points_in_boxes
from bench.pose.sequences import SequenceConfig, build_sequence, ensure_sequence, generate_training_set
from bench.pose.world import LEADER_SIZE

TINY = dict(num_frames=30, gap_max_m=9.0, gap_period_s=6.0, occluder_speed=8.0, speed_period_s=4.0, clutter_density=0.5)


@pytest.fixture(scope="module")
def curved(tmp_path_factory):
    return build_sequence(SequenceConfig(path="curved", **TINY), 3, tmp_path_factory.mktemp("seq") / "curved")


def _digest(root):
    h = hashlib.sha1()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_sequence_truth_and_occlusion(curved):
    tr = curved.truth
    T = TINY["num_frames"]
    assert tr.leader_local.shape == (T, 3) and tr.follower.shape == (T, 3) and tr.ego.shape == (T, 3)
    # the leader keeps its fixed size and stays ahead, a few to ~9 m on this config
    assert np.allclose(tr.leader_box[:, 3:6], LEADER_SIZE)
    assert (tr.leader_local[:, 0] > 4.0).all() and (np.hypot(tr.leader_local[:, 0], tr.leader_local[:, 1]) < 10).all()
    # one occlusion event, in the middle: visible before and after
    spans = tr.occlusion_spans
    assert len(spans) == 1
    s, e = spans[0]
    assert 5 < s < e < T - 5
    assert tr.leader_points[s:e].max() < tr.leader_points[:s].min()
    # the curve turns left: the leader drifts to +y in the follower's frame
    assert tr.leader_local[-1, 1] > 0.3
    # ego estimate is centimetre-class
    assert np.hypot(*(tr.ego[:, :2] - tr.follower[:, :2]).T).max() < 0.1


def test_files_are_kitti_and_leader_is_a_car(curved):
    visible = np.flatnonzero(~curved.truth.occluded)
    for i in visible[:3]:
        pts = torch.from_numpy(read_points(curved.velodyne(i)))
        box = torch.tensor(curved.truth.leader_box[i:i + 1], dtype=torch.float32)
        box[:, 3:6] += 0.2        # range noise (3 cm) scatters face hits to both sides of the face
        inside = int(points_in_boxes(pts[:, :3], box).sum())
        assert curved.truth.leader_points[i] > 50
        assert inside >= 0.98 * curved.truth.leader_points[i]
        objs = read_label(curved.label(i))
        cars = objs.dimensions[objs.name == "Car"]
        # KITTI dims are (h, w, l): the leader's fixed size is among the Car rows
        assert np.isclose(cars, [LEADER_SIZE[2], LEADER_SIZE[1], LEADER_SIZE[0]], atol=0.01).all(axis=1).any()


def test_deterministic_and_cached(tmp_path):
    cfg = SequenceConfig(path="straight", **{**TINY, "num_frames": 6, "gap_max_m": 5.0})
    a = build_sequence(cfg, 1, tmp_path / "a")
    b = build_sequence(cfg, 1, tmp_path / "b")
    c = build_sequence(cfg, 2, tmp_path / "c")
    assert _digest(a.root) == _digest(b.root) != _digest(c.root)
    first = ensure_sequence(cfg, 1, tmp_path / "cache")
    again = ensure_sequence(cfg, 1, tmp_path / "cache")
    assert first.root == again.root and len(list((tmp_path / "cache").iterdir())) == 1


def test_training_set_layout_and_labels(tmp_path):
    out = tmp_path / "ugv"
    summary = generate_training_set(out, num_frames=6, seed=0, progress=False)
    assert summary["frames"] == 6 and summary["labels"].get("Car", 0) >= 6
    train = (out / "ImageSets" / "train.txt").read_text().split()
    val = (out / "ImageSets" / "val.txt").read_text().split()
    assert sorted(train + val) == [f"{i:06d}" for i in range(6)] and val
    leaders = 0
    for i in range(6):
        objs = read_label(out / "training" / "label_2" / f"{i:06d}.txt")
        dims = objs.dimensions[objs.name == "Car"]
        leaders += int(np.isclose(dims, [LEADER_SIZE[2], LEADER_SIZE[1], LEADER_SIZE[0]], atol=0.01).all(axis=1).any())
        assert read_points(out / "training" / "velodyne" / f"{i:06d}.bin").shape[1] == 4
    assert leaders >= 5    # the leader is labelled Car in (almost) every frame (a far one may be DontCare)


def test_the_data_layer_reads_the_training_set(tmp_path):
    from bench.data.dataset import KittiDataset

    out = tmp_path / "ugv"
    generate_training_set(out, num_frames=4, seed=1, progress=False, val_fraction=0.25)
    ds = KittiDataset(out, "train", ["Car", "Pedestrian", "Cyclist"], [0, -39.68, -3, 69.12, 39.68, 1])
    sample = ds[0]
    assert sample.points.shape[1] == 4 and (sample.labels == 0).any()


def test_dataset_config_generates_through_its_target(tmp_path):
    from omegaconf import OmegaConf

    from bench.data.default import ensure_dataset

    cfg = OmegaConf.create({"root": str(tmp_path / "ugv"), "generate": {
        "_target_": "bench.pose.sequences.generate_training_set", "num_frames": 2, "seed": 0, "progress": False}})
    root = ensure_dataset(cfg)
    assert (root / "ImageSets" / "train.txt").is_file() and (root / "training" / "velodyne" / "000001.bin").is_file()
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]  # no temporary folder left behind
    assert ensure_dataset(cfg) == root                             # found, not regenerated
