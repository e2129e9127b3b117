"""A label set flattened for evaluation: every frame's objects in one array per field.

The devkit works frame by frame in Python-hostile nested loops; we flatten all frames once
(ground truth and predictions separately, keeping file order inside each frame, which the
devkit's greedy matching depends on) and compute every (ground truth, detection) overlap of
the same frame in one vectorized pass per metric.

Overlaps follow ``evaluate_object_3d_offline.cpp``:

* ``bbox``: 2D image IoU (``imageBoxOverlap``);
* ``bev``: rotated IoU of the footprints in the camera x-z plane (``groundBoxOverlap``);
* ``3d``: footprint intersection x overlap of the camera-y extents ``[y - h, y]`` over the
  union volume (``box3DOverlap``).

A camera box (location (x, y, z) bottom centre, dims (h, w, l), rotation_y) is mapped to the
z-up row ``(x, z, h / 2 - y, l, w, h, -rotation_y)`` of :mod:`bench.geometry.boxes`, whose
footprint is exactly the devkit's polygon, so :mod:`bench.geometry.iou` computes it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from bench.data.types import KittiObjects
from bench.geometry.iou import bev_intersection_pairs

METRICS = ("bbox", "bev", "3d")
"""Overlap metrics; AOS reuses the ``bbox`` matching."""


@dataclass
class FlatObjects:
    """All frames' objects, concatenated (K rows), frame-major in file order.

    frame: (K,) int64 frame index; name: (K,) lower-case class; bbox: (K, 4) float64;
    box: (K, 7) float64 z-up rows (see module docstring); alpha, truncated: (K,) float64;
    occluded: (K,) int64; score: (K,) float64 (zeros for ground truth); start: (F + 1,) offsets.
    """

    frame: np.ndarray
    name: np.ndarray
    bbox: np.ndarray
    box: np.ndarray
    alpha: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    score: np.ndarray
    start: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)

    def take(self, idx: np.ndarray) -> "FlatObjects":
        """Rows ``idx`` (frame offsets are recomputed)."""
        frame = self.frame[idx]
        n_frames = len(self.start) - 1
        start = np.concatenate([[0], np.cumsum(np.bincount(frame, minlength=n_frames))])
        return FlatObjects(frame, self.name[idx], self.bbox[idx], self.box[idx], self.alpha[idx],
                           self.truncated[idx], self.occluded[idx], self.score[idx], start)


def flatten(frames: Sequence[KittiObjects], with_score: bool) -> FlatObjects:
    """Concatenate frames into a :class:`FlatObjects`."""
    counts = np.array([len(f) for f in frames], dtype=np.int64)
    frame = np.repeat(np.arange(len(frames), dtype=np.int64), counts)

    def cat(field, shape):
        parts = [np.asarray(getattr(f, field), dtype=np.float64).reshape(shape) for f in frames if len(f)]
        return np.concatenate(parts) if parts else np.zeros((0,) + shape[1:])

    dims, loc, ry = cat("dimensions", (-1, 3)), cat("location", (-1, 3)), cat("rotation_y", (-1,))
    box = np.stack([loc[:, 0], loc[:, 2], dims[:, 0] / 2 - loc[:, 1], dims[:, 2], dims[:, 1], dims[:, 0], -ry], 1) \
        if len(frame) else np.zeros((0, 7))
    names = [np.char.lower(np.asarray(f.name).astype(str)) for f in frames if len(f)]
    score = cat("score", (-1,)) if with_score else np.zeros(len(frame))
    return FlatObjects(frame=frame, name=np.concatenate(names) if names else np.zeros(0, dtype="<U16"),
                       bbox=cat("bbox", (-1, 4)), box=box, alpha=cat("alpha", (-1,)),
                       truncated=cat("truncated", (-1,)), occluded=cat("occluded", (-1,)).astype(np.int64),
                       score=score, start=np.concatenate([[0], np.cumsum(counts)]))


def frame_pairs(a: FlatObjects, b: FlatObjects) -> tuple[np.ndarray, np.ndarray]:
    """Every (i, j) with a row i of ``a`` and a row j of ``b`` in the same frame -> two (P,) arrays."""
    n_b = np.diff(b.start)[a.frame]                        # detections in each a-row's frame
    i = np.repeat(np.arange(len(a)), n_b)
    block = np.repeat(np.cumsum(n_b) - n_b, n_b)           # first pair of each a-row
    j = b.start[a.frame[i]] + (np.arange(len(i)) - block)
    return i, j


def image_overlap(det_bbox: np.ndarray, gt_bbox: np.ndarray, criterion: int) -> np.ndarray:
    """The devkit's ``imageBoxOverlap`` for row pairs (P, 4), (P, 4) -> (P,); criterion 0 divides by the detection's area."""
    x1 = np.maximum(det_bbox[:, 0], gt_bbox[:, 0])
    y1 = np.maximum(det_bbox[:, 1], gt_bbox[:, 1])
    x2 = np.minimum(det_bbox[:, 2], gt_bbox[:, 2])
    y2 = np.minimum(det_bbox[:, 3], gt_bbox[:, 3])
    w, h = x2 - x1, y2 - y1
    inter = w * h
    area_d = (det_bbox[:, 2] - det_bbox[:, 0]) * (det_bbox[:, 3] - det_bbox[:, 1])
    area_g = (gt_bbox[:, 2] - gt_bbox[:, 0]) * (gt_bbox[:, 3] - gt_bbox[:, 1])
    denom = area_d + area_g - inter if criterion == -1 else area_d
    ok = (w > 0) & (h > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ok, inter / np.where(ok, denom, 1.0), 0.0)


def box_overlap(det_box: np.ndarray, gt_box: np.ndarray, with_height: bool, criterion: int) -> np.ndarray:
    """The devkit's ``groundBoxOverlap`` / ``box3DOverlap`` for row pairs (P, 7), (P, 7) -> (P,).

    Pairs whose footprints' bounding circles are apart are 0 without clipping.
    """
    out = np.zeros(len(det_box))
    reach = 0.5 * (np.hypot(det_box[:, 3], det_box[:, 4]) + np.hypot(gt_box[:, 3], gt_box[:, 4]))
    near = np.flatnonzero(np.hypot(det_box[:, 0] - gt_box[:, 0], det_box[:, 1] - gt_box[:, 1]) < reach)
    if len(near) == 0:
        return out
    d, g = det_box[near], gt_box[near]
    inter = bev_intersection_pairs(torch.from_numpy(d), torch.from_numpy(g)).numpy()
    size_d, size_g = d[:, 3] * d[:, 4], g[:, 3] * g[:, 4]
    if with_height:
        top = np.minimum(d[:, 2] + d[:, 5] / 2, g[:, 2] + g[:, 5] / 2)
        bottom = np.maximum(d[:, 2] - d[:, 5] / 2, g[:, 2] - g[:, 5] / 2)
        inter = inter * np.maximum(top - bottom, 0.0)
        size_d, size_g = size_d * d[:, 5], size_g * g[:, 5]
    denom = size_d + size_g - inter if criterion == -1 else size_d
    with np.errstate(divide="ignore", invalid="ignore"):
        out[near] = np.where(denom != 0, inter / np.where(denom != 0, denom, 1.0), 0.0)
    return out


def pair_overlap(det: FlatObjects, gt: FlatObjects, det_idx: np.ndarray, gt_idx: np.ndarray,
                 metric: str, criterion: int = -1) -> np.ndarray:
    """Overlap of detection rows ``det_idx`` with ground-truth rows ``gt_idx`` (P,) under ``metric``."""
    if metric == "bbox":
        return image_overlap(det.bbox[det_idx], gt.bbox[gt_idx], criterion)
    if metric in ("bev", "3d"):
        return box_overlap(det.box[det_idx], gt.box[gt_idx], metric == "3d", criterion)
    raise ValueError(f"unknown metric {metric!r}; expected one of {METRICS}")
