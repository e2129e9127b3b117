"""Data contracts of the data layer.

:class:`KittiObjects` is one label file (KITTI camera frame, as the devkit reads it);
:class:`Sample` and :class:`Batch` are what the training loop feeds a detector (LiDAR frame).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from torch import Tensor

CLASS_NAMES = ("Car", "Pedestrian", "Cyclist")
"""The evaluated classes, in label-index order."""


@dataclass
class KittiObjects:
    """The objects of one frame as a KITTI ``label_2`` file lists them (struct of arrays, K rows).

    name:       (K,) str, e.g. 'Car', 'Van', 'DontCare'.
    truncated:  (K,) float in [0, 1].
    occluded:   (K,) int, 0 visible .. 3 unknown.
    alpha:      (K,) float observation angle, radians.
    bbox:       (K, 4) float 2D box (left, top, right, bottom), pixels.
    dimensions: (K, 3) float (h, w, l), metres.
    location:   (K, 3) float bottom centre in the rectified camera frame, metres.
    rotation_y: (K,) float, radians.
    score:      (K,) float, only for predictions (None for ground truth).
    """

    name: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    bbox: np.ndarray
    dimensions: np.ndarray
    location: np.ndarray
    rotation_y: np.ndarray
    score: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.name)


@dataclass
class Sample:
    """One training frame in the LiDAR frame.

    points:     (N, 4) float32 x, y, z, reflectance.
    boxes:      (M, 7) float32 LiDAR boxes of the evaluated classes.
    labels:     (M,) int64 index into ``CLASS_NAMES``.
    difficulty: (M,) int64 0 easy, 1 moderate, 2 hard, -1 none of them.
    point_labels: (N,) int64 class of each point (SeSame's 4 classes, :data:`bench.data.semantic_kitti.
                DETECTION_CLASSES`) when the dataset was asked for them (segmentation training), else None.
    """

    frame_id: str
    points: Tensor
    boxes: Tensor
    labels: Tensor
    difficulty: Tensor
    point_labels: Tensor | None = None


@dataclass
class Batch:
    """A collated batch: lists keep each frame's variable-sized cloud and boxes (and, for
    segmentation training, each cloud's per-point labels; empty otherwise). ``voxels``: the
    detector's inputs prepared by the loader (:class:`models.types.Voxels`, with a sparse
    encoder's rulebook; ``train.speed.prepare_in_loader``), else None. They stay on the CPU."""

    frame_ids: list[str]
    points: list[Tensor]
    boxes: list[Tensor]
    labels: list[Tensor]
    difficulty: list[Tensor] = field(default_factory=list)
    point_labels: list[Tensor] = field(default_factory=list)
    voxels: Any = None

    def __len__(self) -> int:
        return len(self.frame_ids)

    def to(self, device) -> "Batch":
        if self.voxels is not None and not str(device).startswith("cpu"):
            raise ValueError(f"a batch with voxels prepared by the loader (train.speed.prepare_in_loader) "
                             f"trains on the CPU only, not on {device}")
        return Batch(self.frame_ids, [p.to(device) for p in self.points], [b.to(device) for b in self.boxes],
                     [l.to(device) for l in self.labels], [d.to(device) for d in self.difficulty],
                     [p.to(device) for p in self.point_labels], self.voxels)
