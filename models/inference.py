"""Inference fast path: BatchNorm folding, channels-last memory, ``inference_mode``, optional bf16.

``InferenceDetector(detector, precision="fp32" | "bf16")`` wraps a trained
:class:`models.detector.Detector` (copied; the original is untouched) for CPU/GPU inference:

* every eval-mode BatchNorm that follows a Conv2d / ConvTranspose2d / Linear is folded into it
  (the network computes the same function with one op fewer per layer);
* BEV tensors and conv weights are channels-last, the layout oneDNN's CPU convolutions run fastest;
* ``torch.inference_mode`` (no autograd bookkeeping);
* ``precision="bf16"`` runs the stages in ``bf16_stages`` (default: the BEV backbone alone,
  nearly all of the FLOPs) under ``torch.autocast(device, torch.bfloat16)`` (AMX on recent x86
  CPUs); the others stay float32. Why not everything: the encoder reads raw coordinates, which
  bf16's 8-bit mantissa rounds to 0.25 m at 40 m, and the head's bin logits and residuals are
  compared at fine resolution; with all three stages in bf16 Pillar-Bin lost 2.2 Car BEV AP on
  the synthetic val split, with encoder + backbone 1.9, with the backbone alone none
  (``results/benchmarks/bf16_ap.md``).

The stage methods (``voxelize``, ``encode``, ``backbone``, ``head``) let the profiler time each stage.
"""
from __future__ import annotations

import contextlib
import copy
from typing import Any, Sequence

import torch
from torch import Tensor, nn

from models.detector import BF16_STAGES, Detector
from models.types import FramePredictions, Voxels

PRECISIONS = ("fp32", "bf16")
DEFAULT_BF16_STAGES = ("backbone",)   # see the module doc


