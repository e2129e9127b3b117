"""Painted clouds: points that carry their semantic class, SeSame's detector input.

A painted frame is ``training/<velodyne_dir>/NNNNNN.bin`` with 8 float32 columns per point:
x, y, z, reflectance and a one-hot [background, car, pedestrian, cyclist]
(:data:`bench.data.semantic_kitti.DETECTION_CLASSES`), in the order of the source cloud. The classes
come from SemanticKITTI-layout ``.label`` files in ``training/<labels_dir>/``:

* ``labels`` on a simulated root: the simulator's ground truth (the upper bound of painting);
* a folder of predicted labels - written by a segmentation network the user runs on real KITTI
  (e.g. Cylinder3D, as SeSame does) - one ``.label`` per ``velodyne`` frame;

or, with ``paint.checkpoint``, from the argmax of the harness's own segmentation network
(:class:`models.segmentation.pillar_seg.PillarSegmenter`, config ``paint.segmenter``) run on each
source cloud: predicted painting (``configs/dataset/synth_painted_pred.yaml``).

The painted folder is a cache next to the source clouds: written once, into a temporary folder
renamed into place when complete, under a file lock (parallel runs paint once). The dataset
config's ``paint`` block names the folders (``configs/dataset/synth_painted_gt.yaml``). A folder
painted with predictions holds a manifest (:data:`MANIFEST`) with the checkpoint's SHA-256; a
later run whose ``paint.checkpoint`` differs stops naming the manifest, both files and the key,
rather than train on another network's classes. Painting a folder afresh also deletes the GT
databases cut from an older folder of that name (``gt_database/<split>_<velodyne_dir>``).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from omegaconf import OmegaConf

from bench.data import kitti
from bench.data.default import ensure_dataset, file_lock
from bench.data.gt_database import database_dir
from bench.data.kitti import split_folder
from bench.data.semantic_kitti import (
    DETECTION_CLASSES,
    detection_classes,
    read_semantic_labels,
)
from bench.io_atomic import atomic_write_json
from models.build import build_detector, compose_model, is_segmentation, model_state_dict
from models.segmentation.painted import paint_points

PAINTED_FEATURES = kitti.POINT_FEATURES + len(DETECTION_CLASSES)
"""Columns of a painted point: x, y, z, r + the 4-class one-hot."""

MANIFEST = "paint.json"
"""The record a folder painted with predictions carries: segmenter, checkpoint and its SHA-256."""

Classify = Callable[[np.ndarray, Path], np.ndarray]
"""(N, 4) points of a frame and its source ``.bin`` path -> (N,) int64 classes in 0..3."""


class PaintedCacheMismatch(ValueError):
    """A painted folder made from another checkpoint than the config names."""


def paint(points: np.ndarray, classes: np.ndarray) -> np.ndarray:
    """(N, 4) points and (N,) classes in 0..3 -> (N, 8) float32 painted points
    (:func:`models.segmentation.painted.paint_points` on arrays)."""
    pts = torch.from_numpy(np.ascontiguousarray(points[:, : kitti.POINT_FEATURES], dtype=np.float32))
    return paint_points(pts, torch.from_numpy(np.asarray(classes, dtype=np.int64)), len(DETECTION_CLASSES)).numpy()


def _frame_ids(root: Path, splits: list[str]) -> list[tuple[str, str]]:
    """(folder, frame id) of every frame in ``splits``."""
    out = []
    for split in splits:
        ids = (root / "ImageSets" / f"{split}.txt").read_text().split()
        out += [(split_folder(split), i) for i in ids]
    return sorted(set(out))


def ground_truth_classes(labels_dir: str) -> Classify:
    """Classes read from ``<folder>/<labels_dir>/NNNNNN.label`` beside each source cloud."""
    def classify(points: np.ndarray, source: Path) -> np.ndarray:
        path = source.parent.parent / labels_dir / (source.stem + ".label")
        return detection_classes(read_semantic_labels(path, len(points)))
    return classify


def paint_root(root: str | os.PathLike, splits: list[str], labels_dir: str = "labels",
               source_velodyne_dir: str = "velodyne", velodyne_dir: str = "velodyne_painted_gt",
               classify: Classify | None = None, manifest: dict[str, Any] | None = None) -> Path:
    """Write ``<folder>/<velodyne_dir>/`` of ``root`` for the frames of ``splits`` (if absent) and return it.

    ``classify`` gives each frame's classes (default: :func:`ground_truth_classes` of
    ``labels_dir``); ``manifest``, when given, is written into each painted folder as
    :data:`MANIFEST`. Raises ``FileNotFoundError`` / ``ValueError`` naming the label file that is
    missing or whose count disagrees with its cloud.
    """
    root = Path(root)
    classify = classify or ground_truth_classes(labels_dir)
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
                    source = root / folder / source_velodyne_dir / f"{frame}.bin"
                    pts = kitti.read_points(source)
                    (tmp / f"{frame}.bin").write_bytes(paint(pts, classify(pts, source)).tobytes())
                if manifest is not None:
                    atomic_write_json(tmp / MANIFEST, manifest)
                for split in splits:   # databases cut from an older folder of this name are stale
                    shutil.rmtree(database_dir(root, split, velodyne_dir), ignore_errors=True)
                tmp.rename(root / folder / velodyne_dir)
            finally:
                if tmp.exists():
                    shutil.rmtree(tmp)
    return out


def sha256_of(path: Path) -> str:
    """Hex SHA-256 of a file (read in 1 MiB blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _checkpoint_file(paint_cfg: Any) -> Path:
    """The ``paint.checkpoint`` file (a ``.pt`` of ``python -m bench.train model=<segmenter>``)."""
    ckpt = paint_cfg.get("checkpoint")
    if not ckpt:
        raise ValueError("dataset.paint.checkpoint is null: predicted painting needs a segmentation checkpoint, "
                         "e.g. dataset.paint.checkpoint=results/runs/<seg run>/checkpoints/epoch_005.pt "
                         "(python -m bench.train model=seg_pillar_cpu dataset=synth_painted_gt trains one)")
    path = Path(str(ckpt)).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"dataset.paint.checkpoint={ckpt}: {path.resolve()} is not a file "
                                f"(give the .pt file under <run>/checkpoints/)")
    return path


