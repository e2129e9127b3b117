"""models.two_stage: the proposal layer, RoI target sampling, the canonical box code and the
RoI-grid head (targets on hand-made cases, a head that overfits a few RoIs)."""
from __future__ import annotations

import math

import pytest
import torch

from bench.geometry.boxes import box_corners
from bench.geometry.iou import bev_iou, iou3d
from models.heads.losses import corner_loss
from models.two_stage.proposals import ProposalLayer, RoIs
from models.two_stage.roi_head import RoIGridHead, RoIHeadOutput, to_roi_frame
from models.two_stage.roi_targets import RoITargets, RoITargetSampler
from models.types import Detections

pytestmark = pytest.mark.usefixtures("one_thread")

CAR = [4.0, 2.0, 1.5]


def _box(x: float, y: float, yaw: float = 0.0, z: float = -1.0, size=CAR) -> list[float]:
    return [x, y, z, *size, yaw]


def _shift(box: list[float], d: float) -> list[float]:
    """``box`` moved ``d`` metres along its heading: 3D IoU (l - d) / (l + d) for l = 4."""
    out = list(box)
    out[0] += d * math.cos(box[6])
    out[1] += d * math.sin(box[6])
    return out


# -- proposal layer ---------------------------------------------------------------------------

def test_proposal_layer_nms_is_class_agnostic_and_pads():
    boxes = torch.tensor([_box(0, 0), _box(0.2, 0), _box(10, 0), _box(20, 0), _box(20.1, 0.1)])
    scores = torch.tensor([0.9, 0.95, 0.5, 0.7, 0.6])
    labels = torch.tensor([0, 1, 2, 0, 0])          # the overlapping pair differs in class: still suppressed
    layer = ProposalLayer(post_nms_top_n_test=4, nms_iou_test=0.7, pre_nms_top_n_test=10).eval()
    rois = layer([Detections(boxes, scores, labels), Detections.empty()])
    assert rois.boxes.shape == (2, 4, 7) and rois.valid.tolist() == [[True, True, True, False], [False] * 4]
    assert rois.scores[0, :3].tolist() == pytest.approx([0.95, 0.7, 0.5])          # score order
    assert rois.labels[0, :3].tolist() == [1, 0, 2]
    assert (rois.boxes[0, 3] == 0).all() and (rois.boxes[1] == 0).all()          # zero padding
    frames = rois.frames()
    assert len(frames[0].boxes) == 3 and len(frames[1].boxes) == 0


def test_proposal_layer_train_and_test_numbers_and_top_n():
    gen = torch.Generator().manual_seed(0)
    boxes = torch.tensor([_box(6.0 * i, 0) for i in range(30)])                  # 30 disjoint boxes
    scores = torch.rand(30, generator=gen)
    layer = ProposalLayer(pre_nms_top_n_train=20, post_nms_top_n_train=12, pre_nms_top_n_test=8, post_nms_top_n_test=5)
    cand = [Detections(boxes, scores, torch.zeros(30, dtype=torch.long))]
    train = layer.train()(cand)
    assert train.boxes.shape[1] == 12 and train.valid.all()
    assert train.scores[0].tolist() == pytest.approx(scores.sort(descending=True).values[:12].tolist())
    test = layer.eval()(cand)
    assert test.boxes.shape[1] == 5 and test.valid.all()
    low = ProposalLayer(pre_nms_top_n_test=30, post_nms_top_n_test=30, score_threshold=0.5).eval()(cand)
    assert int(low.valid.sum()) == int((scores >= 0.5).sum())
    only3 = layer.eval()(cand, num_rois=3)                                          # refine only K = 3
    assert only3.boxes.shape[1] == 3 and torch.equal(only3.boxes[0], test.boxes[0, :3])
    with pytest.raises(ValueError, match="post_nms_top_n_test"):
        ProposalLayer(post_nms_top_n_test=0)
    with pytest.raises(ValueError, match="num_rois=0"):
        layer(cand, num_rois=0)


# -- target sampling --------------------------------------------------------------------------

