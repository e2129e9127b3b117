"""VoxelNet's encoder (Zhou & Tuzel, CVPR 2018): stacked voxel feature encoding -> 3D middle -> BEV.

Per point, 7 features: x, y, z, reflectance and the offset (x, y, z) to the mean of its voxel's
kept points. Each VFE layer is a pointwise ``Linear(no bias) -> BatchNorm1d -> ReLU`` whose
voxel-wise max is concatenated back to every point, so VFE(c_in -> c_out) has c_out / 2 units;
a final pointwise ``Linear -> BN -> ReLU`` (the paper's FCN, 128 -> 128) and a max give one
vector per voxel. Only real points enter the layers (padding rows neither count in the
BatchNorm statistics nor in the max): the re-implementations mask padding after each layer, which
gives the same max; their BN also averages the zeros of the padding rows.

The convolutional middle (paper, section 3.1 "Car detection"): ``Conv3D(128, 64, 3, (2, 1, 1),
(1, 1, 1))``, ``Conv3D(64, 64, 3, 1, (0, 1, 1))``, ``Conv3D(64, 64, 3, (2, 1, 1), (1, 1, 1))``,
each followed by BN and ReLU; its (B, 64, 2, H, W) output is reshaped to (B, 128, H, W) (channel
``c * D + d``, as ``view`` in skyhehe123/VoxelNet-pytorch ``voxelnet.py`` gives it).
Three implementations with one state dict (weights in spconv's (out, kz, ky, kx, in) layout):

* ``"sparse"``: spconv ``SparseConv3d`` (regular, not submanifold, sparse convolutions): the
  dense convolution at every site reachable from an occupied voxel, BN over those sites;
* ``"dense"``: ``F.conv3d`` on the dense grid, the same active sites tracked by a max-pool of the
  occupancy, BN over them and zero elsewhere - the same function as ``"sparse"`` (tested), for
  machines without spconv; on the KITTI grid (10 x 400 x 352 cells, 128 channels: 0.72 GB of
  input a frame, ~109 GFLOP in the three convolutions) it is the slow path;
* ``"dense_all"``: the re-implementations' dense middle, BN over every cell (empty ones too), so
  an empty cell carries relu(beta - gamma * mu / sigma) into the next layer.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.encoders.voxelize import grid_shape_of
from models.types import BEVGrid, Voxels

try:
    import spconv.pytorch as spconv
except ImportError as err:  # spconv is optional: middle="dense" needs none
    spconv = None
    _SPCONV_ERROR = err
else:
    from models.encoders.spconv_shim import apply_spconv_cpu_shim
    apply_spconv_cpu_shim()

MIDDLES = ("sparse", "dense", "dense_all")
# (kernel, stride, padding) along z of the three middle convolutions; x and y: kernel 3, stride 1, pad 1.
_Z_LAYOUT = ((3, 2, 1), (3, 1, 0), (3, 2, 1))


def _bn1d(c: int) -> nn.BatchNorm1d:
    return nn.BatchNorm1d(c, eps=1e-3, momentum=0.01)


def real_rows(voxels: Voxels) -> tuple[Tensor, Tensor]:
    """The kept (non-padding) points: features (R, C) and each one's voxel index (R,)."""
    v, p, c = voxels.features.shape
    keep = (torch.arange(p, device=voxels.features.device)[None, :] < voxels.num_points[:, None]).reshape(-1)
    rows = torch.nonzero(keep).squeeze(1)
    return voxels.features.reshape(v * p, c).index_select(0, rows), torch.div(rows, p, rounding_mode="floor")


def voxelnet_point_features(voxels: Voxels) -> tuple[Tensor, Tensor]:
    """VoxelNet's per-point input: (R, C + 3) = the point's C columns and (x, y, z) minus its
    voxel's point mean, for the R kept points; and their voxel index (R,)."""
    pts, voxel = real_rows(voxels)
    mean = voxels.features[..., :3].sum(dim=1) / voxels.num_points.clamp(min=1).to(pts.dtype)[:, None]
    return torch.cat([pts, pts[:, :3] - mean.index_select(0, voxel)], dim=1), voxel


def voxel_max(x: Tensor, voxel: Tensor, num_voxels: int) -> Tensor:
    """Max over each voxel's rows: (R, C) with voxel ids (R,) -> (V, C); rows are >= 0 (after ReLU),
    so the zero start is neutral."""
    out = x.new_zeros((num_voxels, x.shape[1]))
    return out.scatter_reduce(0, voxel[:, None].expand(-1, x.shape[1]), x, reduce="amax", include_self=True)


