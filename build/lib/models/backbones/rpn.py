"""The PointPillars / SECOND region-proposal BEV backbone (OpenPCDet's ``BaseBEVBackbone`` layout).

Level i: a stride-``layer_strides[i]`` 3x3 conv then ``layer_nums[i]`` 3x3 convs (each
conv -> BatchNorm(eps 1e-3) -> ReLU) with ``num_filters[i]`` channels; its output is brought to a
common resolution by a transposed conv of stride ``upsample_strides[i]`` (or a strided conv when
that stride is below 1) with ``num_upsample_filters[i]`` channels; the levels are concatenated.
Parameter names (``blocks.<i>.<j>``, ``deblocks.<i>.<j>``) are OpenPCDet's, so its weights load.
"""
from __future__ import annotations

from fractions import Fraction
from typing import Sequence

import torch
from torch import Tensor, nn


def _conv_bn_relu(conv: nn.Module, channels: int) -> list[nn.Module]:
    return [conv, nn.BatchNorm2d(channels, eps=1e-3, momentum=0.01), nn.ReLU()]


class RPN(nn.Module):
    """(B, in_channels, H, W) -> (B, out_channels, H / stride, W / stride).

    Args:
        in_channels: channels of the encoder's BEV map.
        layer_nums, layer_strides, num_filters: per level (same length).
        upsample_strides, num_upsample_filters: per level; empty for no upsampling (then only
            the last level is returned). Strides may be fractions below 1 (e.g. 0.5).

    Exposes ``in_channels``, ``out_channels``, ``stride`` (output stride w.r.t. the input) and
    ``max_downsample`` (the coarsest level's; input sizes must be multiples of it).
    """

    def __init__(self, in_channels: int, layer_nums: Sequence[int], layer_strides: Sequence[int],
                 num_filters: Sequence[int], upsample_strides: Sequence[float] = (),
                 num_upsample_filters: Sequence[int] = ()) -> None:
        super().__init__()
        if not (len(layer_nums) == len(layer_strides) == len(num_filters)) or not layer_nums:
            raise ValueError(f"layer_nums={list(layer_nums)}, layer_strides={list(layer_strides)} and "
                             f"num_filters={list(num_filters)} must be non-empty and of equal length")
        if len(upsample_strides) != len(num_upsample_filters) or \
                len(upsample_strides) not in (0, len(layer_nums)):
            raise ValueError(f"upsample_strides={list(upsample_strides)} and num_upsample_filters="
                             f"{list(num_upsample_filters)} must both have one entry per level ({len(layer_nums)})")
        self.in_channels = int(in_channels)
        self.stride = self._output_stride(layer_strides, upsample_strides)
        self.max_downsample = int(torch.tensor([int(v) for v in layer_strides]).prod())
        """Downsampling of the coarsest level: input H and W must be multiples of it."""
        c_in = [in_channels, *num_filters[:-1]]
        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        for i, (n, s, c) in enumerate(zip(layer_nums, layer_strides, num_filters)):
            # Index 0 is OpenPCDet's ZeroPad2d(1); the conv pads itself (same result, no copy)
            # and an Identity keeps the parameter names aligned with OpenPCDet's.
            layers: list[nn.Module] = [nn.Identity(),
                                       *_conv_bn_relu(nn.Conv2d(c_in[i], c, 3, stride=s, padding=1, bias=False), c)]
            for _ in range(n):
                layers += _conv_bn_relu(nn.Conv2d(c, c, 3, padding=1, bias=False), c)
            self.blocks.append(nn.Sequential(*layers))
            if upsample_strides:
                u, cu = Fraction(upsample_strides[i]).limit_denominator(16), num_upsample_filters[i]
                if u >= 1:
                    up: nn.Module = nn.ConvTranspose2d(c, cu, int(u), stride=int(u), bias=False)
                else:
                    k = int(1 / u)
                    up = nn.Conv2d(c, cu, k, stride=k, bias=False)
                self.deblocks.append(nn.Sequential(*_conv_bn_relu(up, cu)))
        self.out_channels = int(sum(num_upsample_filters)) if upsample_strides else int(num_filters[-1])

    @staticmethod
    def _output_stride(layer_strides: Sequence[int], upsample_strides: Sequence[float]) -> int:
        """Each level's stride after upsampling; they must agree to be concatenated."""
        down = [Fraction(1)]
        for s in layer_strides:
            down.append(down[-1] * int(s))
        down = down[1:]
        if not upsample_strides:
            return int(down[-1])
        per_level = [d / Fraction(u).limit_denominator(16) for d, u in zip(down, upsample_strides)]
        if len(set(per_level)) != 1 or per_level[0].denominator != 1:
            raise ValueError(f"layer_strides={list(layer_strides)} with upsample_strides={list(upsample_strides)} "
                             f"give levels at strides {[str(p) for p in per_level]}; they must be one integer "
                             f"stride to be concatenated")
        return int(per_level[0])

    def forward(self, x: Tensor) -> Tensor:
        ups = []
        for i, block in enumerate(self.blocks):
            x = block(x)
            if self.deblocks:
                ups.append(self.deblocks[i](x))
        if not self.deblocks:
            return x
        return ups[0] if len(ups) == 1 else torch.cat(ups, dim=1)
