"""Anchor head: anchors, assignment, residual coder, direction bins, OpenPCDet layout, losses."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from bench.geometry.iou import bev_iou
from models.heads.anchor import AnchorHead, AnchorHeadOutput
from models.heads.anchor_targets import assign_targets, nearest_bev_iou
from models.heads.coders import ResidualCoder, apply_direction, direction_target
from models.types import BEVGrid

ROOT = Path(__file__).resolve().parents[1]
CLASSES = ["Car", "Pedestrian", "Cyclist"]
RANGE = [0.0, -10.24, -3.0, 20.48, 10.24, 1.0]
GRID = BEVGrid.from_range(RANGE, [0.16, 0.16, 4.0], 2)        # 64 x 64 cells of 0.32 m


def make_head(grid: BEVGrid = GRID, in_channels: int = 8, **overrides) -> AnchorHead:
    cfg = OmegaConf.load(ROOT / "configs/model/head/anchor.yaml")
    for k, v in overrides.items():
        cfg[k] = v
    return instantiate(cfg)(in_channels=in_channels, grid=grid, class_names=CLASSES)


def random_boxes(n: int, gen: torch.Generator, rng: list[float] = RANGE) -> tuple[torch.Tensor, torch.Tensor]:
    """n boxes of the three classes, KITTI-like sizes, anywhere inside ``rng`` (2 m margin)."""
    labels = torch.randint(0, 3, (n,), generator=gen)
    base = torch.tensor([[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]])[labels]
    size = base * (0.8 + 0.4 * torch.rand(n, 3, generator=gen))
    x = rng[0] + 2 + torch.rand(n, generator=gen) * (rng[3] - rng[0] - 4)
    y = rng[1] + 2 + torch.rand(n, generator=gen) * (rng[4] - rng[1] - 4)
    z = -1.0 + 0.2 * torch.randn(n, generator=gen)
    yaw = (torch.rand(n, generator=gen) * 2 - 1) * math.pi
    return torch.stack([x, y, z, *size.T, yaw], 1), labels


def test_config_builds_openpcdet_pointpillars_head():
    head = make_head()
    A = 6                                                    # 3 classes x 2 rotations
    assert head.num_anchors_per_location == A
    assert head.conv_cls.out_channels == A * 3 and head.conv_box.out_channels == A * 7
    assert head.conv_dir_cls.out_channels == A * 2
    assert [s.matched_threshold for s in head.specs] == [0.6, 0.5, 0.5]
    assert [s.unmatched_threshold for s in head.specs] == [0.45, 0.35, 0.35]
    assert set(head.state_dict()) == {f"{c}.{p}" for c in ("conv_cls", "conv_box", "conv_dir_cls")
                                      for p in ("weight", "bias")}
    assert torch.allclose(torch.sigmoid(head.conv_cls.bias), torch.full((18,), 0.01))


def test_missing_class_anchor_is_a_clear_error():
    cfg = OmegaConf.load(ROOT / "configs/model/head/anchor.yaml")
    with pytest.raises(ValueError, match="Van"):
        instantiate(cfg)(in_channels=8, grid=GRID, class_names=["Car", "Van"])


def test_anchor_positions_and_order_follow_openpcdet():
    head = make_head()
    H, W, A = GRID.height, GRID.width, 6
    anchors = head.anchors.view(H, W, A, 7)
    # align_center False: linspace over the range, W points along x, H along y.
    col, row = 17, 41
    x = RANGE[0] + col * (RANGE[3] - RANGE[0]) / (W - 1)
    y = RANGE[1] + row * (RANGE[4] - RANGE[1]) / (H - 1)
    a = anchors[row, col]
    assert torch.allclose(a[:, 0], torch.full((A,), x), atol=1e-5)
    assert torch.allclose(a[:, 1], torch.full((A,), y), atol=1e-5)
    # class-major then rotation [0, 1.57]; z = bottom height + h / 2.
    sizes = torch.tensor([[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]]).repeat_interleave(2, 0)
    bottoms = torch.tensor([-1.78, -0.6, -0.6]).repeat_interleave(2)
    assert torch.allclose(a[:, 3:6], sizes)
    assert torch.allclose(a[:, 2], bottoms + sizes[:, 2] / 2)
    assert torch.allclose(a[:, 6], torch.tensor([0, 1.57] * 3))
    assert anchors[0, 0, 0, 0] == RANGE[0] and abs(anchors[-1, -1, 0, 0] - RANGE[3]) < 1e-4


def test_openpcdet_layout_and_channel_order():
    head = make_head()
    feats = torch.randn(2, 8, GRID.height, GRID.width)
    out = head(feats)
    cls, box, dirs = head.openpcdet_layout(out)
    assert cls.shape == (2, GRID.height, GRID.width, 18)
    assert box.shape == (2, GRID.height, GRID.width, 42) and dirs.shape == (2, GRID.height, GRID.width, 12)
    # Channel a*C + c of conv_cls is class c of anchor a: make one channel win and decode it.
    a, c, row, col = 3, 1, 20, 30                           # anchor 3 = Pedestrian at 1.57
    logits = torch.full_like(out.cls, -10.0)
    logits[0, a * 3 + c, row, col] = 5.0
    det = head.decode(AnchorHeadOutput(logits, torch.zeros_like(out.box), torch.zeros_like(out.dir)), top_k=1)[0]
    assert det.labels.tolist() == [c]
    anchor = head.anchors[(row * GRID.width + col) * 6 + a]
    assert torch.allclose(det.boxes[0, :6], anchor[:6], atol=1e-5)


def test_residual_coder_round_trip():
    gen = torch.Generator().manual_seed(0)
    boxes, _ = random_boxes(500, gen)
    anchors, _ = random_boxes(500, gen)
    for sincos in (False, True):
        coder = ResidualCoder(encode_angle_by_sincos=sincos)
        dec = coder.decode(coder.encode(boxes, anchors), anchors)
        err = dec - boxes
        err[:, 6] = torch.remainder(err[:, 6] + math.pi, 2 * math.pi) - math.pi
        assert err.abs().max() < 1e-4, sincos


def test_assigned_targets_decode_to_their_ground_truth():
    head = make_head()
    gen = torch.Generator().manual_seed(1)
    boxes, labels = random_boxes(12, gen)
    t = assign_targets(head.anchors, head.anchor_class, head.matched, head.unmatched, boxes, labels, head.coder)
    fg = t.labels > 0
    assert fg.any()
    # every ground truth gets at least one anchor (forced match) of its own class
    assert set(t.gt_index[fg].tolist()) == set(range(len(boxes)))
    assert torch.equal(t.labels[fg] - 1, labels[t.gt_index[fg]])
    assert torch.equal(head.anchor_class[fg], labels[t.gt_index[fg]])
    dec = head.coder.decode(t.reg_targets[fg], head.anchors[fg])
    assert (dec - boxes[t.gt_index[fg]]).abs().max() < 1e-4
    # background and ignored anchors by the class's thresholds
    iou = nearest_bev_iou(head.anchors, boxes)
    iou = torch.where(head.anchor_class[:, None] == labels[None], iou, torch.full_like(iou, -1.0))
    best = iou.max(1).values
    assert torch.all(t.labels[best >= head.matched] > 0)
    ignored = (best >= head.unmatched) & (best < head.matched) & ~fg
    assert torch.all(t.labels[ignored] == -1) and ignored.any()
    assert torch.all(t.labels[(best < head.unmatched) & ~fg] == 0)


def test_no_ground_truth_means_all_background():
    head = make_head()
    t = assign_targets(head.anchors, head.anchor_class, head.matched, head.unmatched,
                       torch.zeros(0, 7), torch.zeros(0, dtype=torch.long), head.coder)
    assert torch.all(t.labels == 0) and torch.all(t.reg_targets == 0)


def test_nearest_iou_equals_exact_iou_for_axis_aligned_boxes():
    gen = torch.Generator().manual_seed(2)
    a, _ = random_boxes(40, gen)
    b, _ = random_boxes(30, gen)
    a[:, 6] = torch.randint(0, 4, (40,), generator=gen) * (math.pi / 2)
    b[:, 6] = torch.randint(0, 4, (30,), generator=gen) * (math.pi / 2)
    b[:8, :2] = a[:8, :2] + 0.3                              # some real overlaps
    assert torch.allclose(nearest_bev_iou(a, b), bev_iou(a, b), atol=1e-5)


def test_rotated_assignment_mode():
    head = make_head(iou="rotated")
    gen = torch.Generator().manual_seed(3)
    boxes, labels = random_boxes(6, gen)
    t = assign_targets(head.anchors, head.anchor_class, head.matched, head.unmatched, boxes, labels,
                       head.coder, head.iou_fn)
    fg = t.labels > 0
    assert set(t.gt_index[fg].tolist()) == set(range(6))
    exact = bev_iou(head.anchors[fg], boxes)[torch.arange(int(fg.sum())), t.gt_index[fg]]
    assert torch.all(exact > 0)


@pytest.mark.parametrize("num_bins", [2, 4])
def test_direction_bins_resolve_the_flip(num_bins):
    yaw = torch.linspace(-math.pi + 1e-3, math.pi - 1e-3, 721, dtype=torch.float64)
    labels = direction_target(yaw, 0.78539, num_bins)
    assert labels.min() >= 0 and labels.max() == num_bins - 1
    # a regressor that is off by a multiple of the bin period is put right by the bin
    period = 2 * math.pi / num_bins
    shifted = yaw + period * torch.randint(-3, 4, yaw.shape, dtype=torch.float64)
    fixed = apply_direction(shifted, labels, 0.78539, 0.0, num_bins)
    diff = torch.remainder(fixed - yaw + math.pi, 2 * math.pi) - math.pi
    assert diff.abs().max() < 1e-9


def test_loss_keys_and_gradients():
    head = make_head()
    gen = torch.Generator().manual_seed(4)
    boxes, labels = random_boxes(5, gen)
    feats = torch.randn(2, 8, GRID.height, GRID.width, requires_grad=True)
    losses = head.loss(head(feats), [boxes, boxes[:0]], [labels, labels[:0]])
    assert {"loss", "loss_cls", "loss_loc", "loss_dir"} <= set(losses)
    total = losses["loss_cls"] + losses["loss_loc"] + losses["loss_dir"]
    assert torch.isclose(losses["loss"], total)
    losses["loss"].backward()
    assert feats.grad.abs().sum() > 0 and head.conv_dir_cls.weight.grad.abs().sum() > 0


def test_box_and_direction_losses_on_positives_equal_the_dense_losses():
    """The head computes its box and direction losses on the positive anchors only: same values and
    the same gradients as OpenPCDet's sum over every anchor with weight 0 off the positives (a
    frame without boxes included)."""
    head = make_head().double()
    gen = torch.Generator().manual_seed(7)
    boxes, labels = random_boxes(6, gen)
    boxes, frames, labs = boxes.double(), [boxes.double(), boxes[:0].double()], [labels, labels[:0]]
    feats = torch.randn(2, 8, GRID.height, GRID.width, dtype=torch.float64, generator=gen)
    out = head(feats)
    got = head.loss(out, frames, labs)
    assert got["num_pos"] > 0
    head.dense_box_loss = True      # every anchor, weight 0 off the positives (OpenPCDet's form)
    ref = head.loss(out, frames, labs)
    for k in ("loss_cls", "loss_loc", "loss_dir"):
        torch.testing.assert_close(got[k], ref[k], rtol=1e-12, atol=0)
    params = [head.conv_box.weight, head.conv_box.bias, head.conv_dir_cls.weight, head.conv_dir_cls.bias]
    g_got = torch.autograd.grad(got["loss"], params, retain_graph=True)
    g_ref = torch.autograd.grad(ref["loss"], params)
    for a, b in zip(g_got, g_ref):
        assert b.abs().max() > 0
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-14)


def test_perfect_regression_has_zero_loc_loss():
    head = make_head()
    gen = torch.Generator().manual_seed(5)
    boxes, labels = random_boxes(4, gen)
    lab, reg = head.assign_targets([boxes], [labels])
    H, W, A = GRID.height, GRID.width, 6
    box_map = reg.view(1, H, W, A * 7).permute(0, 3, 1, 2)
    cls_map = torch.zeros(1, A * 3, H, W)
    dir_map = torch.zeros(1, A * 2, H, W)
    losses = head.loss(AnchorHeadOutput(cls_map, box_map, dir_map), [boxes], [labels])
    assert losses["loss_loc"] < 1e-8


def test_head_alone_learns_boxes_from_a_bev_raster():
    """A tiny conv + the head fit box footprints painted on a BEV map (no encoder involved)."""
    from bench.geometry.boxes import points_in_boxes

    torch.manual_seed(0)
    rng = [0.0, -6.4, -3.0, 12.8, 6.4, 1.0]
    grid = BEVGrid.from_range(rng, [0.16, 0.16, 4.0], 2)        # 40 x 40 cells
    gen = torch.Generator().manual_seed(6)
    frames = [random_boxes(3, gen, rng) for _ in range(2)]
    for b, _ in frames:
        b[:, 6] = b[:, 6] * 0.5                               # keep yaw away from the +-pi seam

    def raster(boxes: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """(3, H, W): 1 where a cell centre lies in a box footprint, one channel per class."""
        xx, yy = grid.cell_centres()
        pts = torch.stack([xx.flatten(), yy.flatten(), torch.full_like(xx.flatten(), -1.0)], 1)
        flat = boxes.clone()
        flat[:, 2], flat[:, 5] = -1.0, 100.0
        inside = points_in_boxes(pts, flat).float()                 # (HW, M)
        return (inside @ torch.nn.functional.one_hot(labels, 3).float()).T.reshape(3, grid.height, grid.width)

    x = torch.stack([raster(b, l) for b, l in frames])
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 16, 5, padding=2), torch.nn.ReLU(),
                              torch.nn.Conv2d(16, 16, 5, padding=4, dilation=2), torch.nn.ReLU())
    head = make_head(grid, in_channels=16)
    opt = torch.optim.AdamW(list(net.parameters()) + list(head.parameters()), lr=5e-3)
    gt_boxes, gt_labels = [b for b, _ in frames], [l for _, l in frames]
    first = head.loss(head(net(x)), gt_boxes, gt_labels)["loss"].item()
    for _ in range(150):
        loss = head.loss(head(net(x)), gt_boxes, gt_labels)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.2 * first
    dets = head.decode(head(net(x)), top_k=50)
    for (boxes, labels), det in zip(frames, dets):
        iou = bev_iou(boxes, det.boxes)                         # best same-class detection of each GT
        same = labels[:, None] == det.labels[None, :]
        best = torch.where(same, iou, torch.zeros_like(iou)).max(1).values
        assert torch.all(best > 0.7), best


def test_channels_last_input_gives_the_convolutions_maps_losses_and_gradients():
    """On channels-last features the head computes its three 1x1 convolutions as one GEMM over
    the channels: the same maps, loss and gradients (float64) as the convolutions on NCHW."""
    head = make_head().double()
    gen = torch.Generator().manual_seed(11)
    boxes, labels = random_boxes(5, gen)
    frames, labs = [boxes.double(), boxes[:0].double()], [labels, labels[:0]]
    feats = torch.randn(2, 8, GRID.height, GRID.width, dtype=torch.float64, generator=gen)
    nhwc = feats.contiguous(memory_format=torch.channels_last)
    ref, got = head(feats), head(nhwc)
    assert not got.cls.is_contiguous() and got.cls.shape == ref.cls.shape   # the GEMM path ran
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    params = [p for p in head.parameters() if p.requires_grad]
    g_ref = torch.autograd.grad(head.loss(ref, frames, labs)["loss"], params)
    g_got = torch.autograd.grad(head.loss(got, frames, labs)["loss"], params)
    for a, b in zip(g_got, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