class PointwiseFCN(nn.Module):
    """``Linear(no bias) -> BatchNorm1d -> ReLU`` on rows: (R, C_in) -> (R, C_out).

    Named ``linear`` / ``norm`` so that :func:`models.inference.fold_batchnorm` folds it."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=False)
        self.norm = _bn1d(out_channels)

    def forward(self, x: Tensor) -> Tensor:
        return torch.relu(self.norm(self.linear(x)))


class VFELayer(nn.Module):
    """VFE(c_in -> c_out): pointwise FCN to c_out / 2, concatenated with its voxel-wise max:
    rows (R, c_in) -> (R, c_out)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        if out_channels % 2:
            raise ValueError(f"VFE layer out_channels={out_channels} must be even (half pointwise, half the max)")
        self.fcn = PointwiseFCN(in_channels, out_channels // 2)

    def forward(self, x: Tensor, voxel: Tensor, num_voxels: int) -> Tensor:
        y = self.fcn(x)
        return torch.cat([y, voxel_max(y, voxel, num_voxels).index_select(0, voxel)], dim=1)


class StackedVFE(nn.Module):
    """Voxels (V, P, C) -> (V, out_channels): VFE layers, the final FCN, a voxel-wise max.

    Args:
        num_point_features: C, columns of the input points (4: x, y, z, r); VoxelNet adds 3.
        vfe_channels: output widths of the VFE layers (paper: 32, 128).
        out_channels: the final FCN's width (paper: 128).
    """

    def __init__(self, num_point_features: int = 4, vfe_channels: Sequence[int] = (32, 128),
                 out_channels: int = 128) -> None:
        super().__init__()
        if not vfe_channels:
            raise ValueError("vfe_channels must name at least one VFE layer, e.g. [32, 128]")
        widths = [num_point_features + 3, *vfe_channels]
        self.vfe_layers = nn.ModuleList(VFELayer(widths[i], widths[i + 1]) for i in range(len(vfe_channels)))
        self.fcn = PointwiseFCN(widths[-1], out_channels)
        self.out_channels = int(out_channels)

    def forward(self, voxels: Voxels) -> Tensor:
        x, voxel = voxelnet_point_features(voxels)
        n = len(voxels.coords)
        for layer in self.vfe_layers:
            x = layer(x, voxel, n)
        return voxel_max(self.fcn(x), voxel, n)


class DenseConv3dBlock(nn.Sequential):
    """A dense 3D conv + BN + ReLU holding spconv's parameter layout (``0.weight`` (O, kz, ky, kx, I),
    ``1`` BatchNorm1d), so a ``SparseSequential(SparseConv3d, BatchNorm1d, ReLU)``'s state dict loads.

    Call: x (B, C_in, D, H, W), occupancy (B, D, H, W) bool -> (B, C_out, D', H', W') and its
    occupancy. ``bn_over="active"``: BN over sites reachable from occupied inputs, zero elsewhere
    (spconv's ``SparseConv3d``); ``"all"``: BN over every cell.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: tuple[int, int, int],
                 padding: tuple[int, int, int], bn_over: str) -> None:
        weight = _WeightHolder(out_channels, in_channels)
        super().__init__(weight, _bn1d(out_channels), nn.ReLU())
        self.stride, self.padding, self.bn_over = stride, padding, bn_over

    def forward(self, x: Tensor, occupied: Tensor) -> tuple[Tensor, Tensor]:  # type: ignore[override]
        w = self[0].weight.permute(0, 4, 1, 2, 3)                               # -> (O, I, kz, ky, kx)
        y = F.conv3d(x, w, stride=self.stride, padding=self.padding)
        occ = F.max_pool3d(occupied[:, None].to(x.dtype), 3, self.stride, self.padding)[:, 0] > 0
        cl = y.permute(0, 2, 3, 4, 1)                                            # (B, D, H, W, C)
        if self.bn_over == "all":
            out = self[2](self[1](cl.reshape(-1, cl.shape[-1]))).reshape(cl.shape)
        else:
            out = cl.new_zeros(cl.shape).index_put((occ,), self[2](self[1](cl[occ])))
        return out.permute(0, 4, 1, 2, 3), occ


class _WeightHolder(nn.Module):
    """Holds a 3x3x3 conv weight in spconv's (O, kz, ky, kx, I) layout, initialised as spconv does
    (Kaiming-uniform, a = sqrt(5), fan_in = I * 27)."""

    def __init__(self, out_channels: int, in_channels: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(out_channels, 3, 3, 3, in_channels))
        bound = 1.0 / math.sqrt(in_channels * 27)
        nn.init.uniform_(self.weight, -bound, bound)


def middle_depth(nz: int) -> int:
    """Output depth of the three middle convolutions for ``nz`` input z cells."""
    d = nz
    for k, s, p in _Z_LAYOUT:
        d = (d + 2 * p - k) // s + 1
    return d


class VoxelNetEncoder(nn.Module):
    """Voxels -> (B, middle_channels[-1] * D_out, ny, nx) BEV features (VoxelNet's SVFE + middle).

    Args:
        point_cloud_range, voxel_size: as the voxelizer's.
        vfe_channels, vfe_out_channels: :class:`StackedVFE`'s widths (paper: (32, 128), 128).
        middle_channels: outputs of the three middle convolutions (paper: 64, 64, 64).
        middle: ``"sparse"`` (spconv), ``"dense"`` (same function, no spconv) or ``"dense_all"``
            (BN over every cell) - see the module doc.
        num_point_features: columns of the input points.

    Exposes ``out_channels``, ``out_depth`` and ``grid`` (:class:`BEVGrid`, stride 1).
    """

    def __init__(self, point_cloud_range: Sequence[float], voxel_size: Sequence[float],
                 vfe_channels: Sequence[int] = (32, 128), vfe_out_channels: int = 128,
                 middle_channels: Sequence[int] = (64, 64, 64), middle: str = "sparse",
                 num_point_features: int = 4) -> None:
        super().__init__()
        if middle not in MIDDLES:
            raise ValueError(f"VoxelNetEncoder middle={middle!r}; choose one of {list(MIDDLES)}")
        if middle == "sparse" and spconv is None:
            raise ImportError(f"VoxelNetEncoder middle='sparse' needs spconv (pip install 'spconv>=2.3'), "
                              f"or use middle='dense': {_SPCONV_ERROR}")
        if len(middle_channels) != 3:
            raise ValueError(f"middle_channels must list the 3 middle convolutions' widths, got {list(middle_channels)}")
        nz, ny, nx = grid_shape_of(point_cloud_range, voxel_size)
        depth = middle_depth(nz)
        if depth < 1:
            raise ValueError(f"VoxelNet's middle needs at least 3 z cells: point_cloud_range={list(point_cloud_range)} "
                             f"with voxel_size={list(voxel_size)} gives nz={nz}, depth {depth} after the middle")
        self.middle, self.grid_shape, self.out_depth = middle, (nz, ny, nx), depth
        self.vfe = StackedVFE(num_point_features, vfe_channels, vfe_out_channels)
        chans = [vfe_out_channels, *middle_channels]
        for i, (_k, s, p) in enumerate(_Z_LAYOUT):
            stride, pad = (s, 1, 1), (p, 1, 1)
            if middle == "sparse":
                block: nn.Module = spconv.SparseSequential(
                    spconv.SparseConv3d(chans[i], chans[i + 1], 3, stride=stride, padding=pad, bias=False,
                                        indice_key=f"middle{i + 1}"), _bn1d(chans[i + 1]), nn.ReLU())
            else:
                block = DenseConv3dBlock(chans[i], chans[i + 1], stride, pad,
                                         "active" if middle == "dense" else "all")
            self.add_module(f"conv{i + 1}", block)
        self.out_channels = int(middle_channels[-1] * depth)
        self.grid = BEVGrid.from_range(list(point_cloud_range), list(voxel_size), 1)

    def forward(self, voxels: Voxels) -> Tensor:
        nz, ny, nx = self.grid_shape
        b = voxels.batch_size
        if len(voxels.coords) == 0:
            # spconv cannot run on an empty tensor; an empty cloud has an all-zero BEV map (sparse
            # and dense); dense_all would carry BN offsets, but there are no statistics to take.
            return self.vfe.fcn.linear.weight.new_zeros((b, self.out_channels, ny, nx))
        feats = self.vfe(voxels)                                                  # (V, C)
        if self.middle == "sparse":
            x = spconv.SparseConvTensor(feats, voxels.coords.int(), [nz, ny, nx], b)
            dense = self.conv3(self.conv2(self.conv1(x))).dense()                 # (B, C, D, H, W)
        else:
            dense = self._dense_middle(feats, voxels.coords.long(), b)
        return dense.reshape(b, -1, ny, nx)

    def _dense_middle(self, feats: Tensor, coords: Tensor, batch_size: int) -> Tensor:
        """Scatter (V, C) voxel features to (B, C, nz, ny, nx) and run the dense middle."""
        nz, ny, nx = self.grid_shape
        idx = (coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3])
        grid = feats.new_zeros((batch_size, nz, ny, nx, feats.shape[1])).index_put(idx, feats)
        occ = torch.zeros((batch_size, nz, ny, nx), dtype=torch.bool, device=feats.device)
        occ[idx] = True
        x = grid.permute(0, 4, 1, 2, 3)
        for block in (self.conv1, self.conv2, self.conv3):
            x, occ = block(x, occ)
        return x