def _scene():
    """Two cars (class 0); RoIs at known IoUs with car 0 and car 1, plus one of class 1 on car 1."""
    gt = torch.tensor([_box(10, 0), _box(20, 5, yaw=0.3)])
    rois = [_box(10, 0),                      # IoU 1.0          fg
            _shift(_box(10, 0), 1.0),         # 3 / 5 = 0.6      fg (>= 0.55), regression (> 0.55)
            _shift(_box(20, 5, 0.3), 2.0),    # 2 / 6 = 0.333    hard background
            _shift(_box(20, 5, 0.3), 3.2),    # 0.8 / 7.2 = 0.11 hard background
            _box(40, 0),                      # 0                easy background
            _box(20, 5, yaw=0.3)]             # IoU 1 but class 1: no match with sample_by_class
    labels = torch.tensor([0, 0, 0, 0, 0, 1])
    roi = RoIs.pad([Detections(torch.tensor(rois), torch.linspace(0.9, 0.4, 6), labels)], 8)
    return roi, [gt], [torch.tensor([0, 0])]


def test_match_gives_the_known_ious():
    rois, gt, gt_lab = _scene()
    sampler = RoITargetSampler()
    v = rois.valid[0]
    iou, assign = sampler.match(rois.boxes[0][v], rois.labels[0][v], gt[0], gt_lab[0])
    assert iou.tolist() == pytest.approx([1.0, 0.6, 1 / 3, 0.8 / 7.2, 0.0, 0.0], abs=1e-6)
    assert assign[:4].tolist() == [0, 0, 1, 1]
    iou_any, _ = RoITargetSampler(sample_by_class=False).match(rois.boxes[0][v], rois.labels[0][v], gt[0], gt_lab[0])
    assert iou_any[5] == pytest.approx(1.0)


def test_sampler_counts_thresholds_and_targets():
    rois, gt, gt_lab = _scene()
    sampler = RoITargetSampler(roi_per_image=10, fg_ratio=0.5, hard_bg_ratio=0.8)
    t = sampler(rois, gt, gt_lab, generator=torch.Generator().manual_seed(0))
    assert t.rois.boxes.shape == (1, 10, 7) and t.rois.valid.all()
    iou = t.iou[0]
    # Both foreground RoIs (fewer than 5 exist), then 8 background: min(int(8 * 0.8), 2 hard RoIs)
    # = 2 hard, 6 easy (OpenPCDet caps the hard share by the pool's size, though it draws with replacement).
    assert sorted(iou[:2].tolist()) == pytest.approx([0.6, 1.0], abs=1e-6)
    hard = (iou[2:] >= 0.1) & (iou[2:] < 0.55)
    assert int(hard.sum()) == 2 and int((iou[2:] < 0.1).sum()) == 6
    # Regression only above 0.55; soft classification target (IoU - 0.25) / 0.5 between 0.25 and 0.75.
    assert t.reg_valid[0].tolist() == (iou > 0.55).tolist()
    for i, c in zip(iou.tolist(), t.cls_target[0].tolist()):
        want = 1.0 if i > 0.75 else 0.0 if i < 0.25 else (i - 0.25) / 0.5
        assert c == pytest.approx(want, abs=1e-6)
    # Each RoI carries the ground truth it matched.
    fg = t.reg_valid[0]
    assert torch.allclose(t.gt_boxes[0][fg][:, :2], gt[0][0, :2].expand(int(fg.sum()), 2))
    assert iou3d(t.rois.boxes[0], t.gt_boxes[0]).diagonal()[t.iou[0] > 0].tolist() == pytest.approx(
        iou[iou > 0].tolist(), abs=1e-6)


def test_sampler_is_deterministic_with_a_generator_and_random_without_fixing_it():
    rois, gt, gt_lab = _scene()
    sampler = RoITargetSampler(roi_per_image=16)
    a = sampler(rois, gt, gt_lab, generator=torch.Generator().manual_seed(3))
    b = sampler(rois, gt, gt_lab, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a.rois.boxes, b.rois.boxes) and torch.equal(a.iou, b.iou)
    draws = {tuple(sampler(rois, gt, gt_lab, generator=torch.Generator().manual_seed(s)).iou[0].tolist())
             for s in range(6)}
    assert len(draws) > 1


