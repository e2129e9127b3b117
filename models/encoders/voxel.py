"""Voxel encoder: mean VFE -> sparse 3D middle (SECOND / OpenPCDet ``VoxelBackBone8x``) -> BEV.

Topology (channels c1..c4, c_out; OpenPCDet's SECOND uses 16, 32, 64, 64, 128):

    SubM(C_in->c1) | SubM(c1) | SpConv s2 (c2), 2x SubM | SpConv s2 (c3), 2x SubM
    | SpConv s2, z unpadded (c4), 2x SubM | SpConv (kz, 1, 1) s(2, 1, 1) (c_out)

each conv followed by BatchNorm1d(eps 1e-3) and ReLU, on a sparse grid of (nz + 1, ny, nx)
cells (OpenPCDet adds one z layer). The result is densified and its depth folded into channels
(OpenPCDet's ``HeightCompression``): (B, c_out * D_out, ny / 8, nx / 8). Module names follow
OpenPCDet's (``conv_input``, ``conv1`` .. ``conv4``, ``conv_out``).

"Lite" variants just pass fewer channels and a coarser voxel size.
"""
from __future__ import annotations

from typing import Any, Sequence

from torch import Tensor, nn

from models.encoders.sparse_rulebook import Rulebook, install_rulebook_replay, plan_rulebook, replaying
from models.encoders.spconv_shim import apply_spconv_cpu_shim
from models.encoders.voxelize import grid_shape_of
from models.types import BEVGrid, Voxels

try:
    import spconv.pytorch as spconv
except ImportError as err:  # spconv is an optional dependency (pip install lidar-bench[spconv])
    spconv = None
    _SPCONV_ERROR = err
else:
    apply_spconv_cpu_shim()
    install_rulebook_replay()


def _bn(c: int) -> nn.BatchNorm1d:
    return nn.BatchNorm1d(c, eps=1e-3, momentum=0.01)


def _block(c_in: int, c_out: int, key: str, kind: str = "subm", stride=1, padding=1, kernel=3):
    if kind == "subm":
        conv = spconv.SubMConv3d(c_in, c_out, kernel, bias=False, indice_key=key)
    else:
        conv = spconv.SparseConv3d(c_in, c_out, kernel, stride=stride, padding=padding, bias=False, indice_key=key)
    return spconv.SparseSequential(conv, _bn(c_out), nn.ReLU())


def _down(d: int, k: int, s: int, p: int) -> int:
    return (d + 2 * p - k) // s + 1


class MeanVFE(nn.Module):
    """Mean of each voxel's points: (V, P, C) with counts (V,) -> (V, C)."""

    def forward(self, voxels: Voxels) -> Tensor:
        n = voxels.num_points.clamp(min=1).to(voxels.features.dtype)[:, None]
        return voxels.features.sum(dim=1) / n


