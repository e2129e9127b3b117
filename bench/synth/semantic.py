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

SeSame's detector input reads 4 classes of these, :func:`detection_classes`:
0 background, 1 car (10, 252 moving-car), 2 pedestrian (30, 254 moving-person),
3 cyclist (31, 253 moving-bicyclist).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from bench.io_atomic import atomic_write_bytes
from bench.synth.scene import GROUND, LABEL_CLASSES, Scene

SEMANTIC_KITTI_IDS: dict[str, int] = {"ground": 40, "Car": 10, "Van": 20, "Truck": 18, "Pedestrian": 30,
                                      "Cyclist": 31, "Pole": 80, "Wall": 51, "Building": 50, "Vegetation": 70}
"""Simulator class -> SemanticKITTI raw class id (see the module doc); absent classes -> 0."""

SEMANTIC_KITTI_NAMES: dict[int, str] = {0: "unlabeled", 10: "car", 11: "bicycle", 18: "truck", 20: "other-vehicle",
                                        30: "person", 31: "bicyclist", 40: "road", 50: "building", 51: "fence",
                                        70: "vegetation", 71: "trunk", 80: "pole", 252: "moving-car",
                                        253: "moving-bicyclist", 254: "moving-person"}

DETECTION_CLASSES = ("background", "car", "pedestrian", "cyclist")
"""The 4 classes of SeSame's one-hot point features, in column order."""
_TO_DETECTION = {10: 1, 252: 1, 30: 2, 254: 2, 31: 3, 253: 3}


def semantic_labels(scene: Scene, hit: np.ndarray) -> np.ndarray:
    """(N,) uint32 SemanticKITTI labels of a scan's points from ``Scan.hit`` (object index or GROUND)."""
    cls_ids = np.array([SEMANTIC_KITTI_IDS.get(o.cls, 0) for o in scene.objects] + [SEMANTIC_KITTI_IDS["ground"]],
                       dtype=np.uint32)
    inst = np.array([i + 1 if o.cls in LABEL_CLASSES else 0 for i, o in enumerate(scene.objects)] + [0],
                    dtype=np.uint32)
    idx = np.where(hit == GROUND, len(scene.objects), hit)            # ground is the last entry
    return cls_ids[idx] | (inst[idx] << np.uint32(16))


def write_semantic_labels(path: str | os.PathLike, labels: np.ndarray) -> None:
    """Write (N,) uint32 labels as a SemanticKITTI ``.label`` file (atomically)."""
    atomic_write_bytes(Path(path), np.ascontiguousarray(labels, dtype="<u4").tobytes())


def read_semantic_labels(path: str | os.PathLike, num_points: int | None = None) -> np.ndarray:
    """(N,) uint32 labels of a ``.label`` file; checks the size (and, given, the point count)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"semantic label file {path} does not exist (frames simulated by bench.synth "
                                f"have training/labels/; regenerate the dataset or paint with predicted labels)")
    raw = path.read_bytes()
    if len(raw) % 4:
        raise ValueError(f"{path}: {len(raw)} bytes is not a whole number of uint32 labels")
    labels = np.frombuffer(raw, dtype="<u4").astype(np.uint32)
    if num_points is not None and len(labels) != num_points:
        raise ValueError(f"{path}: {len(labels)} labels for {num_points} points of the frame's cloud")
    return labels


def detection_classes(labels: np.ndarray) -> np.ndarray:
    """(N,) int64 in 0..3 (:data:`DETECTION_CLASSES`) from SemanticKITTI uint32 labels."""
    lut = np.zeros(260, dtype=np.int64)
    for k, v in _TO_DETECTION.items():
        lut[k] = v
    sem = (labels & np.uint32(0xFFFF)).astype(np.int64)
    return np.where(sem < len(lut), lut[np.minimum(sem, len(lut) - 1)], 0)