def load_segmenter(name: str, checkpoint: Path) -> torch.nn.Module:
    """The segmentation network of ``configs/model/<name>.yaml`` with ``checkpoint``'s weights
    (strict), in eval mode. A checkpoint of another network fails naming both."""
    if not Path(checkpoint).is_file():
        raise FileNotFoundError(f"dataset.paint.checkpoint={checkpoint}: {Path(checkpoint).resolve()} is not a file "
                                f"(give the .pt file under <run>/checkpoints/)")
    model_cfg = compose_model(name)
    if not is_segmentation(model_cfg):
        raise ValueError(f"dataset.paint.segmenter={name}: configs/model/{name}.yaml is not a segmentation "
                         f"network (it has no 'segmenter' node); use e.g. seg_pillar_cpu")
    model = build_detector(model_cfg)
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    written_by = (state.get("meta") or {}).get("model") if isinstance(state, dict) else None
    if written_by is not None and written_by != name:
        raise ValueError(f"dataset.paint.checkpoint={checkpoint} was trained as model={written_by}, but "
                         f"dataset.paint.segmenter={name}; set dataset.paint.segmenter={written_by}")
    try:
        model.load_state_dict(model_state_dict(state), strict=True)
    except RuntimeError as e:
        raise ValueError(f"dataset.paint.checkpoint={checkpoint} does not fit dataset.paint.segmenter={name}: {e}") from None
    return model.eval()


def predicted_classes(model: torch.nn.Module) -> Classify:
    """Classes predicted by a segmentation network (``model.predict``), one frame at a time."""
    def classify(points: np.ndarray, source: Path) -> np.ndarray:
        with torch.inference_mode():
            return model.predict([torch.from_numpy(points[:, : kitti.POINT_FEATURES].copy())])[0].numpy()
    return classify


