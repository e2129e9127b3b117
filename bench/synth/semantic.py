"""Per-point semantic labels of simulated frames, in SemanticKITTI's layout.

The simulator knows what every ray hit, so each frame also gets ``training/labels/NNNNNN.label``:
one little-endian uint32 per point of ``velodyne/NNNNNN.bin``, in the same order; the lower 16
bits are the SemanticKITTI class id, the upper 16 the instance id (object index + 1 for the
objects that get KITTI label lines, 0 for ground and other structure), as SemanticKITTI's
``.label`` files (semantic-kitti-api README: "the lower 16 bits correspond to the label. The
upper 16 bits encode the instance id").

Class map (simulator class -> SemanticKITTI id, name), :data:`SEMANTIC_KITTI_IDS`:

    ground      -> 40 road           Car        -> 10 car        Van   -> 20 other-vehicle
    Truck       -> 18 truck          Pedestrian -> 30 person     Cyclist -> 31 bicyclist
    Pole        -> 80 pole           Wall       -> 51 fence      Building -> 50 building
    Vegetation  -> 70 vegetation     anything else -> 0 unlabeled

The ray caster tells objects apart, not their parts: a cyclist's bicycle is labelled bicyclist
with its rider (SemanticKITTI labels the bicycle 11), a tree's trunk vegetation (SemanticKITTI:
71 trunk). Vans are other-vehicle because KITTI's detection labels keep Van apart from Car.

The file format, the class names and SeSame's 4 detection classes are the data layer's
(:mod:`bench.data.semantic_kitti`), re-exported here.
"""
from __future__ import annotations

import numpy as np

from bench.data.semantic_kitti import (
    DETECTION_CLASSES,
    SEMANTIC_KITTI_NAMES,
    detection_classes,
    read_semantic_labels,
    write_semantic_labels,
)
from bench.synth.scene import GROUND, LABEL_CLASSES, Scene

__all__ = ["SEMANTIC_KITTI_IDS", "SEMANTIC_KITTI_NAMES", "DETECTION_CLASSES", "semantic_labels",
           "write_semantic_labels", "read_semantic_labels", "detection_classes"]

SEMANTIC_KITTI_IDS: dict[str, int] = {"ground": 40, "Car": 10, "Van": 20, "Truck": 18, "Pedestrian": 30,
                                      "Cyclist": 31, "Pole": 80, "Wall": 51, "Building": 50, "Vegetation": 70}
"""Simulator class -> SemanticKITTI raw class id (see the module doc); absent classes -> 0."""


def semantic_labels(scene: Scene, hit: np.ndarray) -> np.ndarray:
    """(N,) uint32 SemanticKITTI labels of a scan's points from ``Scan.hit`` (object index or GROUND)."""
    cls_ids = np.array([SEMANTIC_KITTI_IDS.get(o.cls, 0) for o in scene.objects] + [SEMANTIC_KITTI_IDS["ground"]],
                       dtype=np.uint32)
    inst = np.array([i + 1 if o.cls in LABEL_CLASSES else 0 for i, o in enumerate(scene.objects)] + [0],
                    dtype=np.uint32)
    idx = np.where(hit == GROUND, len(scene.objects), hit)            # ground is the last entry
    return cls_ids[idx] | (inst[idx] << np.uint32(16))