def test_sampler_edge_cases():
    rois, gt, gt_lab = _scene()
    only_fg = RoIs(rois.boxes, rois.scores, rois.labels, rois.valid & (torch.arange(8) < 2))
    t = RoITargetSampler(roi_per_image=6)(only_fg, gt, gt_lab, generator=torch.Generator().manual_seed(0))
    assert (t.iou >= 0.55).all()                                 # all foreground, drawn with replacement
    no_gt = RoITargetSampler(roi_per_image=6)(rois, [torch.zeros((0, 7))], [torch.zeros(0, dtype=torch.long)])
    assert (no_gt.iou == 0).all() and not no_gt.reg_valid.any() and (no_gt.cls_target == 0).all()
    empty = RoIs.pad([Detections.empty()], 4)
    with pytest.raises(ValueError, match="no RoI to sample"):
        RoITargetSampler()(empty, gt, gt_lab)
    # Ground truth offered as RoIs: a frame with no proposals still trains on its objects.
    t = RoITargetSampler(roi_per_image=4, add_gt_to_rois=True)(empty, gt, gt_lab, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(t.iou, torch.ones(1, 4, dtype=t.iou.dtype)) and t.reg_valid.all()
    hard = RoITargetSampler(cls_score_type="cls").cls_targets(torch.tensor([0.1, 0.5, 0.8]))
    assert hard.tolist() == [0.0, -1.0, 1.0]
    with pytest.raises(ValueError, match="frames"):
        RoITargetSampler()(rois, gt * 2, gt_lab)


# -- canonical code ---------------------------------------------------------------------------

def test_to_roi_frame_hand_case_and_heading_fold():
    roi = torch.tensor([[10.0, 0, 0, 4, 2, 1.5, math.pi / 2]])
    gt = torch.tensor([[11.0, 0, 0.5, 4, 2, 1.5, math.pi / 2 + 0.1]])
    local = to_roi_frame(gt, roi)[0]
    assert local[:3].tolist() == pytest.approx([0.0, -1.0, 0.5], abs=1e-6)
    assert local[6].item() == pytest.approx(0.1, abs=1e-6)
    backwards = gt.clone()
    backwards[0, 6] = math.pi / 2 + math.pi - 0.2                 # points the other way: folded by pi
    assert to_roi_frame(backwards, roi)[0, 6].item() == pytest.approx(-0.2, abs=1e-6)


def test_encode_decode_round_trip_recovers_the_ground_truth():
    gen = torch.Generator().manual_seed(0)
    n = 50
    rois = torch.cat([torch.randn(n, 3, generator=gen) * 10, torch.rand(n, 3, generator=gen) * 3 + 0.5,
                      (torch.rand(n, 1, generator=gen) - 0.5) * 4 * math.pi], dim=1)
    gt = rois + torch.cat([torch.randn(n, 3, generator=gen), torch.zeros(n, 3),
                           (torch.rand(n, 1, generator=gen) - 0.5) * 2 * math.pi], dim=1)
    gt[:, 3:6] *= torch.rand(n, 3, generator=gen) + 0.5
    head = RoIGridHead(in_channels=2, class_names=["Car"], grid_size=1, shared_fc=(8,), cls_fc=(8,), reg_fc=(8,))
    t = RoITargets(RoIs(rois[None], torch.ones(1, n), torch.zeros(1, n, dtype=torch.long), torch.ones(1, n, dtype=torch.bool)),
                   gt[None], torch.zeros(1, n, dtype=torch.long), torch.ones(1, n), torch.ones(1, n, dtype=torch.bool),
                   torch.ones(1, n))
    back = head.decode_boxes(head.encode_targets(t)[0], rois)
    assert torch.allclose(back[:, :6], gt[:, :6], atol=1e-4)
    turn = torch.remainder(back[:, 6] - gt[:, 6], math.pi)       # the code folds the heading by pi
    assert torch.allclose(torch.minimum(turn, math.pi - turn), torch.zeros(n), atol=1e-4)
    assert corner_loss(back, gt).max() < 1e-4                     # the corner loss ignores the flip


def test_corner_loss_matches_a_corner_loop():
    gen = torch.Generator().manual_seed(1)
    a = torch.cat([torch.randn(6, 3, generator=gen), torch.rand(6, 3, generator=gen) + 1, torch.randn(6, 1, generator=gen)], 1)
    b = a + torch.randn(6, 7, generator=gen) * 0.3
    got = corner_loss(a, b)
    for i in range(6):
        flip = b[i].clone()
        flip[6] += math.pi
        ca = box_corners(a[i])
        total = 0.0
        for k in range(8):
            d = min(float((ca[k] - box_corners(b[i])[k]).norm()), float((ca[k] - box_corners(flip)[k]).norm()))
            total += 0.5 * d * d if d < 1.0 else d - 0.5
        assert got[i].item() == pytest.approx(total / 8, rel=1e-5)


# -- the RoI-grid head ------------------------------------------------------------------------

def test_head_layout_matches_openpcdet_keys_and_checks_shapes():
    head = RoIGridHead(in_channels=4, class_names=["Car"], grid_size=2)
    keys = set(head.state_dict())
    # make_fc_layers order: conv, bn, relu, dropout, conv, bn, relu, final conv.
    for k in ("shared_fc_layer.0.weight", "shared_fc_layer.1.running_mean", "shared_fc_layer.4.weight",
              "cls_layers.0.weight", "cls_layers.4.weight", "cls_layers.7.weight", "cls_layers.7.bias",
              "reg_layers.7.weight"):
        assert k in keys, k
    assert head.shared_fc_layer[0].in_channels == 4 * 8 and head.reg_layers[-1].out_channels == 7
    assert isinstance(head.shared_fc_layer[3], torch.nn.Dropout) and head.shared_fc_layer[3].p == 0.3
    out = head.eval()(torch.randn(6, 4, 8))
    assert out.cls.shape == (6,) and out.reg.shape == (6, 7)
    with pytest.raises(ValueError, match=r"\(B\*R, 4, 8\)"):
        head(torch.randn(6, 8, 4))


def test_decode_uses_valid_rois_and_their_labels():
    head = RoIGridHead(in_channels=2, class_names=["Car", "Ped"], grid_size=1, shared_fc=(8,), cls_fc=(8,), reg_fc=(8,))
    rois = RoIs.pad([Detections(torch.tensor([_box(5, 5), _box(9, 0)]), torch.tensor([0.9, 0.8]), torch.tensor([1, 0])),
                     Detections(torch.tensor([_box(1, 1)]), torch.tensor([0.5]), torch.tensor([1]))], 3)
    out = RoIHeadOutput(torch.zeros(6), torch.zeros(6, 7))
    dets = head.decode(out, rois)
    assert [len(d.boxes) for d in dets] == [2, 1]
    assert dets[0].labels.tolist() == [1, 0] and dets[0].scores.tolist() == [0.5, 0.5]
    assert torch.allclose(dets[0].boxes, rois.boxes[0, :2])      # zero codes leave the RoI as it is


def test_head_overfits_a_few_rois():
    torch.manual_seed(0)
    gt = [torch.tensor([_box(10, 0), _box(20, 5, yaw=0.3)])]
    gt_lab = [torch.tensor([0, 0])]
    gen = torch.Generator().manual_seed(0)
    jitter = torch.cat([torch.randn(12, 2, generator=gen) * 0.4, torch.zeros(12, 1), torch.randn(12, 3, generator=gen) * 0.2,
                        torch.randn(12, 1, generator=gen) * 0.2], 1)
    props = torch.cat([gt[0][torch.arange(12) % 2] + jitter, torch.tensor([_box(40, 0), _box(50, -5)])])
    rois = RoIs.pad([Detections(props, torch.linspace(0.9, 0.2, 14), torch.zeros(14, dtype=torch.long))], 14)
    head = RoIGridHead(in_channels=7, class_names=["Car"], grid_size=1, shared_fc=(64, 64), cls_fc=(64,), reg_fc=(64,),
                       dropout=0.0, target_sampler=RoITargetSampler(roi_per_image=16))
    targets = head.assign_targets(rois, gt, gt_lab, generator=torch.Generator().manual_seed(0))
    assert targets.reg_valid.any() and (~targets.reg_valid).any()
    feats = targets.rois.boxes.reshape(-1, 7, 1)                  # features: the RoI box itself
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    first = None
    for _ in range(120):
        losses = head.train().loss(head(feats), targets)
        first = first if first is not None else {k: float(v.detach()) for k, v in losses.items()}
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
    last = {k: float(v.detach()) for k, v in head.loss(head(feats), targets).items()}
    assert last["loss"] < 0.3 * first["loss"], (first, last)
    assert last["rcnn_reg"] < 0.2 * first["rcnn_reg"] and last["rcnn_corner"] < 0.2 * first["rcnn_corner"]
    # The refined foreground boxes overlap their ground truth better than the RoIs did.
    head.eval()
    dets = head.decode(head(feats), targets.rois)[0]
    fg = targets.reg_valid[0]
    before = bev_iou(targets.rois.boxes[0][fg], targets.gt_boxes[0][fg]).diagonal()
    after = bev_iou(dets.boxes[fg], targets.gt_boxes[0][fg]).diagonal()
    assert after.mean() > before.mean() + 0.1 and after.min() > 0.8
    # Scores follow the IoU-guided target.
    assert torch.allclose(dets.scores, targets.cls_target[0].to(dets.scores), atol=0.15)
