"""SeSame end to end: a segmentation network paints each cloud, a detector reads the painted points.

    points (N, 4) ─ segmenter.predict ─> classes (N,) ─ paint_points ─> (N, 4 + K) ─ detector

What ``bench.profile`` times for a SeSame model with predicted painting (its stage ``segment``
is the segmentation network's whole forward and the painting), so the FPS and memory are those
of the deployed pipeline, not of the detector alone on points painted in advance.
"""
from __future__ import annotations

from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

SEMANTIC_CLASSES = 4
"""Columns of the one-hot a painted point carries (background, car, pedestrian, cyclist)."""


def paint_points(points: Tensor, classes: Tensor, num_classes: int = SEMANTIC_CLASSES) -> Tensor:
    """(N, >= 4) points and (N,) classes in 0..K-1 -> (N, 4 + K): x, y, z, r and the one-hot."""
    if len(points) != len(classes):
        raise ValueError(f"paint: {len(points)} points but {len(classes)} classes")
    one_hot = F.one_hot(classes.long(), num_classes).to(points.dtype)
    return torch.cat([points[:, :4], one_hot], dim=1)


class PaintedDetector(nn.Module):
    """A detector fed clouds painted by a segmentation network.

    Args:
        segmenter: e.g. :class:`models.segmentation.pillar_seg.PillarSegmenter`; ``predict``
            maps clouds (N_i, 4) to (N_i,) classes.
        detector: a :class:`models.detector.Detector` (or its inference form) reading 4 + K features.
    """

    def __init__(self, segmenter: nn.Module, detector: nn.Module) -> None:
        super().__init__()
        self.segmenter, self.detector = segmenter, detector
        self.num_classes = len(getattr(segmenter, "class_names", range(SEMANTIC_CLASSES)))

    def paint(self, points: Sequence[Tensor]) -> list[Tensor]:
        """Clouds (N_i, 4) -> painted clouds (N_i, 4 + K) with the segmenter's classes."""
        classes = self.segmenter.predict(points)
        return [paint_points(p, c, self.num_classes) for p, c in zip(points, classes)]

    def forward(self, points: Sequence[Tensor]) -> Any:
        """The detector's raw head output on the painted clouds."""
        return self.detector(self.paint(points))

    @torch.no_grad()
    def predict(self, points: Sequence[Tensor]) -> Any:
        """The detector's predictions on the painted clouds."""
        return self.detector.predict(self.paint(points))
