"""KittiDataset, augmentation, GT-database sampling and the embedded default dataset."""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from kitti_toy import toy_frame, write_toy_root
from torch.utils.data import DataLoader

from bench.data import kitti
from bench.data.augment import GlobalAugment, flip_scene_y, rotate_scene, scale_scene
from bench.data.dataset import KittiDataset, collate, dataset_from_config
from bench.data.default import DatasetNotFoundError, ensure_dataset
from bench.data.gt_database import GTSampler, build_gt_database, database_dir
from bench.data.types import CLASS_NAMES
from bench.geometry.boxes import points_in_boxes
from bench.geometry.calib import boxes_to_image
from bench.geometry.iou import bev_iou, image_iou

REPO = Path(__file__).resolve().parents[1]
RANGE = (0, -39.68, -3, 69.12, 39.68, 1)


@pytest.fixture(scope="module")
def toy_root(tmp_path_factory) -> Path:
    return write_toy_root(tmp_path_factory.mktemp("toy"), num_frames=6, val_every=3)


# ----------------------------------------------------------------------------- samples

def test_sample_contents(toy_root):
    ds = KittiDataset(toy_root, "val", CLASS_NAMES, RANGE)
    assert ds.frame_ids == ["000000", "000003"]
    s = ds[0]
    points, objs = toy_frame(0)
    assert s.frame_id == "000000" and s.points.dtype == torch.float32 and s.points.shape[1] == 4
    # Van and DontCare are not targets; the label order is the file's.
    assert s.labels.tolist() == [0, 0, 1, 2] and s.boxes.shape == (4, 7) and s.boxes.dtype == torch.float32
    assert s.difficulty.dtype == torch.int64 and len(s.difficulty) == 4
    assert (s.difficulty >= 0).all()
    # Boxes come back where the toy frame put them (through the label file and calib), holding their points.
    assert (points_in_boxes(s.points, s.boxes).sum(0) >= 60).all()
    gt = ds.ground_truth(0)
    assert "DontCare" in gt.name.tolist() and "Van" in gt.name.tolist()


def test_crop_to_range(tmp_path):
    root = write_toy_root(tmp_path, num_frames=2, val_every=1)
    rng = (0.0, -5.0, -3.0, 20.0, 5.0, 1.0)
    s = KittiDataset(root, "val", CLASS_NAMES, rng)[0]
    p = s.points
    assert (p[:, 0] >= 0).all() and (p[:, 0] < 20).all() and (p[:, 1].abs() <= 5).all()
    assert ((s.boxes[:, 0] >= 0) & (s.boxes[:, 0] < 20) & (s.boxes[:, 1].abs() < 5)).all()
    full = KittiDataset(root, "val", CLASS_NAMES, RANGE)[0]
    assert len(s.boxes) < len(full.boxes) and len(p) < len(full.points)


def test_test_split_without_labels(tmp_path):
    root = write_toy_root(tmp_path, num_frames=1, val_every=1)
    (root / "testing" / "velodyne").mkdir(parents=True)
    (root / "testing" / "calib").mkdir()
    toy_frame(3)[0].tofile(root / "testing" / "velodyne" / "000009.bin")
    (root / "testing" / "calib" / "000009.txt").write_text((root / "training" / "calib" / "000000.txt").read_text())
    (root / "ImageSets" / "test.txt").write_text("000009\n")
    s = KittiDataset(root, "test", CLASS_NAMES, RANGE)[0]
    assert len(s.points) > 0 and s.boxes.shape == (0, 7) and s.labels.shape == (0,)


def test_collate_keeps_variable_sizes(toy_root):
    ds = KittiDataset(toy_root, "train", CLASS_NAMES, RANGE, augment=GlobalAugment(), seed=0)
    batch = collate([ds[0], ds[1]])
    assert len(batch) == 2 and batch.frame_ids == ds.frame_ids[:2]
    assert [len(p) for p in batch.points] == [len(ds[0].points), len(ds[1].points)]
    assert all(b.shape[1] == 7 for b in batch.boxes) and len(batch.difficulty) == 2


# ----------------------------------------------------------------------------- bad input

