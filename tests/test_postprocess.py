"""Rotated BEV NMS equals greedy NMS exactly; the post-processor's threshold, top-K, per-class
NMS and detection cap."""
from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.geometry.iou import bev_iou
from bench.geometry.nms import rotated_nms, suppress
from models.postprocess import PostProcessor
from models.types import Detections


def _greedy(boxes, scores, thr, labels=None):
    """Textbook greedy NMS, one box at a time (the reference)."""
    order = torch.argsort(scores, descending=True, stable=True).tolist()
    iou = bev_iou(boxes, boxes)
    kept = []
    for i in order:
        if all(iou[i, j] <= thr or (labels is not None and labels[i] != labels[j]) for j in kept):
            kept.append(i)
    return kept


def _cluttered(n, seed):
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g) * 8.0                      # dense: many overlaps
    z = torch.zeros(n, 1)
    size = torch.rand(n, 3, generator=g) * torch.tensor([3.0, 1.2, 1.0]) + torch.tensor([0.8, 0.5, 1.0])
    yaw = (torch.rand(n, 1, generator=g) - 0.5) * 6.3
    return torch.cat([xy, z, size, yaw], 1), torch.rand(n, generator=g), torch.randint(0, 3, (n,), generator=g)


@settings(max_examples=20, deadline=None)
@given(n=st.integers(1, 60), seed=st.integers(0, 10_000), thr=st.sampled_from([0.0, 0.01, 0.1, 0.3, 0.7]),
       per_class=st.booleans())
def test_rotated_nms_equals_greedy(n, seed, thr, per_class):
    boxes, scores, labels = _cluttered(n, seed)
    lab = labels if per_class else None
    assert rotated_nms(boxes, scores, thr, lab).tolist() == _greedy(boxes, scores, thr, lab)


def test_suppression_chain_needs_several_rounds():
    # Box i overlaps only box i + 1: greedy keeps 0, 2, 4, ... (a kept box frees the next-but-one).
    boxes = torch.tensor([[i * 1.5, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0] for i in range(9)])
    scores = torch.linspace(1.0, 0.1, 9)
    keep = rotated_nms(boxes, scores, 0.1)
    assert keep.tolist() == [0, 2, 4, 6, 8] == _greedy(boxes, scores, 0.1)
    overlap = torch.zeros(4, 4, dtype=torch.bool)
    overlap[0, 1] = overlap[1, 2] = overlap[2, 3] = True
    assert suppress(overlap).tolist() == [True, False, True, False]


def test_nms_empty_and_identical_boxes():
    assert rotated_nms(torch.zeros(0, 7), torch.zeros(0), 0.5).numel() == 0
    same = torch.tensor([[1.0, 1.0, 0.0, 4.0, 2.0, 1.5, 0.3]]).repeat(5, 1)
    assert rotated_nms(same, torch.tensor([0.1, 0.9, 0.5, 0.9, 0.2]), 0.5).tolist() == [1]   # ties: first


def _dets(n=50, seed=0):
    boxes, scores, labels = _cluttered(n, seed)
    return Detections(boxes, scores, labels)


def test_postprocessor_threshold_topk_cap_and_candidates():
    cand = _dets(80)
    pp = PostProcessor(score_threshold=0.3, pre_nms_top_k=40, nms_iou=0.1, max_detections=5, per_class=True)
    out = pp([cand, Detections.empty()])
    top = out[0].candidates
    assert len(top.scores) == 40 and torch.all(top.scores[:-1] >= top.scores[1:])
    assert torch.equal(top.scores, torch.sort(cand.scores, descending=True).values[:40])
    det = out[0].detections
    assert 0 < len(det.scores) <= 5 and (det.scores >= 0.3).all()
    # Exactly greedy per-class NMS over the thresholded top-K, then the cap.
    sel = top.scores >= 0.3
    ref = _greedy(top.boxes[sel], top.scores[sel], 0.1, top.labels[sel])[:5]
    assert torch.equal(det.boxes, top.boxes[sel][ref])
    assert len(out[1].detections.boxes) == 0 and len(out[1].candidates.boxes) == 0


def test_postprocessor_class_agnostic_suppresses_across_classes():
    boxes = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0], [0.2, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    cand = Detections(boxes, torch.tensor([0.9, 0.8]), torch.tensor([0, 1]))
    assert len(PostProcessor(0.1, 10, 0.5, 10, per_class=True)([cand])[0].detections.scores) == 2
    assert len(PostProcessor(0.1, 10, 0.5, 10, per_class=False)([cand])[0].detections.scores) == 1


def test_postprocessor_rejects_bad_settings():
    with pytest.raises(ValueError, match="pre_nms_top_k=0"):
        PostProcessor(pre_nms_top_k=0)
    with pytest.raises(ValueError, match="nms_iou=1.5"):
        PostProcessor(nms_iou=1.5)


@pytest.mark.parametrize("per_class", [False, True])
def test_blocked_nms_is_greedy_across_block_boundaries(per_class):
    # 300 crowded boxes in blocks of 7: most suppressions cross a block boundary.
    boxes, scores, labels = _cluttered(300, 3)
    lab = labels if per_class else None
    ref = _greedy(boxes, scores, 0.1, lab)
    assert rotated_nms(boxes, scores, 0.1, lab, block=7).tolist() == ref
    assert rotated_nms(boxes, scores, 0.1, lab, block=1000).tolist() == ref
