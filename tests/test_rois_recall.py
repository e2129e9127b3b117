"""Recall against the number of RoIs for two-stage detectors: bench.eval.recall.proposal_recall on
a constructed case, the loop's hook (predict_with_proposals -> FramePredictions.proposals ->
the ``rois`` stage of recall.csv / metrics.json) and the leaderboard's ``recall_rois`` table."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from fixtures.fixture_runs import completed
from torch import nn

from bench.eval.recall import proposal_recall, roi_recall
from bench.loop import engine
from bench.loop import leaderboard as lb
from bench.loop.evaluate import recall_block, recall_tables
from models.two_stage.proposals import ProposalLayer, RoIs
from models.types import Detections, FramePredictions

pytestmark = pytest.mark.usefixtures("one_thread")

GT = torch.tensor([[10.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0],
                   [20.0, 5.0, -1.0, 4.0, 2.0, 1.5, 0.3],
                   [30.0, -5.0, -1.0, 4.0, 2.0, 1.5, -0.4]])


def _along(box: torch.Tensor, d: float) -> torch.Tensor:
    """``box`` moved ``d`` m along its heading: BEV and 3D IoU (4 - d) / (4 + d) with it."""
    out = box.clone()
    out[0] += d * math.cos(float(box[6]))
    out[1] += d * math.sin(float(box[6]))
    return out


def _candidates() -> Detections:
    """Twelve first-stage candidates, by score: junk, GT 0 exactly (IoU 1), a near-copy of GT 0
    (IoU 0.9 with it: suppressed by class-agnostic NMS at 0.7, never a RoI), GT 1 shifted 1 m
    (IoU 0.6), junk, GT 2 exactly but of class 1, six more junk. The 11 RoIs are, by rank:
    0 junk, 1 GT 0, 2 GT 1 at 0.6, 3 junk, 4 GT 2 (class 1), 5..10 junk.
    """
    junk = [torch.tensor([60.0 + 6 * i, 30.0, -1.0, 4.0, 2.0, 1.5, 0.0]) for i in range(8)]
    near = _along(GT[0], 4 * (1 - 0.9) / (1 + 0.9))              # (4 - d) / (4 + d) = 0.9
    boxes = torch.stack([junk[0], GT[0], near, _along(GT[1], 1.0), junk[1], GT[2], *junk[2:]])
    scores = torch.linspace(0.95, 0.3, len(boxes))
    labels = torch.zeros(len(boxes), dtype=torch.long)
    labels[5] = 1
    return Detections(boxes, scores, labels)


def _rois() -> RoIs:
    return ProposalLayer(pre_nms_top_n_test=100, post_nms_top_n_test=12, nms_iou_test=0.7).eval()([_candidates()])


def _recall(df, k, iou, metric):
    row = df[(df.k == k) & (df.iou == iou) & (df.metric == metric)]
    assert len(row) == 1
    return float(row.recall.iloc[0])


def test_recall_among_the_first_k_rois_on_a_known_case():
    rois = _rois()
    frame = rois.frames()[0]
    assert len(frame.boxes) == 11 and int(rois.valid.sum()) == 11   # 12 candidates, the near-copy suppressed
    df = proposal_recall([GT], rois.frames(), ks=(1, 2, 3, 4, 10, 20), ious=(0.5, 0.7))
    assert set(df.stage) == {"rois"}
    for metric in ("bev", "3d"):
        assert _recall(df, 1, 0.5, metric) == 0.0                          # junk only
        assert _recall(df, 2, 0.7, metric) == pytest.approx(1 / 3)         # GT 0
        assert _recall(df, 3, 0.5, metric) == pytest.approx(2 / 3)         # + GT 1 at IoU 0.6
        assert _recall(df, 3, 0.7, metric) == pytest.approx(1 / 3)
        assert _recall(df, 4, 0.5, metric) == pytest.approx(2 / 3)         # junk
        assert _recall(df, 10, 0.7, metric) == pytest.approx(2 / 3)        # + GT 2 (class-agnostic recall)
        assert _recall(df, 20, 0.5, metric) == pytest.approx(1.0)
    kept = df[(df.metric == "3d") & (df.iou == 0.5)].set_index("k").mean_kept
    assert kept[3] == 3 and kept[20] == 11                      # only 11 RoIs exist: K = 20 uses 11
    # Class-aware: the class-1 RoI on GT 2 no longer counts.
    aware = proposal_recall([GT], rois.frames(), ks=(20,), ious=(0.5,), gt_labels=[torch.zeros(3, dtype=torch.long)])
    assert _recall(aware, 20, 0.5, "3d") == pytest.approx(2 / 3)


def test_first_k_means_rank_order_not_a_resort():
    """RoIs are taken as ranked; roi_recall (candidates) sorts by score instead."""
    boxes = torch.stack([GT[0] + torch.tensor([50.0, 0, 0, 0, 0, 0, 0]), GT[0]])
    ranked = Detections(boxes, torch.tensor([0.2, 0.9]), torch.zeros(2, dtype=torch.long))   # rank 0 scores lower
    assert _recall(proposal_recall([GT[:1]], [ranked], ks=(1,), ious=(0.5,)), 1, 0.5, "3d") == 0.0
    assert _recall(roi_recall([GT[:1]], [ranked], ks=(1,), ious=(0.5,)), 1, 0.5, "3d") == 1.0


class _TwoStage(nn.Module):
    """A stand-in two-stage detector: its RoIs are the proposal layer's, its detections the top 2."""

    def predict(self, points):
        raise AssertionError("the loop must call predict_with_proposals on a two-stage detector")

    def predict_with_proposals(self, points):
        rois = _rois()
        frames = rois.frames() * len(points)
        preds = [FramePredictions(Detections(f.boxes[:2], f.scores[:2], f.labels[:2]), f) for f in frames]
        return preds, RoIs.pad(frames, rois.boxes.shape[1])