def test_split_naming_missing_frame(toy_root, tmp_path):
    root = write_toy_root(tmp_path, num_frames=2, val_every=1)
    (root / "ImageSets" / "val.txt").write_text("000000\n\n000042\n")
    with pytest.raises(FileNotFoundError, match=r"val\.txt:3: frame '000042' has no .*velodyne/000042\.bin"):
        KittiDataset(root, "val", CLASS_NAMES, RANGE)
    (root / "training" / "calib" / "000001.txt").unlink()
    (root / "ImageSets" / "val.txt").write_text("000000\n000001\n")
    with pytest.raises(FileNotFoundError, match=r"val\.txt:2: .*calib/000001\.txt"):
        KittiDataset(root, "val", CLASS_NAMES, RANGE)


def test_nonfinite_points_dropped_and_counted_across_workers(tmp_path):
    root = write_toy_root(tmp_path, num_frames=3, val_every=1)
    velo = root / "training" / "velodyne"
    pts = kitti.read_points(velo / "000000.bin").copy()
    pts[:5, 0] = np.nan
    pts[5:7, 3] = np.inf
    pts.tofile(velo / "000000.bin")
    (velo / "000001.bin").write_bytes(b"")
    nan_only = np.full((3, 4), np.nan, np.float32)
    nan_only.tofile(velo / "000002.bin")
    ds = KittiDataset(root, "val", CLASS_NAMES, RANGE)
    loader = DataLoader(ds, batch_size=1, num_workers=2, collate_fn=collate)
    for _ in range(2):  # two epochs: per-frame counters do not double
        sizes = [len(b.points[0]) for b in loader]
    assert sizes[1] == sizes[2] == 0 and sizes[0] > 0
    assert torch.isfinite(ds[0].points).all()
    assert ds.skipped == {"nonfinite_points": 7 + 3, "frames_with_nonfinite": 2, "empty_frames": 2}


def test_bad_bin_in_dataset_names_file(tmp_path):
    root = write_toy_root(tmp_path, num_frames=1, val_every=1)
    (root / "training" / "velodyne" / "000000.bin").write_bytes(b"\0" * 20)
    with pytest.raises(kitti.KittiFormatError, match=r"velodyne/000000\.bin"):
        KittiDataset(root, "val", CLASS_NAMES, RANGE)[0]


# ----------------------------------------------------------------------------- augmentation

@settings(max_examples=25, deadline=None)
@given(st.booleans(), st.floats(-math.pi, math.pi), st.floats(0.9, 1.1), st.integers(0, 5))
def test_global_transforms_keep_points_in_their_boxes(flip, angle, factor, seed):
    points, _ = toy_frame(seed)
    ds_boxes = kitti.lidar_boxes(*_toy_objs_calib(seed))
    p, b = torch.from_numpy(points), ds_boxes
    before = points_in_boxes(p, b)
    if flip:
        p, b = flip_scene_y(p, b)
    p, b = rotate_scene(p, b, angle)
    p, b = scale_scene(p, b, factor)
    after = points_in_boxes(p, b)
    # Rounding can move a point sitting exactly on a face; allow a handful.
    assert (before != after).sum() <= 3
    assert ((b[:, 6] >= -math.pi) & (b[:, 6] < math.pi)).all()
    torch.testing.assert_close(b[:, 3:6], ds_boxes[:, 3:6] * factor)


def _toy_objs_calib(seed: int):
    from kitti_toy import toy_calib

    objs = toy_frame(seed)[1]
    return kitti.select(objs, objs.name != "DontCare"), toy_calib()


