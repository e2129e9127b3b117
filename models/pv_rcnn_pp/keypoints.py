"""PV-RCNN++'s keypoint stage: sectorized proposal-centric sampling (SPC), VectorPool set
abstraction of the keypoints from several sources, and the keypoint foreground head.

As OpenPCDet's ``VoxelSetAbstraction`` (``pcdet/models/backbones_3d/pfe/voxel_set_abstraction.py``,
``SAMPLE_METHOD: SPC``) and ``PointHeadSimple`` (``pcdet/models/dense_heads/point_head_simple.py``):

* keypoints: the raw points within ``half diagonal + sample_radius`` of their nearest RoI centre
  (:func:`points_near_rois`), split into ``num_sectors`` azimuth sectors around the sensor, and
  farthest-point sampled in each sector in proportion to its share of points (:func:`sector_fps`);
  the count is ``sum_k min(n_k, ceil(n_k / n * num_keypoints))``, so it can exceed
  ``num_keypoints`` by up to ``num_sectors - 1``, as OpenPCDet's;
* features of each keypoint: the BEV map bilinearly sampled at it (:func:`bilinear_bev`), and a
  :class:`~models.pv_rcnn_pp.vector_pool.VectorPoolMSG` over each configured source (raw points'
  extra columns, sparse stages ``x_conv1..4`` at their voxel centres), each source's support
  points first limited to those near a RoI (OpenPCDet's ``FILTER_NEIGHBOR_WITH_ROI``);
  concatenated (``features_before_fusion``) and fused by Linear + BN + ReLU;
* foreground head: an MLP on the features before fusion, one class-agnostic logit per keypoint;
  targets 1 inside a ground-truth box, ignored inside the box enlarged by ``gt_extra_width``,
  else 0; sigmoid focal loss normalised by the number of positives.
"""
from __future__ import annotations

import math
from typing import Mapping, NamedTuple, Sequence

import torch
from torch import Tensor, nn

from models.encoders.voxelize import voxel_centres
from models.heads.losses import sigmoid_focal_loss
from models.pv_rcnn_pp.vector_pool import VectorPoolMSG
from models.two_stage.ops import farthest_point_sample, points_in_boxes

SPARSE_STRIDES = {"x_conv1": 1, "x_conv2": 2, "x_conv3": 4, "x_conv4": 8}
"""Downsampling of each sparse stage of :class:`models.encoders.voxel.SparseVoxelEncoder`."""