class _OneStage(nn.Module):
    def predict(self, points):
        c = _candidates()
        return [FramePredictions(c, c) for _ in points]


def test_the_loop_hook_adds_the_rois_stage():
    points = [torch.zeros((5, 4)), torch.zeros((5, 4))]
    preds = engine.predict_frames(_TwoStage(), points)
    assert len(preds) == 2 and all(p.proposals is not None and len(p.proposals.boxes) == 11 for p in preds)
    frames = [(f"{i:06d}", p, GT) for i, p in enumerate(preds)]
    df = recall_tables(frames, ks=(2, 20), ious=(0.5, 0.7))
    assert set(df.stage) == {"pre_nms", "post_nms", "rois"}
    rois = df[df.stage == "rois"]
    assert _recall(rois, 20, 0.5, "3d") == 1.0 and _recall(rois, 2, 0.7, "3d") == pytest.approx(1 / 3)
    block = recall_block(df, (2, 20), (0.5, 0.7))
    assert block["rois"]["3d"]["0.5"] == pytest.approx([1 / 3, 1.0])
    single = [(f"{i:06d}", p, GT) for i, p in enumerate(engine.predict_frames(_OneStage(), points))]
    assert all(p.proposals is None for _, p, _ in single)
    assert "rois" not in set(recall_tables(single, ks=(2,), ious=(0.5,)).stage)


def test_leaderboard_shows_the_rois_table_for_two_stage_runs_only(tmp_path: Path):
    runs = tmp_path / "results" / "runs"
    two = completed("pv_rcnn_pp_cpu", 0, 60.0, 3.0)
    two["recall"]["rois"] = {"3d": {"0.5": [0.7, 0.95], "0.7": [0.5, 0.9]}, "bev": {"0.5": [0.8, 0.97], "0.7": [0.6, 0.92]}}
    for rec in (two, completed("pointpillars_cpu", 0, 65.0, 20.0)):
        (runs / rec["run_name"]).mkdir(parents=True)
        (runs / rec["run_name"] / "metrics.json").write_text(json.dumps(rec))
    board = lb.build(tmp_path / "results")
    table = board.tables["recall_rois"][1]
    assert list(table["configuration"]) == ["pv_rcnn_pp_cpu@synth_hdl64"]
    assert list(table["K=10"]) == ["50.0"] and list(table["K=100"]) == ["90.0"]     # 3D IoU 0.7 by default
    only_one = tmp_path / "one" / "runs"
    rec = completed("pointpillars_cpu", 0, 65.0, 20.0)
    (only_one / rec["run_name"]).mkdir(parents=True)
    (only_one / rec["run_name"] / "metrics.json").write_text(json.dumps(rec))
    assert "recall_rois" not in lb.build(tmp_path / "one").tables


def test_leaderboard_shows_ap_when_only_k_rois_are_refined(tmp_path: Path):
    """``bench.eval num_rois=K`` writes <run>/eval_fp32_rois<K>/eval.json; the leaderboard's
    ``ap_vs_rois`` table reads them (Car 3D R40 moderate by default) beside the run's own AP, and
    names an unreadable one."""
    from fixtures.fixture_runs import ap_block

    runs = tmp_path / "results" / "runs"
    two, one = completed("pv_rcnn_pp_cpu", 0, 60.0, 3.0), completed("pointpillars_cpu", 0, 65.0, 20.0)
    for rec in (two, one):
        (runs / rec["run_name"]).mkdir(parents=True)
        (runs / rec["run_name"] / "metrics.json").write_text(json.dumps(rec))
    for k, base in ((10, 40.0), (50, 58.0)):      # Car 3D R40 moderate = base - 5
        d = runs / two["run_name"] / f"eval_fp32_rois{k}"
        d.mkdir()
        (d / "eval.json").write_text(json.dumps({"num_rois": k, "ap": ap_block(base)}))
    table = lb.build(tmp_path / "results").tables["ap_vs_rois"][1]
    assert list(table["configuration"]) == ["pv_rcnn_pp_cpu@synth_hdl64"]
    assert table["K=10"][0].startswith("35.00") and table["K=50"][0].startswith("53.00")
    assert table["run's own"][0].startswith("55.00")
    (runs / two["run_name"] / "eval_fp32_rois10" / "eval.json").write_text("{")
    with pytest.raises(ValueError, match="eval_fp32_rois10/eval.json"):
        lb.build(tmp_path / "results")
