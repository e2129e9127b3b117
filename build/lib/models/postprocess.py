"""Candidates -> final detections: score threshold, top-K, rotated BEV NMS, detection cap."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from bench.geometry.nms import rotated_nms
from models.types import Detections, FramePredictions


class PostProcessor(nn.Module):
    """Turn each frame's candidates into :class:`FramePredictions`.

    Args:
        score_threshold: candidates scoring below are dropped before NMS.
        pre_nms_top_k: at most this many best-scored candidates enter NMS; they are also what
            ``FramePredictions.candidates`` holds (for the RoI-recall study), before the threshold.
        nms_iou: BEV IoU above which a lower-scored box is suppressed.
        max_detections: cap on detections per frame after NMS.
        per_class: NMS within each class (True) or across classes (OpenPCDet's KITTI
            PointPillars uses class-agnostic NMS, ``MULTI_CLASSES_NMS: False``).
    """

    def __init__(self, score_threshold: float = 0.1, pre_nms_top_k: int = 4096, nms_iou: float = 0.01,
                 max_detections: int = 500, per_class: bool = True) -> None:
        super().__init__()
        if pre_nms_top_k < 1 or max_detections < 1:
            raise ValueError(f"pre_nms_top_k={pre_nms_top_k} and max_detections={max_detections} must be >= 1")
        if not 0.0 <= nms_iou <= 1.0:
            raise ValueError(f"nms_iou={nms_iou} must be in [0, 1]")
        self.score_threshold = float(score_threshold)
        self.pre_nms_top_k = int(pre_nms_top_k)
        self.nms_iou = float(nms_iou)
        self.max_detections = int(max_detections)
        self.per_class = bool(per_class)

    def frame(self, cand: Detections) -> FramePredictions:
        """One frame: (K, 7) candidate boxes -> detections and the sorted top-K candidates."""
        order = torch.argsort(cand.scores, descending=True, stable=True)[: self.pre_nms_top_k]
        top = Detections(cand.boxes[order], cand.scores[order], cand.labels[order])
        keep = torch.nonzero(top.scores >= self.score_threshold).squeeze(1)
        boxes, scores, labels = top.boxes[keep], top.scores[keep], top.labels[keep]
        kept = rotated_nms(boxes, scores, self.nms_iou, labels if self.per_class else None)
        kept = kept[: self.max_detections]
        return FramePredictions(Detections(boxes[kept], scores[kept], labels[kept]), top)

    def forward(self, candidates: Sequence[Detections]) -> list[FramePredictions]:
        return [self.frame(c) for c in candidates]
