"""Global train-time augmentations of a LiDAR frame (SECOND / PointPillars / OpenPCDet recipe).

Each transform acts on the whole scene, points (N, 4+) and boxes (M, 7) in the LiDAR frame,
consistently, so labels stay exact. Randomness comes only from the ``numpy.random.Generator``
passed in, which :class:`bench.data.dataset.KittiDataset` seeds per sample from the data-loader
worker's torch RNG, so a run is reproducible from its seed.

The order applied by :class:`GlobalAugment` is OpenPCDet's KITTI order: flip, rotate, scale
(GT-database sampling, :mod:`bench.data.gt_database`, runs before all of them).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from bench.geometry.boxes import flip_y, limit_period, rotate_z


def flip_scene_y(points: Tensor, boxes: Tensor) -> tuple[Tensor, Tensor]:
    """Mirror the scene across the x-z plane (y -> -y, yaw -> -yaw)."""
    points = points.clone()
    points[:, 1] = -points[:, 1]
    return points, flip_y(boxes)


def rotate_scene(points: Tensor, boxes: Tensor, angle: float) -> tuple[Tensor, Tensor]:
    """Rotate the scene about the LiDAR's +z axis by ``angle`` radians (yaw wrapped to [-pi, pi))."""
    a = torch.tensor(angle, dtype=points.dtype)
    points = rotate_z(points, a)
    boxes = rotate_z(boxes, a.to(boxes.dtype))
    boxes[:, 6] = limit_period(boxes[:, 6] + angle)
    return points, boxes


def scale_scene(points: Tensor, boxes: Tensor, factor: float) -> tuple[Tensor, Tensor]:
    """Scale positions and box sizes by ``factor`` about the LiDAR origin."""
    points, boxes = points.clone(), boxes.clone()
    points[:, :3] *= factor
    boxes[:, :6] *= factor
    return points, boxes


def translate_scene(points: Tensor, boxes: Tensor, offset: Sequence[float]) -> tuple[Tensor, Tensor]:
    """Shift the scene by ``offset`` (3,) metres."""
    t = torch.as_tensor(offset, dtype=points.dtype)
    points, boxes = points.clone(), boxes.clone()
    points[:, :3] += t
    boxes[:, :3] += t.to(boxes.dtype)
    return points, boxes


class GlobalAugment:
    """Random global flip, rotation, scaling (and optional translation) of a frame.

    Args:
        flip_y: mirror y with probability 1/2 (OpenPCDet's ``random_world_flip`` along x).
        rotation: (low, high) radians, uniform; OpenPCDet's KITTI value is (-pi/4, pi/4).
        scaling: (low, high) factor, uniform; OpenPCDet's KITTI value is (0.95, 1.05).
        translation_std: per-axis std of a Gaussian shift, metres (0 = off, the KITTI default).
    """

    def __init__(self, flip_y: bool = True, rotation: Sequence[float] = (-math.pi / 4, math.pi / 4),
                 scaling: Sequence[float] = (0.95, 1.05), translation_std: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        self.flip_y = bool(flip_y)
        self.rotation = tuple(float(v) for v in rotation)
        self.scaling = tuple(float(v) for v in scaling)
        self.translation_std = tuple(float(v) for v in translation_std)
        if len(self.rotation) != 2 or len(self.scaling) != 2 or len(self.translation_std) != 3:
            raise ValueError("GlobalAugment: rotation and scaling take (low, high), translation_std (sx, sy, sz)")
        if self.scaling[0] <= 0:
            raise ValueError(f"GlobalAugment: scaling must be positive, got {self.scaling}")

    def __call__(self, points: Tensor, boxes: Tensor, rng: np.random.Generator) -> tuple[Tensor, Tensor]:
        """Augment points (N, 4+) and boxes (M, 7); returns new tensors (inputs untouched).

        The random draws are made in a fixed order whatever is enabled, so turning one
        transform off does not change the others' draws.
        """
        flip = rng.random() < 0.5
        angle = rng.uniform(*self.rotation)
        factor = rng.uniform(*self.scaling)
        shift = rng.normal(size=3) * np.asarray(self.translation_std)
        if self.flip_y and flip:
            points, boxes = flip_scene_y(points, boxes)
        if self.rotation != (0.0, 0.0):
            points, boxes = rotate_scene(points, boxes, angle)
        if self.scaling != (1.0, 1.0):
            points, boxes = scale_scene(points, boxes, factor)
        if any(self.translation_std):
            points, boxes = translate_scene(points, boxes, shift.tolist())
        return points, boxes

    def __repr__(self) -> str:
        return (f"GlobalAugment(flip_y={self.flip_y}, rotation={self.rotation}, scaling={self.scaling}, "
                f"translation_std={self.translation_std})")