@torch.no_grad()
def _fold_into(layer: nn.Module, bn: nn.Module) -> None:
    """Fold eval-mode ``bn`` into the preceding ``layer`` (in place)."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    shift = bn.bias - bn.running_mean * scale
    w = layer.weight
    if isinstance(layer, nn.ConvTranspose2d):
        w.mul_(scale.view(1, -1, *[1] * (w.dim() - 2)))                    # (in, out, k, k)
    else:
        w.mul_(scale.view(-1, *[1] * (w.dim() - 1)))                       # (out, in, ...)
    bias = layer.bias if layer.bias is not None else torch.zeros_like(scale)
    new_bias = bias * scale + shift
    if layer.bias is None:
        layer.bias = nn.Parameter(new_bias)
    else:
        layer.bias.copy_(new_bias)


_FOLDABLE = (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)
_BN = (nn.BatchNorm1d, nn.BatchNorm2d)


def fold_batchnorm(module: nn.Module) -> int:
    """Fold every BatchNorm directly after a foldable layer, in ``nn.Sequential`` s and in
    modules with ``linear`` + ``norm`` children (PFN layers); the BN becomes Identity.
    Returns the number folded. ``module`` must be in eval mode."""
    if module.training:
        raise ValueError("fold_batchnorm needs an eval-mode module (running statistics are folded)")
    folded = 0
    for parent in module.modules():
        if isinstance(parent, nn.Sequential):
            names = list(parent._modules)
            for a, b in zip(names, names[1:]):
                if isinstance(parent._modules[a], _FOLDABLE) and isinstance(parent._modules[b], _BN):
                    _fold_into(parent._modules[a], parent._modules[b])
                    parent._modules[b] = nn.Identity()
                    folded += 1
        lin, norm = getattr(parent, "linear", None), getattr(parent, "norm", None)
        if isinstance(lin, nn.Linear) and isinstance(norm, _BN):
            _fold_into(lin, norm)
            parent.norm = nn.Identity()
            folded += 1
    return folded


def _prepared_copy(module: nn.Module, fold_bn: bool, channels_last: bool) -> tuple[nn.Module, int]:
    """An eval-mode copy of ``module`` with its BatchNorms folded, in-place ReLUs and channels-last
    2D convolution weights (the layout oneDNN's convolutions run fastest; a convolution given
    channels-last weights returns channels-last maps). Returns it and the number of BNs folded."""
    out = copy.deepcopy(module).eval()
    folded = fold_batchnorm(out) if fold_bn else 0
    for m in out.modules():
        if isinstance(m, nn.ReLU):
            m.inplace = True                                                    # no grad here: save a copy
        if channels_last and isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last)
    return out, folded


def prepare_segmenter(segmenter: nn.Module, fold_bn: bool = True, channels_last: bool = True) -> nn.Module:
    """A segmentation network (:class:`models.segmentation.pillar_seg.PillarSegmenter`) prepared
    as :class:`InferenceDetector` prepares a detector, float32 (copied; the original is untouched),
    so that SeSame's painting is timed on the same fast path as the detector behind it. Its
    classes equal the original's but where folding's float rounding flips a near tie."""
    return _prepared_copy(segmenter, fold_bn, channels_last)[0]


class InferenceDetector(nn.Module):
    """A detector prepared for fast inference (see module doc). Call -> raw head output."""

    def __init__(self, detector: Detector, precision: str = "fp32", fold_bn: bool = True,
                 channels_last: bool = True, bf16_stages: Sequence[str] = DEFAULT_BF16_STAGES) -> None:
        super().__init__()
        if precision not in PRECISIONS:
            raise ValueError(f"precision={precision!r}; choose one of {PRECISIONS}")
        bad = sorted(set(bf16_stages) - set(BF16_STAGES))
        if bad:
            raise ValueError(f"bf16_stages={list(bf16_stages)}: unknown {bad}; choose from {list(BF16_STAGES)}")
        if not isinstance(detector, Detector):
            raise TypeError(f"InferenceDetector prepares a models.detector.Detector (voxelize -> encode -> backbone "
                            f"-> head); {type(detector).__name__} is not one")
        if precision == "bf16":
            detector.check_bf16_stages(bf16_stages, "bf16_stages")
        self.bf16_stages = tuple(bf16_stages)
        self.channels_last = channels_last
        self.detector, self.folded = _prepared_copy(detector, fold_bn, channels_last)
        self.precision = precision

    @property
    def device(self) -> torch.device:
        return next(self.detector.parameters()).device

    def _autocast(self, stage: str) -> contextlib.AbstractContextManager:
        """bf16 autocast for ``stage`` when it is one of ``bf16_stages``, float32 otherwise."""
        bf16 = self.precision == "bf16" and stage in self.bf16_stages
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bf16)

    @torch.inference_mode()
    def voxelize(self, points: Sequence[Tensor]) -> Voxels:
        return self.detector.voxelizer(points)

    @torch.inference_mode()
    def encode(self, voxels: Voxels) -> Tensor:
        with self._autocast("encoder"):
            x = self.detector.encoder(voxels).float()
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    @torch.inference_mode()
    def backbone(self, bev: Tensor) -> Tensor:
        with self._autocast("backbone"):
            return self.detector.backbone(bev)

    @torch.inference_mode()
    def head(self, features: Tensor) -> Any:
        with self._autocast("head"):
            out = self.detector.head(features if "head" in self.bf16_stages else features.float())
        return _to_float(out)

    def forward(self, points: Sequence[Tensor]) -> Any:
        return self.head(self.backbone(self.encode(self.voxelize(points))))

    def predict(self, points: Sequence[Tensor]) -> list[FramePredictions]:
        out = self(points)
        with torch.inference_mode():
            det = self.detector
            return det.postprocess(det.head.decode(out, det.postprocess.pre_nms_top_k))


def _to_float(out: Any) -> Any:
    """Cast the tensors of a head output (a NamedTuple, tuple or tensor) to float32, contiguous."""
    if isinstance(out, Tensor):
        return out.float().contiguous()
    if isinstance(out, tuple) and hasattr(out, "_fields"):
        return type(out)(*[_to_float(v) for v in out])
    if isinstance(out, (tuple, list)):
        return type(out)(_to_float(v) for v in out)
    if isinstance(out, dict):
        return {k: _to_float(v) for k, v in out.items()}
    return out
