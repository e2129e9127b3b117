"""Painted clouds: points that carry their semantic class, SeSame's detector input.

A painted frame is ``training/<velodyne_dir>/NNNNNN.bin`` with 8 float32 columns per point:
x, y, z, reflectance and a one-hot [background, car, pedestrian, cyclist]
(:data:`bench.data.semantic_kitti.DETECTION_CLASSES`), in the order of the source cloud. The classes
come from SemanticKITTI-layout ``.label`` files in ``training/<labels_dir>/``:

* ``labels`` on a simulated root: the simulator's ground truth (the upper bound of painting);
* a folder of predicted labels - written by a segmentation network, ours or one the user runs on
  real KITTI (e.g. Cylinder3D, as SeSame does) - one ``.label`` per ``velodyne`` frame.

The painted folder is a cache next to the source clouds: written once, into a temporary folder
renamed into place when complete, under a file lock (parallel runs paint once). The dataset
config's ``paint`` block names the folders (``configs/dataset/synth_painted_gt.yaml``).
"""
from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import OmegaConf

from bench.data import kitti
from bench.data.default import ensure_dataset, file_lock
from bench.data.kitti import split_folder
from bench.data.semantic_kitti import (
    DETECTION_CLASSES,
    detection_classes,
    read_semantic_labels,
)

PAINTED_FEATURES = kitti.POINT_FEATURES + len(DETECTION_CLASSES)
"""Columns of a painted point: x, y, z, r + the 4-class one-hot."""


def paint(points: np.ndarray, classes: np.ndarray) -> np.ndarray:
    """(N, 4) points and (N,) classes in 0..3 -> (N, 8) float32 painted points."""
    if len(points) != len(classes):
        raise ValueError(f"paint: {len(points)} points but {len(classes)} classes")
    one_hot = np.eye(len(DETECTION_CLASSES), dtype=np.float32)[classes]
    return np.concatenate([points[:, : kitti.POINT_FEATURES].astype(np.float32), one_hot], axis=1)


def _frame_ids(root: Path, splits: list[str]) -> list[tuple[str, str]]:
    """(folder, frame id) of every frame in ``splits``."""
    out = []
    for split in splits:
        ids = (root / "ImageSets" / f"{split}.txt").read_text().split()
        out += [(split_folder(split), i) for i in ids]
    return sorted(set(out))


def paint_root(root: str | os.PathLike, splits: list[str], labels_dir: str = "labels",
               source_velodyne_dir: str = "velodyne", velodyne_dir: str = "velodyne_painted_gt") -> Path:
    """Write ``<folder>/<velodyne_dir>/`` of ``root`` for the frames of ``splits`` (if absent) and return it.

    Raises ``FileNotFoundError`` / ``ValueError`` naming the label file that is missing or whose
    count disagrees with its cloud.
    """
    root = Path(root)
    frames = _frame_ids(root, splits)
    folders = sorted({f for f, _ in frames})
    out = root / folders[0] / velodyne_dir if folders else root / "training" / velodyne_dir
    with file_lock(root / f".{velodyne_dir}.lock"):
        todo = [f for f in folders if not (root / f / velodyne_dir).is_dir()]
        for folder in todo:
            tmp = root / folder / f".{velodyne_dir}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
            tmp.mkdir(parents=True)
            try:
                for _, frame in (x for x in frames if x[0] == folder):
                    pts = kitti.read_points(root / folder / source_velodyne_dir / f"{frame}.bin")
                    labels = read_semantic_labels(root / folder / labels_dir / f"{frame}.label", len(pts))
                    painted = paint(pts, detection_classes(labels))
                    (tmp / f"{frame}.bin").write_bytes(painted.tobytes())
                tmp.rename(root / folder / velodyne_dir)
            finally:
                if tmp.exists():
                    shutil.rmtree(tmp)
    return out


def ensure_painted(dataset_cfg: Any) -> Path:
    """The root of a painted dataset config: the source dataset (generated if it is the default
    synthetic one) with its ``velodyne_dir`` painted from ``paint.labels_dir``."""
    p = dataset_cfg.paint
    if int(dataset_cfg.get("num_features", PAINTED_FEATURES)) != PAINTED_FEATURES:
        raise ValueError(f"dataset.num_features={dataset_cfg.num_features}, but painted points have "
                         f"{PAINTED_FEATURES} columns (x, y, z, r + {len(DETECTION_CLASSES)} classes)")
    source = OmegaConf.merge(dataset_cfg, {"velodyne_dir": p.get("source_velodyne_dir", "velodyne")})
    root = ensure_dataset(source)
    splits = [s for s in dict.fromkeys([dataset_cfg.get("train_split", "train"), dataset_cfg.get("val_split", "val")]) if s]
    paint_root(root, splits, p.get("labels_dir", "labels"), p.get("source_velodyne_dir", "velodyne"),
               dataset_cfg.velodyne_dir)
    return root
