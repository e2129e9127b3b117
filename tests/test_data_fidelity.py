"""Road planes (files, simulator, GT sampling on them), the KITTI-density sensor preset and the
OpenPCDet recipe choices of issue 12 item 3 (docs/data_fidelity.md)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from bench.data import kitti
from bench.data.dataset import KittiDataset
from bench.data.gt_database import GTSampler
from bench.data.road_plane import (
    PlaneFormatError,
    format_plane_text,
    parse_plane_text,
    plane_height_lidar,
    put_boxes_on_plane,
    read_plane,
    write_plane,
)
from bench.data.types import CLASS_NAMES
from bench.geometry.boxes import points_in_boxes
from bench.synth.camera import kitti_calib
from bench.synth.generate import generate, road_plane, simulate_frame
from bench.synth.scene import GROUND, GroundPlane
from bench.synth.sensors import get_sensor

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO.parent / "shared" / "kitti_samples"
RANGE = (0, -39.68, -3, 69.12, 39.68, 1)
# A planes file as KITTI's (AVOD's) training/planes/000000.txt is written.
KITTI_PLANE = "# Matrix\nWIDTH 4\nHEIGHT 1\n-7.051729e-03 -9.997791e-01 -1.980151e-02 1.680367e+00 \n"


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    generate(root, 6, sensor="hdl64_10hz", seed=0, workers=1, val_fraction=0.0, progress=False)
    return root


# ----------------------------------------------------------------------------- planes files

def test_plane_file_round_trip(tmp_path):
    plane = np.array([0.011, -0.9998, 0.0092, 1.6574])
    plane /= np.linalg.norm(plane[:3])
    write_plane(tmp_path / "000007.txt", plane)
    text = (tmp_path / "000007.txt").read_text()
    assert text.startswith("# Matrix\nWIDTH 4\nHEIGHT 1\n") and len(text.splitlines()) == 4
    np.testing.assert_allclose(read_plane(tmp_path / "000007.txt"), plane, rtol=1e-6, atol=1e-9)


def test_real_kitti_style_planes_file():
    plane = parse_plane_text(KITTI_PLANE, "000000.txt")
    assert plane[1] < 0 and np.linalg.norm(plane[:3]) == pytest.approx(1.0)
    np.testing.assert_allclose(plane, [-7.051729e-03, -9.997791e-01, -1.980151e-02, 1.680367e+00], atol=2e-6)
    # The other header and a downward normal read as the same plane (OpenPCDet flips b > 0).
    flipped = "# Plane\nWidth 4\nHeight 1\n" + " ".join(str(-v) for v in plane) + "\n"
    np.testing.assert_allclose(parse_plane_text(flipped), plane, atol=1e-12)
    # Under KITTI's calibration the road lies 1.68 m below the camera (~1.76 m below the LiDAR,
    # 0.08 m above it) at the camera, and rises ahead (c < 0: by 2 % in the camera frame, 3 % in
    # the LiDAR frame, which this calibration pitches 0.85 deg against the camera).
    z = plane_height_lidar(torch.tensor([[0.27, 0.0, 0.0], [10.0, 0.0, 0.0], [30.0, 0.0, 0.0]]), plane, kitti_calib())
    assert -1.80 < float(z[0]) < -1.72, z
    assert 0.3 < float(z[2] - z[1]) < 0.8, z


@pytest.mark.parametrize("text, match", [
    ("# Matrix\nWIDTH 4\nHEIGHT 1\n", "3 lines"),
    ("# Matrix\nWIDTH 4\nHEIGHT 1\n0.0 -1.0 0.0\n", r"bad\.txt:4: expected 4 finite"),
    ("# Matrix\nWIDTH 4\nHEIGHT 1\n0.0 -1.0 x 1.7\n", r"bad\.txt:4: expected 4 numbers"),
    ("# Matrix\nWIDTH 4\nHEIGHT 1\n0.0 -1.0 nan 1.7\n", r"bad\.txt:4: expected 4 finite"),
    ("# Matrix\nWIDTH 4\nHEIGHT 1\n1.0 0.0 0.0 1.7\n", r"bad\.txt:4: .*no vertical"),
])
def test_bad_planes_file_names_file_and_line(text, match):
    with pytest.raises(PlaneFormatError, match=match):
        parse_plane_text(text, "bad.txt")


def test_missing_planes_file_names_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="000003.txt"):
        read_plane(tmp_path / "planes" / "000003.txt")


# ----------------------------------------------------------------------------- the simulator

def test_simulated_plane_is_the_scene_ground():
    ground = GroundPlane(height=1.73, slope_x=0.02, slope_y=-0.015)
    xy = torch.tensor([[5.0, -3.0], [30.0, 8.0], [60.0, -20.0]], dtype=torch.float64)
    pts = torch.cat([xy, torch.zeros(3, 1, dtype=torch.float64)], 1)
    z = plane_height_lidar(pts, road_plane(ground), kitti_calib())
    expected = torch.tensor([ground.z_at(x, y) for x, y in xy.tolist()], dtype=torch.float64)
    assert torch.allclose(z, expected, atol=2e-3), (z, expected)


def test_generate_writes_each_frames_plane(synth_root):
    sensor = get_sensor("hdl64_10hz")
    for i in (0, 3):
        plane = read_plane(synth_root / "training" / "planes" / f"{i:06d}.txt")
        frame = simulate_frame(i, sensor, seed=0)
        ground = torch.from_numpy(frame.scan.points[frame.scan.hit == GROUND][:, :3]).double()
        gap = ground[:, 2] - plane_height_lidar(ground, plane, kitti_calib())
        # Ground returns lie on the written plane to within the range noise (2 cm sd).
        assert len(ground) > 1000 and gap.abs().median() < 0.01 and gap.abs().max() < 0.12


def test_kitti_density_preset():
    dense, kitti10 = get_sensor("hdl64"), get_sensor("hdl64_10hz")
    assert kitti10.azimuth_step_deg == 0.1728 and dense.azimuth_step_deg == 0.08
    assert kitti10.elevations_deg == dense.elevations_deg and kitti10.mount_height == dense.mount_height
    assert round(360 / kitti10.azimuth_step_deg) == 2083          # firings a beam and turn at 10 Hz
    assert dense.n_rays / kitti10.n_rays == pytest.approx(2.16, abs=0.01)


# ----------------------------------------------------------------------------- GT sampling on planes

def _target(root: Path, i: int):
    ds = KittiDataset(root, "train", CLASS_NAMES, RANGE)
    objs, calib = ds.ground_truth(i), ds.calib(i)
    boxes, labels = kitti.kitti_to_lidar(objs, calib, CLASS_NAMES)
    difficulty = torch.from_numpy(kitti.difficulty_levels(objs)[np.isin(objs.name, CLASS_NAMES)])
    obstacles = kitti.lidar_boxes(kitti.select(objs, objs.name != "DontCare"), calib)
    return ds.points(i), boxes, labels, difficulty, obstacles, calib


def test_pasted_boxes_and_points_sit_on_the_target_plane(synth_root):
    sampler = GTSampler(synth_root, CLASS_NAMES, {"Car": 10, "Pedestrian": 4, "Cyclist": 4}, limit_whole_scene=False)
    points, boxes, labels, difficulty, obstacles, calib = _target(synth_root, 0)
    # A target road tilted and raised against every source frame's, so pasted boxes must move.
    plane = road_plane(GroundPlane(height=1.2, slope_x=0.03, slope_y=0.02))
    on = sampler(points, boxes, labels, difficulty, obstacles, np.random.default_rng(1), calib, road_plane=plane)
    off = sampler(points, boxes, labels, difficulty, obstacles, np.random.default_rng(1), calib)
    k = on.num_pasted
    assert k >= 3 and off.num_pasted == k
    new, old = on.boxes[-k:], off.boxes[-k:]
    bottom = new[:, 2] - new[:, 5] / 2
    ground = plane_height_lidar(new[:, :3], plane, calib)
    assert torch.allclose(bottom, ground, atol=1e-3), (bottom - ground)
    # The same objects (BEV and size unchanged), only lifted; the recorded heights were far off this plane.
    assert torch.equal(new[:, [0, 1, 3, 4, 5, 6]], old[:, [0, 1, 3, 4, 5, 6]])
    assert ((old[:, 2] - old[:, 5] / 2) - ground).abs().min() > 0.2
    # Every database point of each pasted object lies inside its moved box.
    inside = points_in_boxes(on.points, new).sum(0)
    idx = [int(np.argmin(np.abs(sampler.index["box"][:, [0, 1, 3, 4, 5, 6]] - b[[0, 1, 3, 4, 5, 6]].numpy()).sum(1)))
           for b in new]
    assert inside.tolist() == sampler.index["num_points"][idx].tolist()


def test_put_boxes_on_plane_shift():
    calib = kitti_calib()
    plane = road_plane(GroundPlane(height=1.73))
    boxes = torch.tensor([[20.0, 2.0, 0.0, 4.0, 1.7, 1.5, 0.3], [8.0, -4.0, -2.5, 0.8, 0.6, 1.7, 0.0]])
    moved, shift = put_boxes_on_plane(boxes, plane, calib)
    assert torch.allclose(moved[:, 2] - moved[:, 5] / 2, torch.full((2,), -1.73), atol=2e-3)
    assert torch.allclose(moved[:, 2] - boxes[:, 2], shift) and torch.equal(moved[:, 3:], boxes[:, 3:])


def test_dataset_reads_planes_and_rejects_a_missing_one(synth_root, tmp_path):
    sampler = GTSampler(synth_root, CLASS_NAMES, {"Car": 6}, use_road_plane=True)
    ds = KittiDataset(synth_root, "train", CLASS_NAMES, RANGE, gt_sampling=sampler, seed=0)
    assert ds.road_planes and ds.road_plane(2).shape == (4,)
    s = ds[2]
    objs = ds.ground_truth(2)
    n_real = int(np.isin(objs.name, CLASS_NAMES).sum())
    pasted = s.boxes[n_real:]
    if len(pasted):
        ground = plane_height_lidar(pasted[:, :3], ds.road_plane(2), ds.calib(2))
        assert torch.allclose(pasted[:, 2] - pasted[:, 5] / 2, ground, atol=1e-3)
    # A root whose planes folder lacks a frame's file: a clear error naming it.
    import shutil
    broken = tmp_path / "broken"
    shutil.copytree(synth_root, broken, ignore=shutil.ignore_patterns("gt_database"))
    (broken / "training" / "planes" / "000004.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"train\.txt: 1 of 6 frames have no road plane.*000004\.txt"):
        KittiDataset(broken, "train", CLASS_NAMES, RANGE, gt_sampling={"sample_counts": {"Car": 6},
                                                                         "use_road_plane": "auto"})
    # No planes folder: required -> an error naming the folder; auto -> recorded heights.
    shutil.rmtree(broken / "training" / "planes")
    with pytest.raises(FileNotFoundError, match=r"planes does not exist"):
        KittiDataset(broken, "train", CLASS_NAMES, RANGE, gt_sampling={"sample_counts": {"Car": 6},
                                                                         "use_road_plane": True})
    auto = KittiDataset(broken, "train", CLASS_NAMES, RANGE, gt_sampling={"sample_counts": {"Car": 6}})
    assert auto.road_planes is False and len(auto[0].boxes) >= 1
    with pytest.raises(ValueError, match="use_road_plane"):
        GTSampler(synth_root, CLASS_NAMES, {"Car": 6}, use_road_plane="yes")


@pytest.mark.skipif(not SAMPLES.is_dir(), reason="real KITTI samples not found at ../shared/kitti_samples")
def test_real_kitti_root_without_planes_keeps_recorded_heights():
    """The shared KITTI frames have no planes/ folder: 'auto' pastes at recorded heights."""
    s = GTSampler(SAMPLES, CLASS_NAMES, {"Car": 5}, db_split="val", velodyne_dir="velodyne_reduced",
                  db_root=None if (SAMPLES / "gt_database").exists() else Path("/tmp") / "lb_gtdb_fidelity")
    ds = KittiDataset(SAMPLES, "val", CLASS_NAMES, RANGE, velodyne_dir="velodyne_reduced", gt_sampling=s)
    assert not (SAMPLES / "training" / "planes").exists() and ds.road_planes is False


# ----------------------------------------------------------------------------- recipe choices

def test_limit_whole_scene_false_draws_the_full_count(synth_root):
    points, boxes, labels, difficulty, obstacles, calib = _target(synth_root, 0)
    n_cars = int((labels == 0).sum())
    want = n_cars + 3
    limited = GTSampler(synth_root, CLASS_NAMES, {"Car": want}, limit_whole_scene=True)
    full = GTSampler(synth_root, CLASS_NAMES, {"Car": want}, limit_whole_scene=False)
    rng = np.random.default_rng(0)
    a = limited(points, boxes, labels, difficulty, obstacles, rng, calib)
    b = full(points, boxes, labels, difficulty, obstacles, np.random.default_rng(0), calib)
    assert a.num_pasted <= 3
    # Without the limit the frame may exceed the count (collisions permitting).
    assert int((b.labels == 0).sum()) <= n_cars + want
    assert b.num_pasted > 3 or n_cars == 0


def test_weight_decay_reaches_every_parameter_as_openpcdet():
    from bench.loop import engine

    model = torch.nn.Sequential(torch.nn.Conv2d(2, 3, 3), torch.nn.BatchNorm2d(3))
    opt, _ = engine.build_optimizer(model, lr=0.003, weight_decay=0.01, total_steps=10)
    assert [g["weight_decay"] for g in opt.param_groups] == [0.01, 0.01]
    opt, _ = engine.build_optimizer(model, lr=0.003, weight_decay=0.01, total_steps=10, decay_all=False)
    assert [g["weight_decay"] for g in opt.param_groups] == [0.01, 0.0]


def test_configs_follow_openpcdet_recipes():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(REPO / "configs"), version_base="1.3"):
        cfg = compose("train", overrides=["model=centerpoint_cpu"])
        dense = compose("train", overrides=["dataset=synth_dense"])
    assert cfg.model.detector.postprocess.per_class is False        # waymo_models/centerpoint.yaml
    gt = cfg.dataset.gt_sampling
    assert dict(gt.sample_counts) == {"Car": 15, "Pedestrian": 15, "Cyclist": 15}   # kitti_models/pointpillar.yaml
    assert gt.limit_whole_scene is False and gt.use_road_plane is True
    assert cfg.dataset.generate.sensor == "hdl64_10hz" and cfg.dataset.root.endswith("synth_hdl64_10hz_n800_s0")
    assert dense.dataset.generate.sensor == "hdl64" and dense.dataset.root.endswith("synth_hdl64_n800_s0")
    assert cfg.train.weight_decay_all is True


def test_format_rejects_a_bad_plane():
    with pytest.raises(PlaneFormatError):
        format_plane_text(np.array([0.0, -1.0, np.nan, 1.7]))