def check_manifest(folder: Path, manifest: dict[str, Any]) -> None:
    """Raise :class:`PaintedCacheMismatch` when ``folder``'s manifest records another checkpoint
    (or none: a folder painted otherwise) than ``manifest``."""
    path = folder / MANIFEST
    if not folder.is_dir():
        return
    recorded = json.loads(path.read_text()) if path.is_file() else {}
    if recorded.get("checkpoint_sha256") != manifest["checkpoint_sha256"]:
        raise PaintedCacheMismatch(
            f"{path}: the painted clouds in {folder} were predicted with checkpoint "
            f"{recorded.get('checkpoint', '(no manifest)')} (sha256 {recorded.get('checkpoint_sha256')}), but "
            f"dataset.paint.checkpoint={manifest['checkpoint']} has sha256 {manifest['checkpoint_sha256']}; "
            f"delete {folder} to repaint, or set dataset.velodyne_dir=<another folder>")


def _paint_predicted(root: Path, dataset_cfg: Any, splits: list[str]) -> None:
    """Paint ``dataset_cfg.velodyne_dir`` with the predictions of ``paint.segmenter`` at
    ``paint.checkpoint``, or check that the existing folders were painted with that checkpoint."""
    p = dataset_cfg.paint
    ckpt = _checkpoint_file(p)
    name = str(p.get("segmenter", "seg_pillar_cpu"))
    manifest = {"labels": "predicted", "segmenter": name, "checkpoint": str(ckpt.resolve()),
                "checkpoint_sha256": sha256_of(ckpt)}
    folders = sorted({root / f / dataset_cfg.velodyne_dir for f, _ in _frame_ids(root, splits)})
    for folder in folders:
        check_manifest(folder, manifest)
    if all(f.is_dir() for f in folders):
        return
    paint_root(root, splits, source_velodyne_dir=p.get("source_velodyne_dir", "velodyne"),
               velodyne_dir=dataset_cfg.velodyne_dir, classify=predicted_classes(load_segmenter(name, ckpt)),
               manifest=manifest)
    for folder in folders:   # a parallel run may have painted it first, from another checkpoint
        check_manifest(folder, manifest)


def check_ground_truth_painted(dataset_cfg: Any) -> None:
    """Per-point labels (segmentation training) come from a painted dataset's one-hot: it must be
    painted with the ground truth - not predictions, not at all - or the error names the dataset."""
    p = dataset_cfg.get("paint")
    if not p or p.get("checkpoint"):
        why = "is not painted" if not p else f"is painted with predictions (dataset.paint.checkpoint={p.checkpoint})"
        raise ValueError(f"a segmentation model trains on each point's true class, but dataset "
                         f"{dataset_cfg.get('name')} {why}; use a ground-truth painted dataset "
                         f"(dataset=synth_painted_gt, synth_tiny_painted_gt, or kitti_painted with "
                         f"dataset.paint.labels_dir naming true labels)")


def ensure_painted(dataset_cfg: Any) -> Path:
    """The root of a painted dataset config: the source dataset (generated if it is the default
    synthetic one) with its ``velodyne_dir`` painted from ``paint.labels_dir`` or, with
    ``paint.checkpoint``, from a segmentation network's predictions."""
    p = dataset_cfg.paint
    if int(dataset_cfg.get("num_features", PAINTED_FEATURES)) != PAINTED_FEATURES:
        raise ValueError(f"dataset.num_features={dataset_cfg.num_features}, but painted points have "
                         f"{PAINTED_FEATURES} columns (x, y, z, r + {len(DETECTION_CLASSES)} classes)")
    source = OmegaConf.merge(dataset_cfg, {"velodyne_dir": p.get("source_velodyne_dir", "velodyne")})
    root = ensure_dataset(source)
    splits = [s for s in dict.fromkeys([dataset_cfg.get("train_split", "train"), dataset_cfg.get("val_split", "val")]) if s]
    if p.get("checkpoint") is not None or "segmenter" in p:
        _paint_predicted(root, dataset_cfg, splits)
    else:
        paint_root(root, splits, p.get("labels_dir", "labels"), p.get("source_velodyne_dir", "velodyne"),
                   dataset_cfg.velodyne_dir)
    return root