def points_near_rois(points: Tensor, rois: Tensor, radius: float) -> Tensor:
    """(N,) bool: a point counts when its distance to its nearest RoI centre is below that RoI's
    half diagonal plus ``radius`` (OpenPCDet's ``sample_points_with_roi``).

    Args:
        points: (N, 3+); rois: (R, 7).
    """
    if rois.shape[0] == 0 or points.shape[0] == 0:
        return torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
    out = torch.empty(points.shape[0], dtype=torch.bool, device=points.device)
    step = max(1, (1 << 23) // rois.shape[0])
    half_diag = (rois[:, 3:6] / 2).norm(dim=-1)
    for s in range(0, points.shape[0], step):
        dist = (points[s:s + step, None, :3] - rois[None, :, :3]).norm(dim=-1)   # (n, R)
        d, nearest = dist.min(dim=1)
        out[s:s + step] = d < half_diag[nearest] + radius
    return out


def sector_fps(points: Tensor, num_samples: int, num_sectors: int) -> Tensor:
    """Farthest-point sampling within azimuth sectors (OpenPCDet's ``sector_fps``).

    Args:
        points: (N, 3+), N >= 1.
    Returns:
        (K,) int64 indices into ``points``, sector by sector (K described in the module doc).
    """
    size = 2 * math.pi / num_sectors
    sector = ((torch.atan2(points[:, 1], points[:, 0]) + math.pi) / size).floor().clamp(0, num_sectors)
    picked = []
    for k in range(num_sectors):  # a handful of sectors; each FPS is vectorized over its points
        members = torch.nonzero(sector == k).squeeze(1)
        n = members.numel()
        if n:
            take = min(n, math.ceil(n / points.shape[0] * num_samples))
            picked.append(members[farthest_point_sample(points[members], take)])
    if not picked:  # only when every angle is exactly +pi (sector index num_sectors)
        return farthest_point_sample(points, num_samples)
    return torch.cat(picked)


def bilinear_bev(bev: Tensor, x: Tensor, y: Tensor) -> Tensor:
    """Bilinear sample of one frame's (C, H, W) map at fractional cell indices x, y (K,) -> (K, C).

    OpenPCDet's ``bilinear_interpolate_torch``: indices clamped to the map, and weights computed
    from the clamped corners (so outside the map the weights shrink, as theirs do).
    """
    H, W = bev.shape[1:]
    x0, y0 = torch.floor(x).long(), torch.floor(y).long()
    x1, y1 = (x0 + 1).clamp(0, W - 1), (y0 + 1).clamp(0, H - 1)
    x0, y0 = x0.clamp(0, W - 1), y0.clamp(0, H - 1)
    fx0, fx1, fy0, fy1 = x0.to(x), x1.to(x), y0.to(y), y1.to(y)
    flat = bev.flatten(1)                                                     # (C, H*W)

    def at(yy: Tensor, xx: Tensor) -> Tensor:
        return flat[:, yy * W + xx].t()

    return (at(y0, x0) * ((fx1 - x) * (fy1 - y))[:, None] + at(y1, x0) * ((fx1 - x) * (y - fy0))[:, None]
            + at(y0, x1) * ((x - fx0) * (fy1 - y))[:, None] + at(y1, x1) * ((x - fx0) * (y - fy0))[:, None])


class SparseStage(NamedTuple):
    """One sparse stage's non-empty voxels: ``coords`` (V, 4) (batch, z, y, x), ``features`` (V, C)."""

    coords: Tensor
    features: Tensor


class Keypoints(NamedTuple):
    """Keypoints of a batch: ``frame`` (K,), ``xyz`` (K, 3), ``features`` (K, C_fused),
    ``features_before_fusion`` (K, C_cat)."""

    frame: Tensor
    xyz: Tensor
    features: Tensor
    features_before_fusion: Tensor


class VoxelSetAbstraction(nn.Module):
    """Keypoints and their features (see the module doc).

    Args:
        point_cloud_range, voxel_size: the voxelizer's (voxel centres of the sparse stages).
        num_keypoints, num_sectors, sample_radius: SPC (OpenPCDet KITTI: 4096, 6, 1.6 m).
        sources: ordered names among ``bev``, ``raw_points``, ``x_conv1..4``; the features are
            concatenated in this order (OpenPCDet's: bev, then raw_points, then the sparse stages).
        layers: per non-BEV source the :class:`VectorPoolMSG` keywords plus ``roi_radius``
            (``RADIUS_OF_NEIGHBOR_WITH_ROI``) and, for sparse stages, ``input_channels``.
        bev_channels, bev_stride: of the map the ``bev`` source samples (the height-compressed
            encoder output, stride 8).
        num_point_features: columns of a raw point (x, y, z + extra; the extras are the features).
        num_output_features: width after fusion (OpenPCDet: 90).
    Module names follow OpenPCDet's under ``sa_layers`` (a dict by source) and ``fusion``.
    """

    def __init__(self, point_cloud_range: Sequence[float], voxel_size: Sequence[float], num_keypoints: int,
                 sources: Sequence[str], layers: Mapping[str, Mapping], bev_channels: int, bev_stride: int = 8,
                 num_sectors: int = 6, sample_radius: float = 1.6, num_point_features: int = 4,
                 num_output_features: int = 90) -> None:
        super().__init__()
        known = {"bev", "raw_points", *SPARSE_STRIDES}
        bad = [s for s in sources if s not in known]
        if bad:
            raise ValueError(f"pfe.sources: unknown {bad}; choose from {sorted(known)}")
        self.pc_range, self.voxel_size = list(point_cloud_range), list(voxel_size)
        self.num_keypoints, self.num_sectors, self.sample_radius = int(num_keypoints), int(num_sectors), float(sample_radius)
        self.sources, self.bev_stride = list(sources), int(bev_stride)
        self.sa_layers = nn.ModuleDict()
        self.roi_radius: dict[str, float] = {}
        c = 0
        for src in self.sources:
            if src == "bev":
                c += bev_channels
                continue
            if src not in layers:
                raise KeyError(f"pfe.layers has no entry for source {src!r} (has {sorted(layers)})")
            cfg = dict(layers[src])
            self.roi_radius[src] = float(cfg.pop("roi_radius"))
            c_in = num_point_features - 3 if src == "raw_points" else int(cfg.pop("input_channels"))
            self.sa_layers[src] = VectorPoolMSG(c_in, **cfg)
            c += self.sa_layers[src].out_channels
        self.channels_before_fusion = c
        self.fusion = nn.Sequential(nn.Linear(c, num_output_features, bias=False), nn.BatchNorm1d(num_output_features),
                                    nn.ReLU())
        self.out_channels = int(num_output_features)

    def sample(self, points: Sequence[Tensor], rois: Sequence[Tensor]) -> list[Tensor]:
        """Per frame the (K_b, 3) keypoints: SPC around that frame's (R_b, 7) RoIs."""
        out = []
        for pts, r in zip(points, rois):
            near = points_near_rois(pts, r, self.sample_radius)
            # OpenPCDet falls back to the first point when nothing lies near a RoI.
            src = pts[near, :3] if bool(near.any()) else pts[:1, :3]
            out.append(src[sector_fps(src, self.num_keypoints, self.num_sectors)])
        return out

    def _bev(self, bev: Tensor, kps: Sequence[Tensor]) -> Tensor:
        cx, cy = self.voxel_size[0] * self.bev_stride, self.voxel_size[1] * self.bev_stride
        return torch.cat([bilinear_bev(bev[b], (k[:, 0] - self.pc_range[0]) / cx, (k[:, 1] - self.pc_range[1]) / cy)
                          for b, k in enumerate(kps)])

    def _support(self, src: str, points: Sequence[Tensor], sparse: Mapping[str, SparseStage],
                 rois: Sequence[Tensor]) -> tuple[list[Tensor], list[Tensor]]:
        """Per frame the support xyz and features of ``src``, limited to those near a RoI."""
        xyz, feats = [], []
        for b, (pts, r) in enumerate(zip(points, rois)):
            if src == "raw_points":
                p, f = pts[:, :3], pts[:, 3:]
            elif src not in sparse:   # a batch without a voxel: the encoder returns no stages
                p = pts.new_zeros((0, 3))
                f = pts.new_zeros((0, self.sa_layers[src].input_channels))
            else:
                stage = sparse[src]
                mine = stage.coords[:, 0] == b
                stride = SPARSE_STRIDES[src]
                p = voxel_centres(stage.coords[mine], self.pc_range, [v * stride for v in self.voxel_size])
                f = stage.features[mine]
            keep = points_near_rois(p, r, self.roi_radius[src])
            xyz.append(p[keep]), feats.append(f[keep])
        return xyz, feats

    def forward(self, points: Sequence[Tensor], rois: Sequence[Tensor], bev: Tensor,
                sparse: Mapping[str, SparseStage]) -> Keypoints:
        """Args: per-frame raw points (N_b, 4) and RoIs (R_b, 7); the (B, C, H, W) BEV map of the
        ``bev`` source; the sparse stages by name."""
        kps = self.sample(points, rois)
        parts = []
        for src in self.sources:
            if src == "bev":
                parts.append(self._bev(bev, kps))
            else:
                xyz, feats = self._support(src, points, sparse, rois)
                parts.append(self.sa_layers[src](kps, xyz, feats))
        before = torch.cat(parts, dim=1)
        frame = torch.cat([torch.full((len(k),), b, dtype=torch.long, device=bev.device) for b, k in enumerate(kps)])
        return Keypoints(frame, torch.cat(kps), self.fusion(before), before)


def _mlp(c_in: int, widths: Sequence[int], c_out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for w in widths:
        layers += [nn.Linear(c_in, w, bias=False), nn.BatchNorm1d(w), nn.ReLU()]
        c_in = w
    return nn.Sequential(*layers, nn.Linear(c_in, c_out, bias=True))


class KeypointForegroundHead(nn.Module):
    """Class-agnostic keypoint foreground logits (OpenPCDet's ``PointHeadSimple``, ``cls_layers``).

    Args:
        in_channels: width of the keypoint features it reads (before fusion, as the KITTI config).
        fc: hidden widths (OpenPCDet: 256, 256).
        gt_extra_width: (dl, dw, dh) added to each box's size for the ignore band (0.2 m each).
        focal_alpha, focal_gamma: of the sigmoid focal loss (0.25, 2).
        loss_weight: ``point_cls_weight``.
    """

    def __init__(self, in_channels: int, fc: Sequence[int] = (256, 256),
                 gt_extra_width: Sequence[float] = (0.2, 0.2, 0.2), focal_alpha: float = 0.25,
                 focal_gamma: float = 2.0, loss_weight: float = 1.0) -> None:
        super().__init__()
        self.cls_layers = _mlp(in_channels, fc, 1)
        self.gt_extra_width = [float(v) for v in gt_extra_width]
        self.alpha, self.gamma, self.loss_weight = focal_alpha, focal_gamma, loss_weight

    def forward(self, features: Tensor) -> Tensor:
        """(K, C) -> (K,) logits."""
        return self.cls_layers(features)[:, 0]

    @torch.no_grad()
    def targets(self, kp: Keypoints, gt_boxes: Sequence[Tensor]) -> Tensor:
        """(K,) int64: 1 inside a ground-truth box, -1 in its enlarged band, 0 elsewhere."""
        labels = torch.zeros(kp.xyz.shape[0], dtype=torch.long, device=kp.xyz.device)
        extra = kp.xyz.new_tensor(self.gt_extra_width)
        for b, boxes in enumerate(gt_boxes):
            mine = torch.nonzero(kp.frame == b).squeeze(1)
            boxes = boxes.to(kp.xyz)
            if boxes.shape[0] == 0 or mine.numel() == 0:
                continue
            big = torch.cat([boxes[:, :3], boxes[:, 3:6] + extra, boxes[:, 6:7]], dim=1)
            inside = points_in_boxes(kp.xyz[mine], boxes[:, :7]).any(1)
            band = points_in_boxes(kp.xyz[mine], big).any(1) & ~inside
            labels[mine] = inside.long() - band.long()
        return labels

    def loss(self, logits: Tensor, labels: Tensor) -> Tensor:
        """Focal loss over the non-ignored keypoints, summed and divided by max(1, positives)."""
        pos = (labels > 0).float()
        weight = ((labels == 0).float() + pos) / pos.sum().clamp(min=1.0)
        focal = sigmoid_focal_loss(logits[:, None], pos[:, None], self.alpha, self.gamma)[:, 0]
        return (focal * weight).sum() * self.loss_weight
