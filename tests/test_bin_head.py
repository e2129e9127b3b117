"""Pillar-Bin's bin coder and bin head, standalone on synthetic BEV feature maps."""
from __future__ import annotations

import math

import pytest
import torch

from bench.geometry.boxes import limit_period
from models.heads.bin import BinHead, BinHeadOutput, BinTargets
from models.heads.bin_coder import BinCoder, decode_size, encode_size
from models.pillarbin import KITTI_SIZE_TEMPLATES, size_templates_from_boxes, templates_tensor
from models.types import BEVGrid

CLASSES = ["Car", "Pedestrian", "Cyclist"]
# A 16 m x 12.8 m patch at PointPillars' head resolution (0.16 m pillars, stride 2 -> 0.32 m cells).
GRID = BEVGrid(0.0, -6.4, 16.0, 6.4, 0.32, 0.32, 50, 40)
ABLATION = [(bw, sr, by) for bw in (0.1, 0.2, 0.4) for sr in (0.4, 0.6, 0.8, 1.0) for by in (10.0, 15.0, 30.0)]


def random_boxes(n: int, gen: torch.Generator, grid: BEVGrid = GRID) -> tuple[torch.Tensor, torch.Tensor]:
    """n boxes at least 4 m apart inside the grid (so none contests another's cells), and labels."""
    cols = torch.randperm((grid.width // 13) * (grid.height // 13), generator=gen)[:n]
    step = 13 * grid.cell_x
    x = grid.x_min + (cols % (grid.width // 13) + 0.5) * step + (torch.rand(n, generator=gen) - 0.5) * 1.5
    y = grid.y_min + (cols // (grid.width // 13) + 0.5) * step + (torch.rand(n, generator=gen) - 0.5) * 1.5
    labels = torch.randint(0, 3, (n,), generator=gen)
    base = templates_tensor(KITTI_SIZE_TEMPLATES, CLASSES)[labels, 0]
    size = base * torch.exp((torch.rand(n, 3, generator=gen) - 0.5) * 0.4)
    z = -1.0 + torch.rand(n, generator=gen)
    yaw = (torch.rand(n, generator=gen) * 2 - 1) * math.pi
    return torch.cat([x[:, None], y[:, None], z[:, None], size, yaw[:, None]], 1), labels


def perfect_output(head: BinHead, t: BinTargets, bsz: int) -> BinHeadOutput:
    """The head output a perfect network would give: high logits at the target bins, the encoded
    residuals in the target bins, background everywhere else."""
    g, _c = head.grid, len(head.class_names)
    h, w = g.height, g.width
    maps = [torch.zeros(bsz, n, h, w) for n in head.split_sizes]
    heat, xb, xr, yb, yr, yab, yar, sb, sr, z = maps
    heat.fill_(-10.0)
    heat[t.b, t.label, t.iy, t.ix] = 10.0
    for logits, res, bins, target in ((xb, xr, t.x_bin, t.x_res), (yb, yr, t.y_bin, t.y_res),
                                      (yab, yar, t.yaw_bin, t.yaw_res)):
        logits[t.b, bins, t.iy, t.ix] = 10.0
        res[t.b, bins, t.iy, t.ix] = target
    z[t.b, 0, t.iy, t.ix] = t.z
    if head.use_templates:
        k = head.num_templates
        if k > 1:
            sb[t.b, t.label * k + t.size_bin, t.iy, t.ix] = 10.0
        for d in range(3):
            sr[t.b, (t.label * k + t.size_bin) * 3 + d, t.iy, t.ix] = t.size_res[:, d]
    else:
        for d in range(3):
            sr[t.b, d, t.iy, t.ix] = t.size_res[:, d]
    return BinHeadOutput(*maps)


def assert_same_boxes(pred: torch.Tensor, gt: torch.Tensor, atol: float = 1e-4) -> None:
    """Boxes equal column-wise, yaw compared modulo 2 pi."""
    assert torch.allclose(pred[:, :6], gt[:, :6], atol=atol), (pred[:, :6] - gt[:, :6]).abs().max()
    dyaw = limit_period(pred[:, 6] - gt[:, 6], 0.5, 2 * math.pi)
    assert dyaw.abs().max() < atol


# --- coder ------------------------------------------------------------------------------------
@pytest.mark.parametrize("bin_width,search_range,bin_yaw", ABLATION)
def test_coder_round_trip_on_the_ablation_grid(bin_width: float, search_range: float, bin_yaw: float) -> None:
    coder = BinCoder(bin_width, search_range, bin_yaw)
    assert coder.num_xy_bins == round(2 * search_range / bin_width)
    assert coder.num_yaw_bins == round(360 / bin_yaw)
    gen = torch.Generator().manual_seed(0)
    off = (torch.rand(1000, generator=gen) * 2 - 1) * search_range
    off = torch.cat([off, torch.tensor([-search_range, search_range, 0.0])])
    b, r = coder.encode_offset(off)
    assert b.min() >= 0 and b.max() < coder.num_xy_bins
    assert r.abs().max() <= 0.5 + 1e-5           # residual stays inside its bin
    assert torch.allclose(coder.decode_offset(b, r), off, atol=1e-5)
    yaw = (torch.rand(1000, generator=gen) * 2 - 1) * 3 * math.pi   # any period
    yb, yr = coder.encode_yaw(yaw)
    assert yb.min() >= 0 and yb.max() < coder.num_yaw_bins and yr.abs().max() <= 0.5 + 1e-5
    back = coder.decode_yaw(yb, yr)
    assert (limit_period(back - yaw, 0.5, 2 * math.pi)).abs().max() < 1e-5
    assert back.min() >= -math.pi and back.max() < math.pi


def test_coder_bin_centres_are_the_papers_intervals() -> None:
    coder = BinCoder(0.2, 0.6, 15.0)
    centres = coder.offset_bin_centre(torch.arange(6))
    assert torch.allclose(centres, torch.tensor([-0.5, -0.3, -0.1, 0.1, 0.3, 0.5]))
    assert coder.encode_offset(torch.tensor([0.05]))[0].item() == 3
    assert coder.encode_yaw(torch.tensor([math.radians(20.0)]))[0].item() == 1


@pytest.mark.parametrize("kwargs,key", [({"bin_width": 0.25}, "search_range / bin_width"),
                                        ({"bin_yaw": 25.0}, "bin_yaw")])
def test_coder_rejects_bins_that_do_not_tile(kwargs: dict, key: str) -> None:
    with pytest.raises(ValueError, match=key):
        BinCoder(**kwargs)


def test_size_coding_round_trip_with_and_without_templates() -> None:
    gen = torch.Generator().manual_seed(1)
    size = torch.rand(50, 3, generator=gen) * 4 + 0.3
    templates = torch.tensor([[1.0, 1.0, 1.0], [4.0, 1.6, 1.5]]).expand(50, 2, 3)
    idx, res = encode_size(size, templates)
    assert idx.shape == (50,) and set(idx.tolist()) <= {0, 1}
    assert torch.allclose(decode_size(idx, res, templates), size, atol=1e-5)
    # The chosen template is the nearest in log-size, i.e. the residual is the smaller one.
    other = torch.log(size) - torch.log(templates[torch.arange(50), 1 - idx])
    assert (res.abs().sum(1) <= other.abs().sum(1) + 1e-6).all()
    none_idx, log_size = encode_size(size, None)
    assert none_idx is None and torch.allclose(decode_size(None, log_size, None), size, atol=1e-5)


def test_kmeans_templates_find_two_size_modes() -> None:
    gen = torch.Generator().manual_seed(2)
    small = torch.tensor([0.8, 0.6, 1.7]) * torch.exp(torch.randn(40, 3, generator=gen) * 0.03)
    large = torch.tensor([4.0, 1.7, 1.5]) * torch.exp(torch.randn(40, 3, generator=gen) * 0.03)
    boxes = torch.zeros(80, 7)
    boxes[:, 3:6] = torch.cat([small, large])
    t = size_templates_from_boxes(boxes, torch.zeros(80, dtype=torch.long), ["Car"], k=2)
    assert torch.allclose(torch.tensor(t["Car"]), torch.tensor([[0.8, 0.6, 1.7], [4.0, 1.7, 1.5]]), rtol=0.05)
    with pytest.raises(ValueError, match="Pedestrian"):
        size_templates_from_boxes(boxes, torch.zeros(80, dtype=torch.long), ["Car", "Pedestrian"], k=2)


def test_templates_tensor_names_the_missing_class() -> None:
    with pytest.raises(KeyError, match="Cyclist"):
        templates_tensor({"Car": [[3.9, 1.6, 1.56]], "Pedestrian": [[0.8, 0.6, 1.73]]}, CLASSES)


# --- targets ----------------------------------------------------------------------------------
def make_head(**kwargs) -> BinHead:
    torch.manual_seed(0)
    return BinHead(in_channels=16, grid=GRID, class_names=CLASSES, **kwargs)


def test_foreground_cells_are_those_within_the_search_range() -> None:
    head = make_head()
    box = torch.tensor([[8.05, 0.13, -1.0, 3.9, 1.6, 1.5, 0.3]])
    t = head.assign_targets([box], [torch.tensor([0])], torch.device("cpu"))
    xs, ys = GRID.cell_centres()
    inside = ((xs - 8.05).abs() <= 0.6) & ((ys - 0.13).abs() <= 0.6)
    assert int(inside.sum()) == len(t.b) > 0
    assert torch.equal(t.heatmap[0, 0] > 0, inside)
    assert t.heatmap[0, 1:].sum() == 0
    # the one-cell band around the window is ignored, nothing else is
    band = ((xs - 8.05).abs() <= 0.6 + 0.32) & ((ys - 0.13).abs() <= 0.6 + 0.32) & ~inside
    assert torch.equal(t.weight[0, 0] == 0, band)
    assert (t.weight[0, 1:] == 1).all()


def test_contested_cells_go_to_the_nearest_centre_and_are_ignored_for_the_other_class() -> None:
    head = make_head()
    car = torch.tensor([8.0, 0.0, -1.0, 3.9, 1.6, 1.5, 0.0])
    ped = torch.tensor([8.64, 0.0, -1.0, 0.8, 0.6, 1.7, 0.0])
    t = head.assign_targets([torch.stack([car, ped])], [torch.tensor([0, 1])], torch.device("cpu"))
    xs, ys = GRID.cell_centres()
    cx = xs[t.iy, t.ix]
    nearer_car = (cx - 8.0).abs() < (cx - 8.64).abs()
    assert torch.equal(t.label == 0, nearer_car)
    # each cell is positive in at most one class channel
    assert t.heatmap.sum(1).max() == 1
    # a cell won by the pedestrian but inside the car's window has zero weight in the car channel
    ped_cells = t.label == 1
    car_window = ((cx - 8.0).abs() <= 0.6) & ped_cells
    assert car_window.any()
    assert (t.weight[0, 0, t.iy[car_window], t.ix[car_window]] == 0).all()
    # the targets of every positive decode back to its own object
    dx = head.coder.decode_offset(t.x_bin, t.x_res)
    assert torch.allclose(cx + dx, torch.where(t.label == 0, 8.0, 8.64), atol=1e-5)


def test_empty_frames_and_unknown_labels_give_no_positives() -> None:
    head = make_head()
    boxes = torch.tensor([[8.0, 0.0, -1.0, 3.9, 1.6, 1.5, 0.0]])
    t = head.assign_targets([torch.zeros(0, 7), boxes], [torch.zeros(0, dtype=torch.long), torch.tensor([-1])],
                            torch.device("cpu"))
    assert len(t.b) == 0 and t.heatmap.sum() == 0
    out = head(torch.randn(2, 16, GRID.height, GRID.width))
    losses = head.loss(out, [torch.zeros(0, 7), boxes], [torch.zeros(0, dtype=torch.long), torch.tensor([-1])])
    assert torch.isfinite(losses["loss"]) and losses["num_pos"] == 0


# --- encode -> decode -------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs", [{}, {"templates": False}, {"bin_width": 0.4, "search_range": 1.0, "bin_yaw": 30.0},
                                    {"bin_width": 0.1, "search_range": 0.4, "bin_yaw": 10.0},
                                    {"size_templates": {"Car": [[3.5, 1.5, 1.5], [4.5, 1.8, 1.6]],
                                                        "Pedestrian": [[0.6, 0.5, 1.6], [0.9, 0.7, 1.8]],
                                                        "Cyclist": [[1.6, 0.5, 1.6], [1.9, 0.7, 1.8]]}}])
def test_targets_decode_back_to_the_ground_truth(kwargs: dict) -> None:
    """Every positive cell of a perfect output decodes to its ground-truth box exactly."""
    head = make_head(**kwargs)
    gen = torch.Generator().manual_seed(3)
    frames = [random_boxes(4, gen), random_boxes(3, gen)]
    t = head.assign_targets([f[0] for f in frames], [f[1] for f in frames], torch.device("cpu"))
    out = perfect_output(head, t, 2)
    per_frame = torch.bincount(t.b, minlength=2)
    dets = head.decode(out, top_k=int(per_frame.max()))
    for i, (boxes, labels) in enumerate(frames):
        d = dets[i]
        assert int((d.scores > 0.99).sum()) == per_frame[i] > 0    # the positives rank first
        d = type(d)(*(v[: per_frame[i]] for v in d))
        # match each decoded box to the gt whose centre is nearest: all must equal it
        nearest = torch.cdist(d.boxes[:, :2], boxes[:, :2]).argmin(1)
        assert_same_boxes(d.boxes, boxes[nearest])
        assert torch.equal(d.labels, labels[nearest])
        assert set(nearest.tolist()) == set(range(len(boxes)))   # every object is found


def test_decode_returns_top_k_sorted() -> None:
    head = make_head()
    out = head(torch.randn(2, 16, GRID.height, GRID.width))
    dets = head.decode(out, top_k=37)
    assert len(dets) == 2
    for d in dets:
        assert d.boxes.shape == (37, 7) and d.scores.shape == (37,) and d.labels.dtype == torch.long
        assert (d.scores[:-1] >= d.scores[1:]).all()
        assert (d.boxes[:, 3:6] > 0).all()


def test_perfect_output_has_lower_loss_than_a_fresh_head() -> None:
    head = make_head()
    gen = torch.Generator().manual_seed(4)
    boxes, labels = random_boxes(4, gen)
    t = head.assign_targets([boxes], [labels], torch.device("cpu"))
    good = head.loss(perfect_output(head, t, 1), [boxes], [labels])
    fresh = head.loss(head(torch.randn(1, 16, GRID.height, GRID.width)), [boxes], [labels])
    assert good["num_pos"] == len(t.b) > 0
    for key in ("loss_x_res", "loss_y_res", "loss_yaw_res", "loss_z", "loss_size_res"):
        assert good[key] < 1e-6, key
    assert good["loss"] < 0.1 * fresh["loss"]


def test_head_overfits_fixed_features() -> None:
    """The head alone learns fixed random features -> boxes: loss falls, boxes reach BEV IoU > 0.7.

    The head is one 1x1 conv, i.e. linear per cell, so the features get more channels (96) than
    there are positive cells (about 3 x 16) for it to be able to fit every cell's targets."""
    from bench.geometry.iou import bev_iou

    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(5)
    head = BinHead(in_channels=96, grid=GRID, class_names=CLASSES)
    boxes, labels = random_boxes(3, gen)
    feats = torch.randn(1, 96, GRID.height, GRID.width, generator=gen)
    opt = torch.optim.Adam(head.parameters(), lr=0.05)
    first = None
    for _ in range(150):
        loss = head.loss(head(feats), [boxes], [labels])["loss"]
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.1 * first
    det = head.decode(head(feats), top_k=50)[0]
    best = bev_iou(det.boxes, boxes).max(0).values
    assert (best > 0.7).all(), best


def test_head_channels_are_what_the_bins_need() -> None:
    """Default head: 3 scores + 2 x (6 + 6) x / y + (24 + 24) yaw + 3 x 3 template residuals + z;
    K = 1 templates need no template logits."""
    head = make_head()
    assert head.split_sizes == [3, 6, 6, 6, 6, 24, 24, 0, 9, 1] and head.conv.out_channels == 85
    two = make_head(size_templates={n: [[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]] for n in CLASSES})
    assert two.split_sizes[7:9] == [6, 18]
    assert make_head(templates=False).split_sizes[7:9] == [0, 3]


def test_search_range_below_half_a_cell_is_rejected() -> None:
    coarse = BEVGrid(0.0, 0.0, 12.8, 12.8, 1.28, 1.28, 10, 10)
    with pytest.raises(ValueError, match="search_range"):
        BinHead(in_channels=4, grid=coarse, class_names=CLASSES, bin_width=0.2, search_range=0.4)


@pytest.mark.parametrize("z_init", [0.0, -1.0])
def test_z_init_is_the_z_outputs_starting_height_and_nothing_else(z_init: float) -> None:
    torch.manual_seed(0)
    head = BinHead(8, GRID, CLASSES, z_init=z_init)
    ref = BinHead(8, GRID, CLASSES)
    out = head(torch.zeros(1, 8, GRID.height, GRID.width))
    assert torch.allclose(out.z, torch.full_like(out.z, z_init))
    boxes = head.decode(out, top_k=5)[0].boxes
    assert torch.allclose(boxes[:, 2], torch.full((5,), z_init))
    # Every other output channel starts as without z_init (score-map prior, zero residuals).
    assert torch.equal(head.conv.bias[:-1], ref.conv.bias[:-1])
