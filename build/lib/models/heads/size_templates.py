"""Size templates of the bin head: one or more ``(l, w, h)`` per class.

* :data:`KITTI_SIZE_TEMPLATES`: one size template per KITTI class, the mean training-set sizes
  PointPillars / OpenPCDet also use as anchor sizes (Pillar-Bin's "class size templates"; one
  per class is the minimum).
* :func:`size_templates_from_boxes`: ``k`` templates per class by k-means in log-size, for
  datasets whose size statistics differ (e.g. the UGV sensor's scenes).
* :func:`templates_tensor`: the templates of the classes a head predicts, in label order.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import torch
from torch import Tensor

KITTI_SIZE_TEMPLATES: dict[str, list[list[float]]] = {
    "Car": [[3.9, 1.6, 1.56]],
    "Pedestrian": [[0.8, 0.6, 1.73]],
    "Cyclist": [[1.76, 0.6, 1.73]],
}
"""Per-class ``(l, w, h)`` size templates, metres (KITTI training-set means)."""


def size_templates_from_boxes(boxes: Tensor, labels: Tensor, class_names: Sequence[str], k: int = 1,
                              iters: int = 20, seed: int = 0) -> dict[str, list[list[float]]]:
    """``k`` size templates per class by k-means on log-size (a ratio-aware distance).

    Args:
        boxes: (M, 7) LiDAR boxes of a training set; only ``l, w, h`` (columns 3:6) are read.
        labels: (M,) int64 class index into ``class_names``.
        class_names: names of the classes, in label order.
        k: templates per class.
        iters: Lloyd iterations.
        seed: seed of the initial centre choice.
    Returns:
        ``{class name: [[l, w, h], ...]}`` with ``k`` rows per class, sorted by volume, ready for
        ``model.head.size_templates``.
    Raises:
        ValueError: when a class has fewer than ``k`` boxes (its name is in the message).
    """
    gen = torch.Generator().manual_seed(seed)
    out: dict[str, list[list[float]]] = {}
    for c, name in enumerate(class_names):                  # loop over classes, not boxes
        logs = torch.log(boxes[labels == c, 3:6].double().clamp_min(1e-3))
        if len(logs) < k:
            raise ValueError(f"size_templates_from_boxes: class {name!r} has {len(logs)} boxes, fewer than k={k}")
        centres = logs[torch.randperm(len(logs), generator=gen)[:k]]
        for _ in range(iters):
            assign = torch.cdist(logs, centres).argmin(1)                       # (M_c,)
            sums = torch.zeros_like(centres).index_add_(0, assign, logs)
            counts = torch.bincount(assign, minlength=k)[:, None]
            # an empty cluster keeps its centre rather than collapsing to log-size 0
            centres = torch.where(counts > 0, sums / counts.clamp_min(1), centres)
        order = centres.sum(1).argsort()                                        # by log-volume
        out[name] = torch.exp(centres[order]).float().tolist()
    return out


def templates_tensor(size_templates: Mapping[str, Sequence[Sequence[float]]], class_names: Sequence[str]) -> Tensor:
    """``{class: [[l, w, h], ...]}`` -> (C, K, 3) tensor in ``class_names`` order.

    Raises:
        KeyError / ValueError naming the missing class or the mismatched key.
    """
    rows = []
    for name in class_names:
        if name not in size_templates:
            raise KeyError(f"model.head.size_templates has no entry for class {name!r} "
                           f"(has {sorted(size_templates)})")
        t = torch.as_tensor([list(map(float, r)) for r in size_templates[name]], dtype=torch.float32)
        if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0 or (t <= 0).any():
            raise ValueError(f"model.head.size_templates.{name} must be a non-empty list of positive "
                             f"[l, w, h] triples, got {size_templates[name]}")
        rows.append(t)
    ks = {len(r) for r in rows}
    if len(ks) != 1:
        raise ValueError(f"model.head.size_templates: every class needs the same number of templates, "
                         f"got {dict(zip(class_names, (len(r) for r in rows)))}")
    return torch.stack(rows)
