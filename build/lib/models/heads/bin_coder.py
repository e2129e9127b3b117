"""Bin + residual coding of Pillar-Bin's box parameters: the one home for it.

Pillar-Bin (Drones 2025, 9, 686, Sec. 2.1.3 and Algorithm 1) replaces direct regression of the
box parameters by *interval discretisation*: a parameter is first classified into one of a set
of predefined intervals ("bins") and only the *residual* inside the chosen bin is regressed,
so that the network's regression target is small and bounded. Decoding is
``bin centre + residual``. This module encodes ground truth into (bin index, residual) and
decodes (bin index, residual) back to metres / radians; it holds no learnable state.

Parameters and their bins (LiDAR frame, boxes ``(x, y, z, l, w, h, yaw)``, see
:mod:`bench.geometry.boxes`):

* **x / y offset** of the object centre from a BEV cell centre, in ``[-search_range,
  +search_range]``: ``n_xy = 2 * search_range / bin_width`` bins of width ``bin_width``.
  Bin ``i`` has centre ``-search_range + (i + 0.5) * bin_width``; the residual is
  ``(offset - centre) / bin_width`` in ``[-0.5, 0.5]``.
* **yaw** over the full turn ``[0, 2 pi)``: ``n_yaw = 360 / bin_yaw`` bins; bin ``i`` has centre
  ``(i + 0.5) * bin_yaw``; the residual is normalised by the bin size, in ``[-0.5, 0.5)``.
  A full turn (not half a turn) is binned so the heading's direction is part of the bin class
  and no separate direction classifier is needed.
* **size** ``(l, w, h)``: with templates on, one of ``K`` per-class size templates is chosen
  (the template nearest in log-size), and the residual is the log-ratio
  ``log(size / template)``; with templates off the target is ``log(size)`` itself.
* **z** is regressed directly (metres, the box's geometric centre): no bins.

All functions are vectorised over any leading shape and run on any device.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from bench.geometry.boxes import limit_period

_TWO_PI = 2.0 * math.pi


def _bin_count(span: float, width: float, what: str) -> int:
    """``span / width`` as an int, or a ValueError naming the config keys when it is not one."""
    if width <= 0 or span <= 0:
        raise ValueError(f"{what}: span {span} and bin width {width} must be positive")
    n = span / width
    if abs(n - round(n)) > 1e-6 or round(n) < 1:
        raise ValueError(f"{what}: span {span} is not a whole number of bins of width {width} ({n:.4f})")
    return int(round(n))


@dataclass(frozen=True)
class BinCoder:
    """Encode / decode Pillar-Bin's x, y, yaw and size bins.

    Args:
        bin_width: x / y bin width, metres (the paper's default 0.2).
        search_range: half-width of the x / y offset range, metres (default 0.6).
        bin_yaw: yaw bin size, degrees (default 15).
    """

    bin_width: float = 0.2
    search_range: float = 0.6
    bin_yaw: float = 15.0

    def __post_init__(self) -> None:
        # Validate once, so a bad ablation point fails at build time naming its keys.
        _bin_count(2 * self.search_range, self.bin_width, "model.head.search_range / bin_width")
        _bin_count(360.0, self.bin_yaw, "model.head.bin_yaw")

    @property
    def num_xy_bins(self) -> int:
        """``n_xy = 2 * search_range / bin_width``."""
        return _bin_count(2 * self.search_range, self.bin_width, "model.head.search_range / bin_width")

    @property
    def num_yaw_bins(self) -> int:
        """``n_yaw = 360 / bin_yaw``."""
        return _bin_count(360.0, self.bin_yaw, "model.head.bin_yaw")

    @property
    def yaw_bin_size(self) -> float:
        """Yaw bin size in radians."""
        return math.radians(self.bin_yaw)

    # --- x / y offsets -------------------------------------------------------------------
    def encode_offset(self, offset: Tensor) -> tuple[Tensor, Tensor]:
        """Offsets (...,) metres in ``[-search_range, search_range]`` -> (bin (...,) int64,
        residual (...,) in ``[-0.5, 0.5]``, units of ``bin_width``).

        Offsets outside the range are clamped into the outer bins (their residual then exceeds
        0.5 in magnitude, so decoding still returns them exactly).
        """
        n = self.num_xy_bins
        idx = torch.floor((offset + self.search_range) / self.bin_width).long().clamp_(0, n - 1)
        return idx, (offset - self.offset_bin_centre(idx)) / self.bin_width

    def offset_bin_centre(self, idx: Tensor) -> Tensor:
        """Centre (metres) of x / y bins ``idx`` (...,) int64."""
        return -self.search_range + (idx.to(torch.float32) + 0.5) * self.bin_width

    def decode_offset(self, idx: Tensor, residual: Tensor) -> Tensor:
        """(bin (...,), residual (...,)) -> offset (...,) metres: bin centre + residual."""
        return self.offset_bin_centre(idx).to(residual) + residual * self.bin_width

    # --- yaw -----------------------------------------------------------------------------
    def encode_yaw(self, yaw: Tensor) -> tuple[Tensor, Tensor]:
        """Yaw (...,) radians, any period -> (bin (...,) int64 in ``[0, n_yaw)``,
        residual (...,) in ``[-0.5, 0.5)``, units of the bin size)."""
        size, n = self.yaw_bin_size, self.num_yaw_bins
        wrapped = limit_period(yaw, offset=0.0, period=_TWO_PI)           # [0, 2 pi)
        idx = torch.floor(wrapped / size).long().clamp_(0, n - 1)
        return idx, (wrapped - self.yaw_bin_centre(idx).to(wrapped)) / size

    def yaw_bin_centre(self, idx: Tensor) -> Tensor:
        """Centre (radians) of yaw bins ``idx`` (...,) int64."""
        return (idx.to(torch.float32) + 0.5) * self.yaw_bin_size

    def decode_yaw(self, idx: Tensor, residual: Tensor) -> Tensor:
        """(bin, residual) -> yaw (...,) radians wrapped into ``[-pi, pi)``."""
        yaw = self.yaw_bin_centre(idx).to(residual) + residual * self.yaw_bin_size
        return limit_period(yaw, offset=0.5, period=_TWO_PI)


def encode_size(size: Tensor, templates: Tensor | None) -> tuple[Tensor | None, Tensor]:
    """Sizes -> (template index, log residual).

    Args:
        size: (..., 3) ``(l, w, h)`` metres, positive.
        templates: (..., K, 3) the size templates of each size's class (broadcast against
            ``size``), or None when templates are off.
    Returns:
        ``(idx (...,) int64, residual (..., 3) = log(size / templates[idx]))``, or with templates
        off ``(None, log(size))``. The nearest template in L1 log-size distance is chosen, which
        is the choice that makes the residual smallest.
    """
    log_size = torch.log(size.clamp_min(1e-3))
    if templates is None:
        return None, log_size
    log_t = torch.log(templates)                                           # (..., K, 3)
    ratio = log_size[..., None, :] - log_t                                  # (..., K, 3)
    idx = ratio.abs().sum(-1).argmin(-1)                                    # (...,)
    residual = torch.gather(ratio, -2, idx[..., None, None].expand(*idx.shape, 1, 3)).squeeze(-2)
    return idx, residual


def decode_size(idx: Tensor | None, residual: Tensor, templates: Tensor | None) -> Tensor:
    """Inverse of :func:`encode_size`: ``templates[idx] * exp(residual)`` or ``exp(residual)``.

    Args:
        idx: (...,) int64 template index, or None when templates are off.
        residual: (..., 3) log residual.
        templates: (..., K, 3) broadcast like in :func:`encode_size`, or None.
    Returns:
        (..., 3) ``(l, w, h)`` metres.
    """
    if templates is None or idx is None:
        return torch.exp(residual)
    templates = templates.expand(*idx.shape, *templates.shape[-2:])
    chosen = torch.gather(templates, -2, idx[..., None, None].expand(*idx.shape, 1, 3)).squeeze(-2)
    return chosen.to(residual) * torch.exp(residual)
