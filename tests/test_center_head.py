"""Center head: CenterPoint code, Gaussian heatmaps, losses and peak decoding."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from bench.geometry.iou import bev_iou
from models.heads.center import CenterHead, CenterHeadOutput, draw_heatmaps, gaussian_radius
from models.heads.coders import CenterCoder
from models.heads.losses import centernet_focal_loss
from models.types import BEVGrid

ROOT = Path(__file__).resolve().parents[1]
CLASSES = ["Car", "Pedestrian", "Cyclist"]
RANGE = [0.0, -10.24, -3.0, 20.48, 10.24, 1.0]
GRID = BEVGrid.from_range(RANGE, [0.16, 0.16, 4.0], 2)        # 64 x 64 cells of 0.32 m


def make_head(grid: BEVGrid = GRID, in_channels: int = 8, **overrides) -> CenterHead:
    cfg = OmegaConf.load(ROOT / "configs/model/head/center.yaml")
    for k, v in overrides.items():
        cfg[k] = v
    return instantiate(cfg)(in_channels=in_channels, grid=grid, class_names=CLASSES)


def random_boxes(n: int, gen: torch.Generator, rng: list[float] = RANGE, spread: float = 1.0):
    labels = torch.randint(0, 3, (n,), generator=gen)
    base = torch.tensor([[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]])[labels]
    size = base * (0.8 + 0.4 * torch.rand(n, 3, generator=gen))
    x = rng[0] + 2 + torch.rand(n, generator=gen) * (rng[3] - rng[0] - 4)
    y = rng[1] + 2 + torch.rand(n, generator=gen) * (rng[4] - rng[1] - 4)
    z = -1.0 + 0.2 * torch.randn(n, generator=gen)
    yaw = (torch.rand(n, generator=gen) * 2 - 1) * math.pi * spread
    return torch.stack([x, y, z, *size.T, yaw], 1), labels


def test_config_builds_centerpoint_head():
    head = make_head()
    out = head(torch.randn(2, 8, GRID.height, GRID.width))
    assert out.heatmap.shape == (2, 3, GRID.height, GRID.width)
    assert [t.shape[1] for t in out[1:]] == [2, 1, 3, 2]
    assert head.gaussian_overlap == 0.1 and head.min_radius == 2
    assert torch.allclose(head.hm[-1].bias, torch.full((3,), -2.19))


def test_bad_peak_kernel_is_rejected():
    with pytest.raises(ValueError, match="peak_kernel"):
        make_head(peak_kernel=2)


def test_center_code_round_trip():
    gen = torch.Generator().manual_seed(0)
    boxes, _ = random_boxes(300, gen)
    coder = CenterCoder(GRID)
    enc = coder.encode(boxes)
    assert enc.inside.all()
    assert torch.all((enc.code[:, :2] >= 0) & (enc.code[:, :2] < 1))
    dec = coder.decode(enc.row, enc.col, enc.code)
    err = dec - boxes
    err[:, 6] = torch.remainder(err[:, 6] + math.pi, 2 * math.pi) - math.pi
    assert err.abs().max() < 1e-4


def test_gaussian_radius_matches_hand_computed_centerpoint_values():
    # A KITTI car on 0.32 m cells: 12.19 x 5 cells -> CenterPoint's formula gives r = 3.27.
    l, w = torch.tensor([3.9 / 0.32]), torch.tensor([1.6 / 0.32])
    b3, c3 = -2 * 0.1 * (l + w), (0.1 - 1) * w * l
    r3 = (b3 + torch.sqrt(b3 ** 2 - 4 * 0.4 * c3)) / 2
    assert torch.allclose(gaussian_radius(l, w, 0.1), r3)
    assert int(gaussian_radius(l, w, 0.1)) == 3
    # A pedestrian (2.5 x 1.9 cells) falls under the minimum radius of 2.
    assert gaussian_radius(torch.tensor([2.5]), torch.tensor([1.9]), 0.1) < 2


def test_heatmap_peaks_gaussian_shape_and_overlap_max():
    row, col = torch.tensor([10, 12, 40]), torch.tensor([10, 11, 3])
    labels, radius = torch.tensor([0, 0, 2]), torch.tensor([3, 2, 2])
    heat = draw_heatmaps(3, 64, 64, row, col, labels, radius)
    assert heat[0, 10, 10] == 1 and heat[0, 12, 11] == 1 and heat[2, 40, 3] == 1
    assert int((heat == 1).sum()) == 3 and heat[1].sum() == 0
    sigma = (2 * 2 + 1) / 6
    assert torch.isclose(heat[2, 41, 4], torch.tensor(math.exp(-2 / (2 * sigma ** 2))))
    assert heat[2, 43, 3] == 0                                  # outside the radius window
    # overlapping Gaussians of the same class keep the maximum, not the sum
    sigma3 = 7 / 6
    g1 = math.exp(-(1 + 0) / (2 * sigma3 ** 2))                 # cell (11, 10) from (10, 10), r = 3
    g2 = math.exp(-(1 + 1) / (2 * sigma ** 2))                  # from (12, 11), r = 2
    assert torch.isclose(heat[0, 11, 10], torch.tensor(max(g1, g2)))


def _perfect_output(head: CenterHead, frames) -> CenterHeadOutput:
    """Raw maps that say exactly what the targets say (heatmap logits of the target heatmap)."""
    B, H, W = len(frames), head.grid.height, head.grid.width
    heat = torch.zeros(B, 3, H, W)
    codes = torch.zeros(B, 8, H, W)
    for b, (boxes, labels) in enumerate(frames):
        h, r, c, code = head.assign_frame(boxes, labels)
        heat[b] = h
        codes[b, :, r, c] = code.T
    logits = torch.logit(heat.clamp(1e-6, 1 - 1e-6))
    return CenterHeadOutput(logits, codes[:, 0:2], codes[:, 2:3], codes[:, 3:6], codes[:, 6:8])


def test_targets_decode_to_their_ground_truth():
    head = make_head()
    gen = torch.Generator().manual_seed(1)
    frames = []
    while len(frames) < 2:                                  # objects in distinct cells, >= 3 cells apart
        boxes, labels = random_boxes(6, gen)
        enc = CenterCoder(GRID).encode(boxes)
        cells = torch.stack([enc.row, enc.col], 1).float()
        d = torch.cdist(cells, cells) + torch.eye(len(cells)) * 99
        if d.min() >= 3:
            frames.append((boxes, labels))
    dets = head.decode(_perfect_output(head, frames), top_k=6)
    for (boxes, labels), det in zip(frames, dets):
        assert torch.allclose(det.scores, torch.ones(6), atol=1e-5)
        match = torch.cdist(boxes[:, :2], det.boxes[:, :2]).argmin(1)
        assert torch.equal(det.labels[match], labels)
        err = det.boxes[match] - boxes
        err[:, 6] = torch.remainder(err[:, 6] + math.pi, 2 * math.pi) - math.pi
        assert err.abs().max() < 1e-4


def test_out_of_grid_centres_get_no_target():
    head = make_head()
    boxes = torch.tensor([[5.0, 0.0, -1.0, 3.9, 1.6, 1.5, 0.0], [-3.0, 0.0, -1.0, 3.9, 1.6, 1.5, 0.0]])
    heat, row, col, code = head.assign_frame(boxes, torch.tensor([0, 0]))
    assert len(row) == 1 and int((heat == 1).sum()) == 1


def test_losses_are_small_for_the_perfect_output_and_grow_otherwise():
    head = make_head()
    gen = torch.Generator().manual_seed(2)
    frames = [random_boxes(5, gen), random_boxes(0, gen)]
    perfect = _perfect_output(head, frames)
    good = head.loss(perfect, [f[0] for f in frames], [f[1] for f in frames])
    assert good["loss_loc"] < 1e-6
    noisy = CenterHeadOutput(*(t + 0.5 * torch.randn_like(t) for t in perfect))
    bad = head.loss(noisy, [f[0] for f in frames], [f[1] for f in frames])
    assert bad["loss_hm"] > good["loss_hm"] and bad["loss_loc"] > 0.1
    assert torch.isclose(bad["loss"], bad["loss_hm"] + bad["loss_loc"])


def test_centernet_focal_loss_reference_value():
    heat = torch.tensor([[[[1.0, 0.5], [0.0, 0.25]]]])
    prob = torch.tensor([[[[0.9, 0.2], [0.1, 0.3]]]])
    pos = math.log(0.9) * 0.1 ** 2
    neg = (math.log(0.8) * 0.2 ** 2 * 0.5 ** 4 + math.log(0.9) * 0.1 ** 2 * 1.0
           + math.log(0.7) * 0.3 ** 2 * 0.75 ** 4)
    assert math.isclose(centernet_focal_loss(prob, heat).item(), -(pos + neg), rel_tol=1e-6)


def test_decode_takes_one_peak_per_blob():
    head = make_head()
    logits = torch.full((1, 3, GRID.height, GRID.width), -8.0)
    logits[0, 1, 20:23, 30:33] = 2.0                        # a 3x3 plateau-free blob ...
    logits[0, 1, 21, 31] = 4.0                              # ... with one peak
    zeros = torch.zeros(1, 2, GRID.height, GRID.width)
    out = CenterHeadOutput(logits, zeros, zeros[:, :1], torch.zeros(1, 3, GRID.height, GRID.width), zeros)
    det = head.decode(out, top_k=3)[0]
    assert det.labels[0] == 1 and det.scores[0] > 0.98
    assert det.scores[1] < 0.01                             # the blob's shoulders were suppressed
    x = GRID.x_min + 31 * GRID.cell_x
    y = GRID.y_min + 21 * GRID.cell_y
    assert torch.allclose(det.boxes[0, :2], torch.tensor([x, y]), atol=1e-5)


def test_head_alone_learns_boxes_from_a_bev_raster():
    """A tiny conv + the head fit box footprints painted on a BEV map (no encoder involved)."""
    from bench.geometry.boxes import points_in_boxes

    torch.manual_seed(0)
    rng = [0.0, -6.4, -3.0, 12.8, 6.4, 1.0]
    grid = BEVGrid.from_range(rng, [0.16, 0.16, 4.0], 2)        # 40 x 40 cells
    gen = torch.Generator().manual_seed(6)
    frames = [random_boxes(3, gen, rng) for _ in range(2)]

    def raster(boxes: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """(5, H, W): class footprints, plus cos/sin of yaw inside each footprint."""
        xx, yy = grid.cell_centres()
        pts = torch.stack([xx.flatten(), yy.flatten(), torch.full_like(xx.flatten(), -1.0)], 1)
        flat = boxes.clone()
        flat[:, 2], flat[:, 5] = -1.0, 100.0
        inside = points_in_boxes(pts, flat).float()                 # (HW, M)
        occ = inside @ torch.nn.functional.one_hot(labels, 3).float()
        ang = inside @ torch.stack([torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])], 1)
        return torch.cat([occ, ang], 1).T.reshape(5, grid.height, grid.width)

    x = torch.stack([raster(b, l) for b, l in frames])
    net = torch.nn.Sequential(torch.nn.Conv2d(5, 16, 5, padding=2), torch.nn.ReLU(),
                              torch.nn.Conv2d(16, 16, 5, padding=4, dilation=2), torch.nn.ReLU())
    head = make_head(grid, in_channels=16, shared_channels=16)
    opt = torch.optim.AdamW(list(net.parameters()) + list(head.parameters()), lr=5e-3)
    gt_boxes, gt_labels = [b for b, _ in frames], [l for _, l in frames]
    first = head.loss(head(net(x)), gt_boxes, gt_labels)["loss"].item()
    for _ in range(150):
        loss = head.loss(head(net(x)), gt_boxes, gt_labels)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.2 * first
    head.eval()
    net.eval()
    dets = head.decode(head(net(x)), top_k=20)
    for (boxes, labels), det in zip(frames, dets):
        iou = bev_iou(boxes, det.boxes)
        same = labels[:, None] == det.labels[None, :]
        best = torch.where(same, iou, torch.zeros_like(iou)).max(1).values
        assert torch.all(best > 0.7), best
