"""SemanticKITTI's per-point label files (``labels/NNNNNN.label``) and SeSame's 4 detection classes.

One little-endian uint32 per point of the matching ``velodyne/NNNNNN.bin``, in the same order;
the lower 16 bits are the SemanticKITTI class id, the upper 16 the instance id (semantic-kitti-api
README: "the lower 16 bits correspond to the label. The upper 16 bits encode the instance id").
The simulator writes them (:mod:`bench.synth.semantic`); painting reads them
(:mod:`bench.data.painting`).

SeSame's detector input reads 4 classes of these, :func:`detection_classes`:
0 background, 1 car (10, 252 moving-car), 2 pedestrian (30, 254 moving-person),
3 cyclist (31, 253 moving-bicyclist).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from bench.io_atomic import atomic_write_bytes

SEMANTIC_KITTI_NAMES: dict[int, str] = {0: "unlabeled", 10: "car", 11: "bicycle", 18: "truck", 20: "other-vehicle",
                                        30: "person", 31: "bicyclist", 40: "road", 50: "building", 51: "fence",
                                        70: "vegetation", 71: "trunk", 80: "pole", 252: "moving-car",
                                        253: "moving-bicyclist", 254: "moving-person"}

DETECTION_CLASSES = ("background", "car", "pedestrian", "cyclist")
"""The 4 classes of SeSame's one-hot point features, in column order."""
_TO_DETECTION = {10: 1, 252: 1, 30: 2, 254: 2, 31: 3, 253: 3}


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