class SparseVoxelEncoder(nn.Module):
    """Voxels -> (B, out_channels, ny / 8, nx / 8) BEV features via spconv.

    Args:
        point_cloud_range, voxel_size: as the voxelizer's.
        channels: (c1, c2, c3, c4) of the four stages.
        out_channels_3d: channels of ``conv_out`` before height compression.
        out_kernel_z, last_pad: ``conv_out``'s z kernel and padding (OpenPCDet: 3 and 0).
        num_point_features: columns of the input points.

    Exposes ``out_channels`` (= out_channels_3d * output depth) and ``grid`` (stride 8).
    """

    bf16 = False
    """spconv's CPU kernels take no bfloat16 features: this stage cannot run under bf16 autocast
    (a detector asked to refuses by name; spconv itself would fail with a bare ``KeyError``)."""

    def __init__(self, point_cloud_range: Sequence[float], voxel_size: Sequence[float],
                 channels: Sequence[int] = (16, 32, 64, 64), out_channels_3d: int = 128,
                 out_kernel_z: int = 3, last_pad: int = 0, num_point_features: int = 4) -> None:
        super().__init__()
        if spconv is None:
            raise ImportError(f"SparseVoxelEncoder needs spconv (pip install 'spconv>=2.3'): {_SPCONV_ERROR}")
        if len(channels) != 4:
            raise ValueError(f"channels must list 4 stage widths, got {list(channels)}")
        nz, ny, nx = grid_shape_of(point_cloud_range, voxel_size)
        if nx % 8 or ny % 8:
            raise ValueError(f"SparseVoxelEncoder downsamples by 8: the grid (ny, nx)=({ny}, {nx}) from "
                             f"point_cloud_range={list(point_cloud_range)}, voxel_size={list(voxel_size)} "
                             f"must be divisible by 8")
        d = nz + 1
        for k, s, p in ((3, 2, 1), (3, 2, 1), (3, 2, 0), (out_kernel_z, 2, last_pad)):
            d = _down(d, k, s, p)
        if d < 1:
            raise ValueError(f"{nz} z cells (+1) shrink to depth {d} through the sparse middle; use smaller "
                             f"z voxels or out_kernel_z=1 (got out_kernel_z={out_kernel_z}, last_pad={last_pad})")
        self.sparse_shape = [nz + 1, ny, nx]
        self.out_depth = d
        c1, c2, c3, c4 = channels
        self.vfe = MeanVFE()
        self.conv_input = spconv.SparseSequential(
            spconv.SubMConv3d(num_point_features, c1, 3, padding=1, bias=False, indice_key="subm1"), _bn(c1), nn.ReLU())
        self.conv1 = spconv.SparseSequential(_block(c1, c1, "subm1"))
        self.conv2 = spconv.SparseSequential(_block(c1, c2, "spconv2", "spconv", 2, 1),
                                             _block(c2, c2, "subm2"), _block(c2, c2, "subm2"))
        self.conv3 = spconv.SparseSequential(_block(c2, c3, "spconv3", "spconv", 2, 1),
                                             _block(c3, c3, "subm3"), _block(c3, c3, "subm3"))
        self.conv4 = spconv.SparseSequential(_block(c3, c4, "spconv4", "spconv", 2, (0, 1, 1)),
                                             _block(c4, c4, "subm4"), _block(c4, c4, "subm4"))
        self.conv_out = spconv.SparseSequential(
            spconv.SparseConv3d(c4, out_channels_3d, (out_kernel_z, 1, 1), stride=(2, 1, 1), padding=last_pad,
                                bias=False, indice_key="spconv_down2"), _bn(out_channels_3d), nn.ReLU())
        self.out_channels = int(out_channels_3d * d)
        self.grid = BEVGrid.from_range(list(point_cloud_range), list(voxel_size), 8)

    def forward(self, voxels: Voxels) -> Tensor:
        return self.forward_multi_scale(voxels)[0]

    def _stages(self) -> tuple[nn.Module, ...]:
        """The sparse stages in the order the forward runs them (the rulebook is planned along it)."""
        return (self.conv_input, self.conv1, self.conv2, self.conv3, self.conv4, self.conv_out)

    def plan(self, voxels: Voxels) -> Rulebook | None:
        """The rulebook this encoder's forward builds for ``voxels`` (None for an empty batch),
        computed without running a layer: what a loader worker can do ahead of the step
        (:mod:`models.encoders.sparse_rulebook`). Depends on no weight, only on geometry."""
        if len(voxels.coords) == 0:
            return None
        layers = [m for st in self._stages() for m in st.modules() if isinstance(m, spconv.conv.SparseConvolution)]
        return plan_rulebook(layers, voxels.coords, voxels.batch_size, self.sparse_shape)

    def forward_multi_scale(self, voxels: Voxels) -> tuple[Tensor, dict[str, Any]]:
        """The BEV map of :meth:`forward` and the sparse stages it came through.

        Returns:
            (B, out_channels, ny / 8, nx / 8) BEV features, and ``{"x_conv1": ..., "x_conv4": ...}``
            spconv ``SparseConvTensor`` s (``.indices`` (V, 4) batch, z, y, x; ``.features`` (V, c_k))
            at strides 1, 2, 4, 8 (what PV-RCNN's keypoint stage reads); empty for an empty batch.
        """
        ny, nx = self.sparse_shape[1] // 8, self.sparse_shape[2] // 8
        if len(voxels.coords) == 0:
            # spconv cannot run on an empty tensor; an empty cloud has an all-zero BEV map.
            w = self.conv_input[0].weight
            return w.new_zeros((voxels.batch_size, self.out_channels, ny, nx)), {}
        # With a rulebook planned ahead, its first call checks these coords against the plan's.
        x = spconv.SparseConvTensor(self.vfe(voxels), voxels.coords.int(), self.sparse_shape, voxels.batch_size)
        stages = {}
        with replaying(voxels.rulebook):
            x = self.conv_input(x)
            for k in range(1, 5):
                x = getattr(self, f"conv{k}")(x)
                stages[f"x_conv{k}"] = x
            x = self.conv_out(x)
        dense = x.dense()                                                     # (B, C, D, H, W)
        b, c, d, h, w = dense.shape
        return dense.reshape(b, c * d, h, w), stages
