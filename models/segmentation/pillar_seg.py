"""A light pillar segmentation network: each point classified into SeSame's 4 classes.

    points ─ Voxelizer ─> Voxels ─ PillarEncoder ─> (B, C_enc, H, W) ─ RPN ─> (B, C_bev, H/s, W/s)
    per point: [point MLP (x, y, z, r, offset to its cell centre) ‖ its cell's BEV feature]
               ─ MLP ─> (N, K) logits over ``class_names`` (background, car, pedestrian, cyclist)

The pillar encoder and the RPN are the detectors' own (:mod:`models.encoders.pillar`,
:mod:`models.backbones.rpn`); an RPN with a stride-1 first level and upsampling back to it
is a small BEV encoder-decoder whose output keeps the pillar resolution. Every point reads the
BEV cell it falls in, whether or not the voxelizer kept it (a crowded pillar's extra points, a
pillar over the cap): the BEV map is dense. A point outside ``point_cloud_range`` has no cell:
it is ignored by the loss and predicted background (the detectors crop to the same range).
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.detector import fit_backbone


def _mlp(channels: Sequence[int]) -> nn.Sequential:
    """Linear (no bias) -> BatchNorm1d -> ReLU per consecutive pair of ``channels``."""
    layers: list[nn.Module] = []
    for c_in, c_out in zip(channels[:-1], channels[1:]):
        layers += [nn.Linear(c_in, c_out, bias=False), nn.BatchNorm1d(c_out, eps=1e-3), nn.ReLU()]
    return nn.Sequential(*layers)


class PillarSegmenter(nn.Module):
    """Points -> per-point class logits.

    Args:
        class_names: the classes, index 0 the background (SeSame's
            :data:`bench.data.semantic_kitti.DETECTION_CLASSES`).
        voxelizer: a pillar :class:`models.encoders.voxelize.Voxelizer`.
        encoder: a :class:`models.encoders.pillar.PillarEncoder` (exposes ``out_channels``, ``grid``).
        backbone: a BEV backbone or a factory (Hydra ``_partial_``) built with
            ``in_channels=encoder.out_channels``; exposes ``out_channels``, ``stride``.
        point_channels: width of the per-point MLP.
        head_channels: widths of the hidden layers of the classifier.
        class_weights: cross-entropy weight per class (rare classes up-weighted), or None.
        num_point_features: columns of the input points (4: x, y, z, reflectance).
        name: the config's name.

    ``task = "segmentation"``: the training loop feeds :meth:`loss` per-point labels.
    """

    task = "segmentation"

    def __init__(self, class_names: Sequence[str], voxelizer: nn.Module, encoder: nn.Module,
                 backbone: nn.Module | Callable[..., nn.Module], point_channels: int = 32,
                 head_channels: Sequence[int] = (64,), class_weights: Sequence[float] | None = None,
                 num_point_features: int = 4, name: str = "segmenter") -> None:
        super().__init__()
        backbone = fit_backbone(backbone, encoder)
        if class_weights is not None and len(class_weights) != len(class_names):
            raise ValueError(f"class_weights={list(class_weights)} has {len(class_weights)} values for "
                             f"{len(class_names)} classes {list(class_names)}")
        self.name, self.class_names = name, list(class_names)
        self.num_point_features = int(num_point_features)
        self.voxelizer, self.encoder, self.backbone = voxelizer, encoder, backbone
        self.stride = int(backbone.stride)
        self.point_mlp = _mlp([self.num_point_features + 2, point_channels])
        widths = [point_channels + backbone.out_channels, *head_channels]
        self.classifier = nn.Sequential(_mlp(widths), nn.Linear(widths[-1], len(self.class_names)))
        weights = torch.tensor(list(class_weights), dtype=torch.float32) if class_weights is not None else None
        self.register_buffer("class_weights", weights, persistent=False)

    def _cells(self, points: Sequence[Tensor]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """For the batch's points concatenated (N = sum N_i): (N, C) points, (N,) flat index of
        each point's backbone-output cell (batch-major), (N,) in-range mask, (N, 2) offset of
        the point from its voxel-grid cell's centre (metres)."""
        g = self.encoder.grid
        pts = torch.cat(list(points), 0)
        frame = torch.repeat_interleave(torch.arange(len(points), device=pts.device),
                                        torch.tensor([len(p) for p in points], device=pts.device))
        ix = torch.floor((pts[:, 0] - g.x_min) / g.cell_x).long()
        iy = torch.floor((pts[:, 1] - g.y_min) / g.cell_y).long()
        lo, hi = self.voxelizer.point_cloud_range[2], self.voxelizer.point_cloud_range[5]
        inside = (ix >= 0) & (ix < g.width) & (iy >= 0) & (iy < g.height) & (pts[:, 2] >= lo) & (pts[:, 2] < hi)
        ix, iy = ix.clamp(0, g.width - 1), iy.clamp(0, g.height - 1)
        offset = torch.stack([pts[:, 0] - (g.x_min + (ix + 0.5) * g.cell_x),
                              pts[:, 1] - (g.y_min + (iy + 0.5) * g.cell_y)], 1)
        h, w = g.height // self.stride, g.width // self.stride
        flat = (frame * h + iy // self.stride) * w + ix // self.stride
        return pts, flat, inside, offset

    def bev_features(self, points: Sequence[Tensor]) -> Tensor:
        """(B, C_bev, H / s, W / s): the BEV map the points read (voxelize -> encode -> backbone)."""
        return self.backbone(self.encoder(self.voxelizer(points)))

    def classify(self, points: Sequence[Tensor], bev: Tensor, only_inside: bool = False) -> tuple[Tensor, Tensor]:
        """(sum N_i, K) logits in the order of ``cat(points)`` from each point's own MLP and its
        cell of ``bev`` (B, C_bev, h, w), and the (N,) in-range mask. With ``only_inside`` the
        logits are those of the in-range points alone, (inside.sum(), K) in the same order."""
        pts, flat, inside, offset = self._cells(points)
        per_cell = bev.permute(0, 2, 3, 1).reshape(-1, bev.shape[1])        # (B * h * w, C_bev)
        if only_inside:
            keep = inside.nonzero().squeeze(1)
            pts, offset, cell_feat = pts[keep], offset[keep], per_cell.index_select(0, flat[keep])
        else:
            cell_feat = per_cell.index_select(0, flat) * inside[:, None].to(bev.dtype)
        own = self.point_mlp(torch.cat([pts[:, : self.num_point_features], offset], 1))
        return self.classifier(torch.cat([own, cell_feat], 1)), inside

    def _logits(self, points: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
        return self.classify(points, self.bev_features(points))

    def forward(self, points: Sequence[Tensor]) -> Tensor:
        """Logits (sum N_i, K) of a batch of clouds, each (N_i, C), in the order of ``cat(points)``."""
        return self._logits(points)[0]

    def loss(self, points: Sequence[Tensor], point_labels: Sequence[Tensor]) -> dict[str, Tensor]:
        """Weighted cross-entropy over the in-range points; ``point_labels`` (N_i,) int64 in 0..K-1."""
        labels = torch.cat(list(point_labels), 0)
        if labels.numel() != sum(len(p) for p in points):
            raise ValueError(f"{labels.numel()} point labels for {sum(len(p) for p in points)} points")
        logits, inside = self._logits(points)
        if not bool(inside.any()):
            return {"loss": logits.sum() * 0.0}   # no point in range: zero, and the graph kept
        return {"loss": F.cross_entropy(logits[inside], labels[inside], weight=self.class_weights)}

    @torch.no_grad()
    def predict(self, points: Sequence[Tensor]) -> list[Tensor]:
        """Per cloud (N_i,) int64 classes (argmax); points outside the range are background (0).

        In eval mode only the in-range points are classified: BatchNorm then acts per point, so
        their classes are those of :meth:`forward`, and a 360-degree frame's points behind a
        front-facing range (about half of them) cost nothing."""
        if self.training:   # batch statistics mix every point: classify them all, as forward
            return self.decode(points, *self._logits(points))
        logits, inside = self.classify(points, self.bev_features(points), only_inside=True)
        classes = torch.zeros(inside.shape, dtype=torch.long, device=inside.device)
        classes[inside] = logits.argmax(1)
        return list(classes.split([len(p) for p in points]))

    @staticmethod
    def decode(points: Sequence[Tensor], logits: Tensor, inside: Tensor) -> list[Tensor]:
        """:meth:`classify`'s output -> per cloud (N_i,) int64 classes, background out of range."""
        classes = torch.where(inside, logits.argmax(1), torch.zeros_like(inside, dtype=torch.long))
        return list(classes.split([len(p) for p in points]))