def test_augmentation_is_reproducible(toy_root):
    ds = KittiDataset(toy_root, "train", CLASS_NAMES, RANGE, augment=GlobalAugment(), seed=7)
    a, b = ds[0], ds[0]
    assert torch.equal(a.points, b.points) and torch.equal(a.boxes, b.boxes)
    ds.set_epoch(1)
    assert not torch.equal(ds[0].boxes, a.boxes)
    # seed=None: drawn from torch's RNG, so torch.manual_seed (or a DataLoader's seed) fixes it.
    free = KittiDataset(toy_root, "train", CLASS_NAMES, RANGE, augment={"rotation": [-1, 1]})
    torch.manual_seed(3)
    x = free[1].boxes
    torch.manual_seed(3)
    assert torch.equal(free[1].boxes, x)
    runs = []
    for _ in range(2):
        loader = DataLoader(free, batch_size=2, num_workers=2, collate_fn=collate,
                            generator=torch.Generator().manual_seed(11))
        runs.append(torch.cat([torch.cat(b.boxes) for b in loader]))
    assert torch.equal(runs[0], runs[1])


def test_point_shuffle_is_per_frame_and_keeps_the_cloud(toy_root):
    """Train-time shuffle: a permutation of the plain cloud, fixed by (seed, epoch, frame) alone
    - so the voxelizer's first-k of it is a random subset that no batching or rank split changes."""
    plain = KittiDataset(toy_root, "train", CLASS_NAMES, RANGE)
    shuf = KittiDataset(toy_root, "train", CLASS_NAMES, RANGE, seed=5, shuffle_points=True)
    p, a = plain[0].points, shuf[0].points
    assert not torch.equal(p, a)
    key = lambda t: t[torch.argsort(t[:, 0] * 1e6 + t[:, 1] * 1e3 + t[:, 2])]
    assert torch.equal(key(p), key(a))                       # same points, another order
    assert torch.equal(shuf[0].points, a)                    # the frame alone fixes the order
    assert torch.equal(collate([shuf[1], shuf[0]]).points[1], a)        # whatever the batch
    shuf.set_epoch(1)
    assert not torch.equal(shuf[0].points, a)                # a fresh draw every epoch


# ----------------------------------------------------------------------------- GT sampling

def test_gt_database_contents(toy_root):
    db = build_gt_database(toy_root, "train")
    assert db == database_dir(toy_root, "train", "velodyne")
    index = np.load(db / "index.npz")
    pts = np.load(db / "points.npy")
    train_ids = kitti.read_split(toy_root, "train")
    assert len(index["name"]) == 5 * len(train_ids)  # 5 objects with 3D boxes a frame (DontCare left out)
    assert set(index["frame_id"]) == set(train_ids) and "Van" in index["name"]
    assert index["num_points"].sum() == len(pts) and (index["num_points"] >= 60).all()
    # Stored points are relative to their box centre: inside a box of the same size at the origin.
    k = 2
    rel = torch.from_numpy(pts[index["offset"][k]:index["offset"][k] + index["num_points"][k]])
    box = torch.from_numpy(index["box"][k]).clone()
    box[:3] = 0
    assert points_in_boxes(rel, box[None]).all()
    assert build_gt_database(toy_root, "train") == db  # built once, reused
    assert not [p for p in db.parent.iterdir() if ".tmp" in p.name], "temporary folder left behind"


def test_gt_sampling_pastes_without_collisions(tmp_path):
    root = write_toy_root(tmp_path, num_frames=8, val_every=4)
    counts = {"Car": 6, "Pedestrian": 4, "Cyclist": 4}
    ds = KittiDataset(root, "train", CLASS_NAMES, RANGE, seed=0,
                      gt_sampling={"sample_counts": counts, "min_points": {"Car": 5}})
    sampler = ds.gt_sampling
    pasted_any = False
    for i in range(len(ds)):
        s = ds[i]
        objs, calib = ds.ground_truth(i), ds.calib(i)
        real = objs.name != "DontCare"
        orig = kitti.lidar_boxes(kitti.select(objs, real), calib)
        n_orig_targets = int(np.isin(objs.name, CLASS_NAMES).sum())
        new = s.boxes[n_orig_targets:]
        pasted_any |= len(new) > 0
        for c, name in enumerate(CLASS_NAMES):
            assert (s.labels == c).sum() <= max(counts[name], int((objs.name == name).sum()))
        # No pasted box overlaps an existing one (Van included) or another pasted one.
        if len(new):
            assert (bev_iou(new, orig) == 0).all()
            iou = bev_iou(new, new)
            assert (iou - torch.diag(torch.diagonal(iou)) == 0).all()
            # ... nor covers a DontCare image region.
            img = boxes_to_image(new.double(), calib, None)
            dc = torch.from_numpy(objs.bbox[~real])
            in_front = calib.lidar_to_rect(new[:, :3].double())[:, 2] > 0
            assert (image_iou(img[in_front], dc, criterion=0) == 0).all()
            # Inside each pasted box lie exactly the database object's points (the frame's own removed).
            inside = points_in_boxes(s.points, new).sum(0)
            db_counts = [_db_count(sampler, b) for b in new]
            assert inside.tolist() == db_counts
    assert pasted_any


