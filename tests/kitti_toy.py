"""A tiny hand-made KITTI-format root for the data-layer tests (no simulator needed).

Each frame has a flat ground of random points, a few boxes of known classes (Car, Pedestrian,
Cyclist, and a Van neighbour) with points inside them, and one DontCare region. Labels are
written through the project's own conversions, so a test reading them back checks the reader
and the frame conventions together.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from bench.data import kitti
from bench.data.types import KittiObjects
from bench.geometry.calib import Calib, boxes_lidar_to_camera, boxes_to_image, observation_angle


def toy_calib() -> Calib:
    """A KITTI-like calibration: camera 0.08 m below and 0.27 m behind the LiDAR, a slight tilt."""
    p2 = torch.tensor([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791],
                       [0.0, 0.0, 1.0, 0.002745884]], dtype=torch.float64)
    t = 0.01
    r0 = torch.tensor([[1.0, 0.0, 0.0], [0.0, math.cos(t), -math.sin(t)], [0.0, math.sin(t), math.cos(t)]],
                      dtype=torch.float64)
    axes = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    tr = torch.cat([axes, torch.tensor([[0.0], [-0.08], [-0.27]], dtype=torch.float64)], dim=1)
    return Calib(P2=p2, R0_rect=r0, Tr_velo_to_cam=tr)


# (class, x, y, l, w, h, yaw) of the frame's objects, LiDAR frame; z puts them on the ground.
_OBJECTS = [("Car", 12.0, 2.0, 3.9, 1.6, 1.5, 0.1), ("Car", 25.0, -6.0, 4.2, 1.7, 1.5, 1.2),
            ("Pedestrian", 9.0, -2.5, 0.8, 0.6, 1.75, -0.4), ("Cyclist", 16.0, 6.0, 1.8, 0.6, 1.7, 2.5),
            ("Van", 30.0, 4.0, 5.0, 2.0, 2.2, -0.2)]
GROUND_Z = -1.7


def toy_frame(seed: int, num_ground: int = 2000, per_object: int = 60) -> tuple[np.ndarray, KittiObjects]:
    """Points (N, 4) float32 and the label of one toy frame (objects jittered by ``seed``)."""
    rng = np.random.default_rng(seed)
    calib = toy_calib()
    rows = []
    for _name, x, y, l, w, h, yaw in _OBJECTS:
        rows.append([x + rng.uniform(-1, 1), y + rng.uniform(-1, 1), GROUND_Z + h / 2, l, w, h,
                     yaw + rng.uniform(-0.2, 0.2)])
    boxes = torch.tensor(rows, dtype=torch.float64)
    local = rng.uniform(-0.45, 0.45, size=(len(rows), per_object, 3)) * boxes[:, None, 3:6].numpy()
    c, s = np.cos(boxes[:, 6].numpy())[:, None], np.sin(boxes[:, 6].numpy())[:, None]
    obj = np.stack([local[..., 0] * c - local[..., 1] * s, local[..., 0] * s + local[..., 1] * c, local[..., 2]], -1)
    obj = (obj + boxes[:, None, :3].numpy()).reshape(-1, 3)
    ground = np.stack([rng.uniform(0, 60, num_ground), rng.uniform(-30, 30, num_ground),
                       np.full(num_ground, GROUND_Z - 0.05)], axis=1)
    xyz = np.concatenate([obj, ground])
    points = np.concatenate([xyz, rng.uniform(0, 1, (len(xyz), 1))], axis=1).astype(np.float32)
    location, dims, ry = boxes_lidar_to_camera(boxes, calib)
    bbox = boxes_to_image(boxes, calib)
    names = np.array([o[0] for o in _OBJECTS] + ["DontCare"])
    k = len(names)
    objs = KittiObjects(
        name=names, truncated=np.r_[np.zeros(k - 1), -1.0], occluded=np.r_[np.zeros(k - 1, np.int64), -1],
        alpha=np.r_[observation_angle(location, ry).numpy(), -10.0],
        bbox=np.concatenate([bbox.numpy(), [[100.0, 150.0, 160.0, 190.0]]]),
        dimensions=np.concatenate([dims.numpy(), [[-1.0, -1.0, -1.0]]]),
        location=np.concatenate([location.numpy(), [[-1000.0, -1000.0, -1000.0]]]),
        rotation_y=np.r_[ry.numpy(), -10.0])
    return points, objs


def write_toy_root(root: Path, num_frames: int = 4, val_every: int = 2, velodyne_dir: str = "velodyne",
                   **frame_kwargs) -> Path:
    """Write a toy KITTI root; every ``val_every``-th frame goes to val, the rest to train."""
    calib_text = toy_calib().to_text()
    base = root / "training"
    for d in (velodyne_dir, "label_2", "calib"):
        (base / d).mkdir(parents=True, exist_ok=True)
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    ids = [f"{i:06d}" for i in range(num_frames)]
    for i, frame_id in enumerate(ids):
        points, objs = toy_frame(i, **frame_kwargs)
        points.tofile(base / velodyne_dir / f"{frame_id}.bin")
        kitti.write_label(base / "label_2" / f"{frame_id}.txt", objs)
        (base / "calib" / f"{frame_id}.txt").write_text(calib_text)
    val = [f for i, f in enumerate(ids) if i % val_every == 0]
    train = [f for f in ids if f not in val]
    (root / "ImageSets" / "train.txt").write_text("\n".join(train) + "\n")
    (root / "ImageSets" / "val.txt").write_text("\n".join(val) + "\n")
    (root / "ImageSets" / "test.txt").write_text("")
    return root
