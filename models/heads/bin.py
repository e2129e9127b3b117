"""Pillar-Bin's bin-based detection head (Drones 2025, 9, 686, Sec. 2.1.3, Algorithm 1).

The paper's head does *bin classification* (assign position, orientation and size to
predefined discrete intervals, whose centres are initial estimates) followed by *residual
regression* (a fine correction inside the chosen bin). Here, per BEV cell of the backbone's
feature map:

Foreground ("foreground BEV location")
    A per-class score map trained with sigmoid focal loss. A cell is *foreground* for an object
    when the object's centre lies within ``+-search_range`` of the cell centre in x **and** y,
    i.e. exactly when its x / y offset is representable by the bins. When several objects claim
    a cell, the nearest centre wins (ties: the first object); the cell is then a positive of the
    winner's class and *ignored* (weight 0) in the other claimants' class channels. Cells in a
    one-cell band just outside an object's search window (its offset is only just out of range)
    are ignored in that object's class channel too: they are ambiguous, neither clearly
    foreground nor background.
Bins + residuals (for foreground cells only; bin coding lives in :mod:`models.heads.bin_coder`)
    * x and y offset: ``n_xy = 2 * search_range / bin_width`` bin logits + one residual per bin
      (units of ``bin_width``);
    * yaw: ``n_yaw = 360 / bin_yaw`` bin logits + one residual per bin (units of the bin size);
    * size: with ``templates`` on, ``K`` template logits per class + a log-ratio residual
      ``(l, w, h)`` per template; with templates off, ``log(l, w, h)`` regressed directly;
    * z: regressed directly (metres), no bins.
Losses
    Cross-entropy over each set of bins; smooth-L1 on the residual of the *ground-truth* bin
    only (gathered), and on z; focal loss on the score map, normalised by the positive count.
Decode
    The ``top_k`` (class, cell) pairs by score -> argmax of each bin set -> bin centre + the
    residual of that bin -> LiDAR boxes; everything is gathers on the top-K cells, nothing is
    decoded densely. NMS is the post-processor's (:mod:`models.postprocess`).

The head is one 1x1 convolution (the paper's speed claim rests on a light head: Pillar-Bin
48 FPS vs. PointPillars 52 FPS); its outputs are split into the named maps of
:class:`BinHeadOutput`.
"""
from __future__ import annotations

import math
from typing import Mapping, NamedTuple, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.heads.base import DenseHead
from models.heads.bin_coder import BinCoder, decode_size, encode_size
from models.heads.losses import sigmoid_focal_loss, weighted_smooth_l1
from models.heads.size_templates import KITTI_SIZE_TEMPLATES, templates_tensor
from models.types import BEVGrid, Detections


class BinHeadOutput(NamedTuple):
    """Raw maps of :class:`BinHead`, all (B, channels, H, W) on the head's BEV grid.

    heatmap:  (B, C, H, W) class logits.
    x_bin, y_bin: (B, n_xy, H, W) offset bin logits;  x_res, y_res: (B, n_xy, H, W) residuals.
    yaw_bin:  (B, n_yaw, H, W) logits;  yaw_res: (B, n_yaw, H, W) residuals.
    size_bin: (B, C * K, H, W) template logits (K templates per class; 0 channels when templates
              are off or K = 1, where there is nothing to classify).
    size_res: (B, C * K * 3, H, W) log residuals per template, or (B, 3, H, W) log-size when off.
    z:        (B, 1, H, W) box-centre height, metres.
    """

    heatmap: Tensor
    x_bin: Tensor
    x_res: Tensor
    y_bin: Tensor
    y_res: Tensor
    yaw_bin: Tensor
    yaw_res: Tensor
    size_bin: Tensor
    size_res: Tensor
    z: Tensor


class BinTargets(NamedTuple):
    """Training targets of a batch.

    heatmap, weight: (B, C, H, W) focal-loss target (1 at positives) and per-element weight.
    b, iy, ix, label: (P,) int64 batch index, row, column and class of each positive cell.
    x_bin, y_bin, yaw_bin: (P,) int64 bins;  x_res, y_res, yaw_res: (P,) residuals.
    size_bin: (P,) int64 template index (zeros when templates are off);  size_res: (P, 3).
    z: (P,) metres.
    """

    heatmap: Tensor
    weight: Tensor
    b: Tensor
    iy: Tensor
    ix: Tensor
    label: Tensor
    x_bin: Tensor
    x_res: Tensor
    y_bin: Tensor
    y_res: Tensor
    yaw_bin: Tensor
    yaw_res: Tensor
    size_bin: Tensor
    size_res: Tensor
    z: Tensor