def _db_count(sampler: GTSampler, box: torch.Tensor) -> int:
    k = int(np.argmin(np.abs(sampler.index["box"] - box.numpy()).sum(1)))
    return int(sampler.index["num_points"][k])


def test_gt_sampler_rejects_unknown_class(toy_root):
    with pytest.raises(ValueError, match="Truck"):
        GTSampler(toy_root, CLASS_NAMES, {"Truck": 3})


# ----------------------------------------------------------------------------- embedded default

def _cfg(root, generate=None, **extra):
    from omegaconf import OmegaConf

    return OmegaConf.create({"root": str(root), "generate": generate, "velodyne_dir": "velodyne",
                             "train_split": "train", "val_split": "val", "class_names": list(CLASS_NAMES),
                             "point_cloud_range": list(RANGE), **extra})


def test_missing_root_without_generate(tmp_path):
    with pytest.raises(DatasetNotFoundError, match=rf"{tmp_path}/nope does not exist.*python -m bench\.synth out_dir="):
        ensure_dataset(_cfg(tmp_path / "nope"))


def test_incomplete_root_lists_what_is_missing(tmp_path):
    (tmp_path / "half" / "training" / "velodyne").mkdir(parents=True)
    with pytest.raises(DatasetNotFoundError, match=r"lacks ImageSets/train\.txt, ImageSets/val\.txt, training/calib/"):
        ensure_dataset(_cfg(tmp_path / "half", generate={"_target_": "bench.synth.generate", "num_frames": 2}))


def test_generation_is_atomic(tmp_path, monkeypatch):
    import bench.synth

    calls = []

    def fake_generate(out_dir, num_frames, **kw):
        calls.append(Path(out_dir))
        write_toy_root(Path(out_dir), num_frames=num_frames)
        if kw.get("fail"):
            raise KeyboardInterrupt  # an interrupted generation
    monkeypatch.setattr(bench.synth, "generate", fake_generate)
    root = tmp_path / "data" / "synth_x"
    with pytest.raises(KeyboardInterrupt):
        ensure_dataset(_cfg(root, generate={"_target_": "bench.synth.generate", "num_frames": 3, "fail": True}))
    assert not root.exists() and [n for n in os.listdir(root.parent) if ".tmp" in n] == []
    assert ensure_dataset(_cfg(root, generate={"_target_": "bench.synth.generate", "num_frames": 3})) == root
    assert calls[-1].parent == root.parent and calls[-1] != root
    assert sorted(n for n in os.listdir(root.parent) if not n.endswith(".lock")) == ["synth_x"]
    assert ensure_dataset(_cfg(root, generate={"_target_": "bench.synth.generate", "num_frames": 3})) == root and len(calls) == 2  # cached


