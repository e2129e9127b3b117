"""The proposal layer: a first stage's candidates -> the RoIs a second stage refines.

As OpenPCDet's ``RoIHeadTemplate.proposal_layer`` with ``MULTI_CLASSES_NMS: False``
(``pcdet/models/roi_heads/roi_head_template.py`` and ``class_agnostic_nms`` in
``pcdet/models/model_utils/model_nms_utils.py``): per frame, the ``pre_nms_top_n`` best-scored
candidates, class-agnostic rotated BEV NMS, the first ``post_nms_top_n`` survivors, padded with
zeros to a fixed ``(B, post_nms_top_n)`` so the RoI head sees one tensor shape.

Numbers (``tools/cfgs/kitti_models/pv_rcnn_plusplus_reproduced_by_community.yaml``, ROI_HEAD
NMS_CONFIG): training keeps 512 RoIs of the top 9000 at NMS IoU 0.8, test 100 of the top 1024 at
0.7 -- the defaults here. Note that in OpenPCDet's PV-RCNN++ with a ``CenterHead`` first stage
this layer returns early: the CenterHead already put ``rois`` into the batch (its own
post-processing: score >= 0.01, NMS 0.7 on the top 4096, at most 500 per frame, train and
test), and ``proposal_layer`` starts with ``if batch_dict.get('rois') is not None: return``.
A detector reproducing that configures this layer with those numbers.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import torch
from torch import Tensor, nn

from bench.geometry.nms import rotated_nms
from models.types import Detections


class RoIs(NamedTuple):
    """The RoIs of a batch, padded to R per frame, score-ordered within each frame.

    boxes:  (B, R, 7) LiDAR boxes; padding rows are zeros.
    scores: (B, R) first-stage confidence in [0, 1]; 0 on padding.
    labels: (B, R) int64 class index (0-based, the detector's ``class_names``); 0 on padding.
    valid:  (B, R) bool, True on real RoIs (a prefix of each row).
    """

    boxes: Tensor
    scores: Tensor
    labels: Tensor
    valid: Tensor

    def frames(self) -> list[Detections]:
        """The valid RoIs of each frame as :class:`Detections`, in RoI (score) order."""
        return [Detections(b[v], s[v], lab[v]) for b, s, lab, v in zip(self.boxes, self.scores, self.labels, self.valid)]

    @staticmethod
    def pad(frames: Sequence[Detections], size: int) -> "RoIs":
        """Stack per-frame detections (each at most ``size`` rows, already ordered) into RoIs."""
        if not frames:
            raise ValueError("RoIs.pad: no frames")
        device, dtype = frames[0].boxes.device, frames[0].boxes.dtype
        b = len(frames)
        boxes = torch.zeros((b, size, 7), device=device, dtype=dtype)
        scores = torch.zeros((b, size), device=device, dtype=frames[0].scores.dtype)
        labels = torch.zeros((b, size), device=device, dtype=torch.long)
        valid = torch.zeros((b, size), device=device, dtype=torch.bool)
        for i, d in enumerate(frames):
            n = d.boxes.shape[0]
            if n > size:
                raise ValueError(f"RoIs.pad: frame {i} has {n} RoIs, more than the padded size {size}")
            boxes[i, :n], scores[i, :n], labels[i, :n], valid[i, :n] = d.boxes[:, :7], d.scores, d.labels, True
        return RoIs(boxes, scores, labels, valid)


class ProposalLayer(nn.Module):
    """First-stage candidates -> :class:`RoIs` (class-agnostic NMS, top-N), train or test numbers
    chosen by the module's ``training`` flag.

    Args:
        pre_nms_top_n_train, post_nms_top_n_train, nms_iou_train: training (9000, 512, 0.8).
        pre_nms_top_n_test, post_nms_top_n_test, nms_iou_test: evaluation (1024, 100, 0.7).
        score_threshold: candidates scoring below are dropped first (None: keep all, as
            OpenPCDet's ``proposal_layer``, which passes no threshold to ``class_agnostic_nms``).
    """

    def __init__(self, pre_nms_top_n_train: int = 9000, post_nms_top_n_train: int = 512, nms_iou_train: float = 0.8,
                 pre_nms_top_n_test: int = 1024, post_nms_top_n_test: int = 100, nms_iou_test: float = 0.7,
                 score_threshold: float | None = None) -> None:
        super().__init__()
        for name, v in (("pre_nms_top_n_train", pre_nms_top_n_train), ("post_nms_top_n_train", post_nms_top_n_train),
                        ("pre_nms_top_n_test", pre_nms_top_n_test), ("post_nms_top_n_test", post_nms_top_n_test)):
            if int(v) < 1:
                raise ValueError(f"ProposalLayer: {name}={v} must be >= 1")
        for name, v in (("nms_iou_train", nms_iou_train), ("nms_iou_test", nms_iou_test)):
            if not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"ProposalLayer: {name}={v} must be in [0, 1]")
        self.train_numbers = (int(pre_nms_top_n_train), int(post_nms_top_n_train), float(nms_iou_train))
        self.test_numbers = (int(pre_nms_top_n_test), int(post_nms_top_n_test), float(nms_iou_test))
        self.score_threshold = None if score_threshold is None else float(score_threshold)

    @property
    def num_rois(self) -> int:
        """R, the padded RoI count of the current mode."""
        return (self.train_numbers if self.training else self.test_numbers)[1]

    def set_test_rois(self, num_rois: int) -> None:
        """Keep ``num_rois`` RoIs at test time from now on (at least as many candidates enter NMS):
        the AP of the second stage when only K RoIs are refined (``bench.eval checkpoint=... num_rois=K``)."""
        if int(num_rois) < 1:
            raise ValueError(f"ProposalLayer: num_rois={num_rois} must be >= 1")
        pre, _, iou = self.test_numbers
        self.test_numbers = (max(pre, int(num_rois)), int(num_rois), iou)

    def frame(self, cand: Detections, num_rois: int | None = None) -> Detections:
        """One frame's candidates (K, 7+) -> its kept RoIs (<= R, or <= ``num_rois``), by descending score."""
        pre, post, iou = self.train_numbers if self.training else self.test_numbers
        post = post if num_rois is None else num_rois
        boxes, scores, labels = cand.boxes[:, :7], cand.scores, cand.labels
        if self.score_threshold is not None:
            keep = scores >= self.score_threshold
            boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
        order = torch.argsort(scores, descending=True, stable=True)[:pre]
        boxes, scores, labels = boxes[order], scores[order], labels[order]
        kept = rotated_nms(boxes, scores, iou)[:post]            # class-agnostic: no labels
        return Detections(boxes[kept], scores[kept], labels[kept])

    @torch.no_grad()
    def forward(self, candidates: Sequence[Detections], num_rois: int | None = None) -> RoIs:
        """Per-frame candidates (a :meth:`DenseHead.decode` result) -> padded :class:`RoIs`.

        ``num_rois`` keeps (and pads to) that many RoIs instead of the mode's count: the study of
        the second stage's AP when only K RoIs are refined. No gradient flows back to the first
        stage through the RoIs (as in OpenPCDet)."""
        if num_rois is not None and int(num_rois) < 1:
            raise ValueError(f"ProposalLayer: num_rois={num_rois} must be >= 1")
        size = self.num_rois if num_rois is None else int(num_rois)
        return RoIs.pad([self.frame(c, size) for c in candidates], size)