# z at 2.0 (1.0 until 2026-12-24): at 1.0 the box centre's z converged late and at a
# seed-dependent epoch (results/pillarbin_z_weight/README.md).
_DEFAULT_LOSS_WEIGHTS = {"cls": 1.0, "bin": 1.0, "res": 1.0, "z": 2.0, "size": 1.0}


class BinHead(DenseHead):
    """Bin-based dense head; see the module docstring for the method.

    Args:
        in_channels: channels of the backbone's BEV features.
        grid: the :class:`BEVGrid` of those features (cell sizes in metres).
        class_names: detected classes, label order.
        bin_width: x / y bin width, metres (paper default 0.2).
        search_range: x / y offset half-range, metres (default 0.6).
        bin_yaw: yaw bin size, degrees (default 15).
        templates: classify sizes into per-class templates (True) or regress log-size (False).
        size_templates: ``{class: [[l, w, h], ...]}``, K rows per class (default: one KITTI mean
            size per class, :data:`models.pillarbin.KITTI_SIZE_TEMPLATES`).
        loss_weights: weights of the loss terms ``cls``, ``bin`` (all bin CEs), ``res`` (x / y /
            yaw residuals), ``z`` and ``size`` (template CE and size residual).
        focal_alpha, focal_gamma: focal-loss parameters.
        smooth_l1_beta: smooth-L1 transition point.
        prior_prob: initial foreground probability of the score map (RetinaNet's bias prior).
        z_init: box-centre height (metres) the z output starts from, as its bias: -1.0 is the Car
            anchors' centre (bottom -1.78 m + 1.56 m / 2), the prior the anchor head's z residual is
            taken about. 0 (the default until 2026-12-20) starts every box at the sensor's height,
            ~1 m above a car's centre: at 5 CPU epochs its box centres were still 0.15-0.19 m low
            and Car 3D AP_R40 moderate half of -1.0's (results/leaderboard_synth_10hz).
    """

    def __init__(self, in_channels: int, grid: BEVGrid, class_names: Sequence[str], bin_width: float = 0.2,
                 search_range: float = 0.6, bin_yaw: float = 15.0, templates: bool = True,
                 size_templates: Mapping[str, Sequence[Sequence[float]]] | None = None,
                 loss_weights: Mapping[str, float] | None = None, focal_alpha: float = 0.25,
                 focal_gamma: float = 2.0, smooth_l1_beta: float = 1.0 / 9.0, prior_prob: float = 0.01,
                 z_init: float = -1.0) -> None:
        super().__init__(grid, class_names)
        self.coder = BinCoder(float(bin_width), float(search_range), float(bin_yaw))
        if 2 * self.coder.search_range < max(grid.cell_x, grid.cell_y):
            # Below half a cell some object centres would have no foreground cell at all.
            raise ValueError(f"model.head.search_range={search_range} m is less than half the head's BEV cell "
                             f"({grid.cell_x} x {grid.cell_y} m): some objects would get no foreground cell")
        self.use_templates = bool(templates)
        weights = dict(_DEFAULT_LOSS_WEIGHTS)
        for key, value in (loss_weights or {}).items():
            if key not in weights:
                raise KeyError(f"model.head.loss_weights.{key}: unknown term (known: {sorted(weights)})")
            weights[key] = float(value)
        self.loss_weights = weights
        self.focal_alpha, self.focal_gamma, self.smooth_l1_beta = focal_alpha, focal_gamma, smooth_l1_beta
        tmpl = templates_tensor(size_templates or KITTI_SIZE_TEMPLATES, self.class_names)
        self.register_buffer("size_templates", tmpl, persistent=False)   # (C, K, 3)

        c, k = len(self.class_names), tmpl.shape[1]
        n_xy, n_yaw = self.coder.num_xy_bins, self.coder.num_yaw_bins
        # K = 1 needs no template logits: the class already picks its single template.
        size_ch = (c * k if k > 1 else 0, c * k * 3) if self.use_templates else (0, 3)
        self.split_sizes = [c, n_xy, n_xy, n_xy, n_xy, n_yaw, n_yaw, *size_ch, 1]
        # One fused 1x1 conv: a single GEMM over the feature map keeps the head's cost close to
        # an anchor head's.
        self.conv = nn.Conv2d(in_channels, sum(self.split_sizes), kernel_size=1)
        self._init_weights(prior_prob, float(z_init))

    def _init_weights(self, prior_prob: float, z_init: float) -> None:
        nn.init.normal_(self.conv.weight, std=0.01)
        nn.init.zeros_(self.conv.bias)
        with torch.no_grad():   # background-biased score map so the focal loss starts stable
            self.conv.bias[: len(self.class_names)] = -math.log((1 - prior_prob) / prior_prob)
            self.conv.bias[-1] = z_init   # z is the last channel (split_sizes)

    @property
    def num_templates(self) -> int:
        return int(self.size_templates.shape[1])

    def forward(self, features: Tensor) -> BinHeadOutput:
        """(B, in_channels, H, W) BEV features -> :class:`BinHeadOutput`."""
        self.check_grid(features)
        return BinHeadOutput(*torch.split(self.conv(features), self.split_sizes, dim=1))

    # --- targets -------------------------------------------------------------------------
    @torch.no_grad()
    def assign_targets(self, gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor], device: torch.device) -> BinTargets:
        """Foreground cells and their bin / residual targets for a batch.

        Args:
            gt_boxes: per frame (M_b, 7) LiDAR boxes.
            gt_labels: per frame (M_b,) int64 class index; labels outside ``[0, C)`` are dropped.
        """
        g, hw = self.grid, self.grid.height * self.grid.width
        bsz = len(gt_boxes)
        boxes, labels, batch = _flatten_gt(gt_boxes, gt_labels, len(self.class_names), device)
        cells = self._candidate_cells(boxes, batch)
        win = _nearest_claim(cells, bsz * hw)
        heatmap, weight = _score_maps(labels, cells, win, (bsz, len(self.class_names), g.height, g.width))

        gi, _ = torch.nonzero(win, as_tuple=True)                       # object of each positive
        pos_flat = cells.flat[win]
        x_bin, x_res = self.coder.encode_offset(cells.dx[win])
        y_bin, y_res = self.coder.encode_offset(cells.dy[win])
        yaw_bin, yaw_res = self.coder.encode_yaw(boxes[gi, 6])
        size_t = self.size_templates[labels[gi]] if self.use_templates else None
        size_bin, size_res = encode_size(boxes[gi, 3:6], size_t)
        if size_bin is None:
            size_bin = torch.zeros_like(x_bin)
        return BinTargets(heatmap, weight, pos_flat // hw, (pos_flat % hw) // g.width,
                          pos_flat % g.width, labels[gi], x_bin, x_res, y_bin, y_res, yaw_bin, yaw_res,
                          size_bin, size_res, boxes[gi, 2])

    def _candidate_cells(self, boxes: Tensor, batch: Tensor) -> _CandidateCells:
        """The (2k+1)^2 window of cells around each of the G centres' cells, k covering the
        search range plus the one-cell ignore band; every field is (G, Wn)."""
        g, r = self.grid, self.coder.search_range
        device = boxes.device
        kx, ky = math.ceil(r / g.cell_x) + 1, math.ceil(r / g.cell_y) + 1
        wy, wx = torch.meshgrid(torch.arange(-ky, ky + 1, device=device), torch.arange(-kx, kx + 1, device=device),
                                indexing="ij")
        cx = torch.floor((boxes[:, 0] - g.x_min) / g.cell_x).long()[:, None] + wx.reshape(1, -1)
        cy = torch.floor((boxes[:, 1] - g.y_min) / g.cell_y).long()[:, None] + wy.reshape(1, -1)
        dx = boxes[:, 0:1] - (g.x_min + (cx.float() + 0.5) * g.cell_x)
        dy = boxes[:, 1:2] - (g.y_min + (cy.float() + 0.5) * g.cell_y)
        inside = (cx >= 0) & (cx < g.width) & (cy >= 0) & (cy < g.height)
        fg = inside & (dx.abs() <= r) & (dy.abs() <= r)
        band = inside & (dx.abs() <= r + g.cell_x) & (dy.abs() <= r + g.cell_y)   # fg or ambiguous
        flat = batch[:, None] * (g.height * g.width) + cy.clamp(0, g.height - 1) * g.width + cx.clamp(0, g.width - 1)
        return _CandidateCells(flat, dx, dy, fg, band)

    # --- loss ----------------------------------------------------------------------------
    def loss(self, output: BinHeadOutput, gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor]) -> dict[str, Tensor]:
        """Focal loss on the score map, CE on bins, smooth-L1 on gathered residuals and z.

        Returns the terms (``loss_cls``, ``loss_x_bin`` ... ``loss_z``), ``num_pos`` and the
        weighted total ``loss``.
        """
        t = self.assign_targets(gt_boxes, gt_labels, output.heatmap.device)
        num_pos = t.b.numel()
        norm = max(num_pos, 1)
        focal = sigmoid_focal_loss(output.heatmap, t.heatmap, alpha=self.focal_alpha, gamma=self.focal_gamma)
        losses = {"loss_cls": (focal * t.weight).sum() / norm}

        def at_pos(m: Tensor) -> Tensor:   # (B, n, H, W) -> (P, n): the positive cells only
            return m[t.b, :, t.iy, t.ix]

        def ce_and_res(logits: Tensor, res: Tensor, bins: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
            lg, rs = at_pos(logits), at_pos(res)
            own = rs.gather(1, bins[:, None]).squeeze(1)     # residual of the ground-truth bin only
            return F.cross_entropy(lg, bins, reduction="sum") / norm, self._smooth_l1(own, target) / norm

        losses["loss_x_bin"], losses["loss_x_res"] = ce_and_res(output.x_bin, output.x_res, t.x_bin, t.x_res)
        losses["loss_y_bin"], losses["loss_y_res"] = ce_and_res(output.y_bin, output.y_res, t.y_bin, t.y_res)
        losses["loss_yaw_bin"], losses["loss_yaw_res"] = ce_and_res(output.yaw_bin, output.yaw_res, t.yaw_bin, t.yaw_res)
        losses["loss_z"] = self._smooth_l1(at_pos(output.z).squeeze(1), t.z) / norm
        losses["loss_size_bin"], losses["loss_size_res"] = self._size_loss(output, t, at_pos(output.size_res), norm)

        w = self.loss_weights
        total = (w["cls"] * losses["loss_cls"]
                 + w["bin"] * (losses["loss_x_bin"] + losses["loss_y_bin"] + losses["loss_yaw_bin"])
                 + w["res"] * (losses["loss_x_res"] + losses["loss_y_res"] + losses["loss_yaw_res"])
                 + w["z"] * losses["loss_z"] + w["size"] * (losses["loss_size_bin"] + losses["loss_size_res"]))
        losses["loss"] = total
        losses["num_pos"] = torch.tensor(float(num_pos), device=total.device)
        return losses

    def _size_loss(self, output: BinHeadOutput, t: BinTargets, size_res: Tensor, norm: int) -> tuple[Tensor, Tensor]:
        """Template CE within the positive's class + smooth-L1 on that template's residual."""
        if not self.use_templates:
            return size_res.new_zeros(()), self._smooth_l1(size_res, t.size_res) / norm
        k = self.num_templates
        res = size_res.view(-1, len(self.class_names) * k, 3)
        res = res.gather(1, (t.label * k + t.size_bin)[:, None, None].expand(-1, 1, 3)).squeeze(1)
        if k == 1:
            return res.new_zeros(()), self._smooth_l1(res, t.size_res) / norm
        logits = output.size_bin[t.b, :, t.iy, t.ix].view(-1, len(self.class_names), k)
        logits = logits[torch.arange(len(t.label), device=logits.device), t.label]          # (P, K)
        return F.cross_entropy(logits, t.size_bin, reduction="sum") / norm, self._smooth_l1(res, t.size_res) / norm

    def _smooth_l1(self, pred: Tensor, target: Tensor) -> Tensor:
        """Summed smooth-L1 (the shared implementation of :mod:`models.heads.losses`)."""
        return weighted_smooth_l1(pred, target, beta=self.smooth_l1_beta).sum()

    # --- decode --------------------------------------------------------------------------
    @torch.no_grad()
    def decode(self, output: BinHeadOutput, top_k: int) -> list[Detections]:
        """The ``top_k`` best (class, cell) pairs of each frame as LiDAR boxes, before NMS.

        Returns per frame :class:`Detections` with (K, 7) boxes, (K,) sigmoid scores and labels,
        sorted by score.
        """
        heat = output.heatmap
        bsz, c, h, w = heat.shape
        k = min(int(top_k), c * h * w)
        scores, idx = torch.sigmoid(heat.flatten(1).float()).topk(k, dim=1)            # (B, K)
        label, cell = idx // (h * w), idx % (h * w)

        def at_top(m: Tensor) -> Tensor:   # (B, n, H, W) -> (B, K, n) at the top-K cells, fp32
            # fp32 so that bf16 inference (autocast) still decodes to bin centre + residual in fp32
            return m.flatten(2).gather(2, cell[:, None, :].expand(-1, m.shape[1], -1)).transpose(1, 2).float()

        def bin_and_res(logits: Tensor, res: Tensor) -> tuple[Tensor, Tensor]:
            b = at_top(logits).argmax(-1)                                              # (B, K)
            return b, at_top(res).gather(2, b[..., None]).squeeze(-1)

        xs, ys = self.grid.cell_centres(heat.device)
        cx, cy = xs.reshape(-1)[cell], ys.reshape(-1)[cell]
        x = cx + self.coder.decode_offset(*bin_and_res(output.x_bin, output.x_res))
        y = cy + self.coder.decode_offset(*bin_and_res(output.y_bin, output.y_res))
        yaw = self.coder.decode_yaw(*bin_and_res(output.yaw_bin, output.yaw_res))
        z = at_top(output.z).squeeze(-1)
        size = self._decode_size(output, at_top, label)
        boxes = torch.cat([torch.stack([x, y, z], -1), size, yaw[..., None]], dim=-1)   # (B, K, 7)
        return [Detections(boxes[i], scores[i], label[i]) for i in range(bsz)]

    def _decode_size(self, output: BinHeadOutput, at_top, label: Tensor) -> Tensor:
        """(B, K, 3) sizes of the top-K cells, read in each cell's predicted class."""
        res = at_top(output.size_res)                                                   # (B, K, *)
        if not self.use_templates:
            return decode_size(None, res, None)
        c, k = len(self.class_names), self.num_templates
        if k == 1:
            tmpl_idx = torch.zeros_like(label)
        else:
            logits = at_top(output.size_bin).view(*label.shape, c, k)
            logits = logits.gather(2, label[..., None, None].expand(*label.shape, 1, k)).squeeze(2)  # (B, K, K_t)
            tmpl_idx = logits.argmax(-1)
        res = res.view(*label.shape, c * k, 3)
        res = res.gather(2, (label * k + tmpl_idx)[..., None, None].expand(*label.shape, 1, 3)).squeeze(2)
        return decode_size(tmpl_idx, res, self.size_templates[label])


class _CandidateCells(NamedTuple):
    """The cells near each ground-truth centre, all (G, Wn): G objects x Wn window cells.

    flat: cell index into (B * H * W);  dx, dy: centre minus cell centre (metres);
    fg: inside the grid and within the search range;  band: fg or in the one-cell ignore band.
    """

    flat: Tensor
    dx: Tensor
    dy: Tensor
    fg: Tensor
    band: Tensor


def _flatten_gt(gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor], n_classes: int,
                device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """A batch's boxes (G, 7), labels (G,) and frame index (G,), labels outside [0, C) dropped."""
    boxes = torch.cat([bx.to(device, torch.float32).reshape(-1, 7) for bx in gt_boxes])
    labels = torch.cat([lb.to(device, torch.long).reshape(-1) for lb in gt_labels])
    batch = torch.cat([torch.full((len(bx),), i, device=device, dtype=torch.long) for i, bx in enumerate(gt_boxes)])
    keep = (labels >= 0) & (labels < n_classes)
    return boxes[keep], labels[keep], batch[keep]


def _nearest_claim(cells: _CandidateCells, n_cells: int) -> Tensor:
    """(G, Wn) bool: the foreground claims that win their cell -- the nearest centre, ties to the
    lower candidate id -- so that each cell is a positive of at most one object."""
    flat = cells.flat.reshape(-1)
    dist = torch.where(cells.fg, cells.dx * cells.dx + cells.dy * cells.dy, torch.full_like(cells.dx, float("inf")))
    best = torch.full((n_cells,), float("inf"), device=flat.device).scatter_reduce(0, flat, dist.reshape(-1), "amin")
    win = cells.fg & (dist == best[cells.flat])
    cand = torch.arange(flat.numel(), device=flat.device).reshape(cells.flat.shape)
    big = torch.iinfo(torch.long).max
    first = torch.full((n_cells,), big, device=flat.device, dtype=torch.long).scatter_reduce(
        0, flat, torch.where(win, cand, big).reshape(-1), "amin")
    return win & (cand == first[cells.flat])


def _score_maps(labels: Tensor, cells: _CandidateCells, win: Tensor,
                shape: tuple[int, int, int, int]) -> tuple[Tensor, Tensor]:
    """Focal-loss target and weight, both ``shape`` (B, C, H, W): 1 at the winning cells, weight
    0 in each claimant's class channel over its ignore band unless the cell is its positive."""
    _, c, h, w = shape
    hw = h * w
    lab = labels[:, None].expand_as(cells.flat)
    heat_idx = lab * hw + (cells.flat % hw) + (cells.flat // hw) * (c * hw)   # index into (B, C, H, W)
    n = shape[0] * c * hw
    heatmap = torch.zeros(n, device=labels.device)
    weight = torch.ones(n, device=labels.device)
    weight[heat_idx[cells.band]] = 0.0
    weight[heat_idx[win]] = 1.0
    heatmap[heat_idx[win]] = 1.0
    return heatmap.view(shape), weight.view(shape)