def test_build_dataset_from_hydra_config_generates_synth(tmp_path):
    """The real simulator, through configs/dataset/synth_tiny.yaml (shrunk to 4 frames)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(REPO / "configs"), version_base="1.3"):
        cfg = compose(overrides=["+dataset=synth_tiny", f"+data_dir={tmp_path}",
                                 "dataset.generate.num_frames=4", "+dataset.generate.workers=1",
                                 "+dataset.generate.progress=false"])
    ds = dataset_from_config(cfg.dataset, training=True, seed=0)
    assert ds.root == tmp_path / "synth_tiny_n4_s0" and len(ds) >= 1
    assert isinstance(ds.augment, GlobalAugment) and isinstance(ds.gt_sampling, GTSampler)
    s = ds[0]
    assert s.points.shape[1] == 4 and len(s.points) > 1000 and s.boxes.shape[1] == 7
    val = dataset_from_config(cfg.dataset)
    assert val.split == "val" and val.augment is None and val.gt_sampling is None
    assert ds.shuffle_points and not val.shuffle_points


def test_collision_rules_of_the_sampler(toy_root):
    """Direct checks of the three rejection rules (BEV vs existing, among candidates, DontCare)."""
    from kitti_toy import toy_calib

    sampler = GTSampler(toy_root, CLASS_NAMES, {"Car": 2})
    calib = toy_calib()
    a = torch.tensor([[15.0, 0.0, -0.9, 4.0, 1.7, 1.5, 0.0]])
    shifted = a + torch.tensor([[1.0, 0.5, 0, 0, 0, 0, 0.3]])      # overlaps a
    far = a + torch.tensor([[0.0, 10.0, 0, 0, 0, 0, 0]])           # overlaps nothing
    cand = torch.cat([a, shifted, far])
    assert sampler._free(cand, torch.zeros((0, 7)), None, None).tolist() == [True, False, True]
    assert sampler._free(cand, a, None, None).tolist() == [False, False, True]
    # A DontCare region over far's image box rejects it; one elsewhere in the image does not.
    region = boxes_to_image(far.double(), calib)
    assert sampler._free(far, torch.zeros((0, 7)), calib, region).tolist() == [False]
    assert sampler._free(far, torch.zeros((0, 7)), calib, torch.tensor([[0.0, 0.0, 5.0, 5.0]])).tolist() == [True]
    behind = far * torch.tensor([[-1.0, 1, 1, 1, 1, 1, 1]])         # behind the camera: no image box
    assert sampler._free(behind, torch.zeros((0, 7)), calib, region).tolist() == [True]


def test_fov_only_drops_points_outside_the_image(tmp_path):
    root = write_toy_root(tmp_path, num_frames=1, val_every=1)
    full = KittiDataset(root, "val", CLASS_NAMES, RANGE)[0]
    ds = KittiDataset(root, "val", CLASS_NAMES, RANGE, fov_only=True)
    fov = ds[0]
    assert 0 < len(fov.points) < len(full.points)
    uv, depth = ds.calib(0).lidar_to_image(fov.points[:, :3])
    assert (depth > 0).all() and (uv[:, 0] >= 0).all() and (uv[:, 0] < 1242).all()
    assert torch.equal(fov.boxes, full.boxes)  # boxes are not cut by the FOV


def test_gt_database_of_real_frame_outside_the_root(tmp_path, monkeypatch, kitti_root):
    """The shared KITTI root must stay untouched: db_root puts the database elsewhere."""
    s = GTSampler(kitti_root, CLASS_NAMES, {"Car": 5}, db_split="val", velodyne_dir="velodyne_reduced",
                  db_root=tmp_path)
    assert s.db_dir == tmp_path / "val_velodyne_reduced" and len(s.index["name"]) == 15
    assert s.index["num_points"].min() >= 3 and not (kitti_root / "gt_database").exists()
    # A root we may not write to (simulated: tests may run as root) gives an error naming the way out.
    def refuse(self, *a, **k):
        raise PermissionError(13, "Permission denied")
    monkeypatch.setattr(Path, "touch", refuse)
    with pytest.raises(PermissionError, match=r"gt_database.*Permission denied.*gt_sampling\.db_root"):
        GTSampler(tmp_path / "ro", CLASS_NAMES, {"Car": 5})


def _toy_generator(out_dir, num_frames):
    """A ``generate._target_`` stand-in (as configs/dataset/ugv_leader.yaml names its own)."""
    write_toy_root(Path(out_dir), num_frames=num_frames)


def test_generate_block_with_target(tmp_path):
    root = tmp_path / "custom"
    cfg = _cfg(root, generate={"_target_": "test_dataset._toy_generator", "num_frames": 2})
    assert ensure_dataset(cfg) == root
    assert kitti.read_split(root, "train") == ["000001"] and kitti.read_split(root, "val") == ["000000"]
