"""Point-wise segmentation metrics: the confusion matrix and per-class IoU / mIoU.

IoU of class c = TP / (TP + FP + FN) over every evaluated point of the split (one matrix summed
over frames, as SemanticKITTI's benchmark scores a sequence - not a mean of per-frame IoUs).
mIoU is the mean over the classes whose IoU is defined (a class with no true and no predicted
point has none, reported null). Figures are in %, as the harness's AP.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor


def confusion_matrix(pred: Tensor, target: Tensor, num_classes: int) -> Tensor:
    """(K, K) int64 counts, rows the true class, columns the predicted one; ``pred`` and
    ``target`` (N,) int64 in 0..K-1."""
    if pred.shape != target.shape:
        raise ValueError(f"confusion_matrix: {tuple(pred.shape)} predictions for {tuple(target.shape)} targets")
    for name, t in (("prediction", pred), ("target", target)):
        if t.numel() and (int(t.min()) < 0 or int(t.max()) >= num_classes):
            raise ValueError(f"confusion_matrix: a {name} class outside 0..{num_classes - 1} "
                             f"(min {int(t.min())}, max {int(t.max())})")
    flat = target.long().cpu() * num_classes + pred.long().cpu()
    return torch.bincount(flat, minlength=num_classes * num_classes).reshape(num_classes, num_classes)


def iou_block(confusion: Tensor | np.ndarray, class_names: Sequence[str]) -> dict[str, Any]:
    """The ``segmentation`` block of metrics.json from a (K, K) confusion matrix: per-class IoU,
    mIoU and accuracy in %, point counts, the matrix itself."""
    m = np.asarray(confusion, dtype=np.int64)
    if m.shape != (len(class_names), len(class_names)):
        raise ValueError(f"confusion matrix of shape {m.shape} for {len(class_names)} classes {list(class_names)}")
    tp = np.diag(m).astype(np.float64)
    union = m.sum(0) + m.sum(1) - np.diag(m)
    iou = {c: (100.0 * tp[i] / union[i] if union[i] else None) for i, c in enumerate(class_names)}
    defined = [v for v in iou.values() if v is not None]
    total = int(m.sum())
    return {"classes": list(class_names), "iou": iou, "miou": float(np.mean(defined)) if defined else None,
            "accuracy": 100.0 * float(tp.sum()) / total if total else None, "points": total,
            "points_per_class": {c: int(m[i].sum()) for i, c in enumerate(class_names)},
            "confusion": m.tolist(), "units": "%; confusion rows = true class, columns = predicted"}
