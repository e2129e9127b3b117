"""A detector is an explicit composition of five stages, each chosen in config.

    Voxelizer -> encoder -> backbone -> head -> PostProcessor

Each stage is a plain ``nn.Module`` with a typed signature (see :mod:`models.types`), so a
reader can see what flows where and the profiler can time each stage on its own.
"""
from __future__ import annotations

import copy
from typing import Any, Callable, Sequence

import torch
from torch import Tensor, nn

from models.types import BEVGrid, FramePredictions, Voxels

BF16_STAGES = ("encoder", "backbone", "head")
"""The stages a detector can run in bf16, training (``train.speed.bf16_stages``) or inference."""


class TrainSpeedStages:
    """Training-speed options of a detector's stages (set by ``bench.loop.train_speed.apply``):
    in training mode the stages named in ``train_bf16_stages`` run under CPU bf16 autocast and
    the BEV map is channels-last. Class defaults keep them off, so eval, inference and state
    dicts are unchanged. ``train_bf16_capable``: the stages a detector routes through
    :meth:`_run` (``apply`` refuses others by name rather than ignore them)."""

    train_bf16_stages: tuple[str, ...] = ()
    train_channels_last: bool = False
    train_bf16_capable: tuple[str, ...] = BF16_STAGES
    training: bool

    def check_bf16_stages(self, stages: Sequence[str], key: str) -> None:
        """Raise ``ValueError`` naming ``key`` when ``stages`` holds one this detector cannot run in bf16."""
        outside = [st for st in stages if st not in self.train_bf16_capable]
        if outside:
            encoder = getattr(self, "encoder", None)
            who = type(self).__name__ + (f" (encoder {type(encoder).__name__})" if encoder is not None else "")
            raise ValueError(f"{key}={list(stages)}: {who} cannot run {outside} in bf16; its bf16 stages are "
                             f"{list(self.train_bf16_capable)}")

    def _run(self, stage: str, module: Callable[[Any], Any], x: Any) -> Any:
        """``module(x)``, under bf16 autocast when ``stage`` is set so; its output back in float32."""
        if not (self.training and stage in self.train_bf16_stages):
            return module(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return _float_output(module(x))

    def _bev_layout(self, bev: Tensor) -> Tensor:
        """The BEV map in channels-last memory format when training with that option."""
        if self.training and self.train_channels_last:
            return bev.contiguous(memory_format=torch.channels_last)
        return bev

    def preparer(self, training: bool = True) -> "InputPreparer":
        """The part of this detector's forward that uses no weight (voxelize; a sparse encoder's
        rulebook), as a callable a loader worker can run ahead of the step; pass its
        :class:`Voxels` to ``loss(..., voxels=...)``. ``training``: the voxelizer's mode (its
        voxel cap differs), a copy's, so the detector's own mode does not matter."""
        return InputPreparer(copy.deepcopy(self.voxelizer).train(training), self.encoder)


class InputPreparer:
    """Clouds -> :class:`Voxels` with, for an encoder that plans one (``encoder.plan``, spconv's
    :class:`models.encoders.voxel.SparseVoxelEncoder`), the rulebook its forward would build.

    What :meth:`TrainSpeedStages.preparer` returns; picklable with the encoder it plans for.
    """

    def __init__(self, voxelizer: nn.Module, encoder: nn.Module) -> None:
        self.voxelizer = voxelizer
        self.plan = getattr(encoder, "plan", None)

    @torch.no_grad()
    def __call__(self, points: Sequence[Tensor]) -> Voxels:
        voxels = self.voxelizer(points)
        return voxels._replace(rulebook=self.plan(voxels)) if self.plan is not None else voxels


class Detector(TrainSpeedStages, nn.Module):
    """voxelize -> encode -> BEV backbone -> dense head -> post-process.

    Args:
        class_names: names of label indices 0..C-1.
        voxelizer: points -> :class:`Voxels`.
        encoder: :class:`Voxels` -> (B, C_enc, H, W) BEV features; exposes ``out_channels``
            and ``grid`` (a :class:`BEVGrid` of its output).
        backbone: (B, C_enc, H, W) -> (B, C_bb, H / s, W / s); exposes ``in_channels``,
            ``out_channels`` and ``stride`` s. A factory (Hydra ``_partial_``) is built with
            ``in_channels=encoder.out_channels``, so the width is derived, not configured twice.
        head: a factory (Hydra ``_partial_``) returning a :class:`DenseHead`.
        postprocess: candidates -> :class:`FramePredictions`.

    Construction checks that the stages agree (encoder channels = backbone input channels; the
    encoder's grid divisible by the backbone's downsampling; the head's grid, when it exposes
    one, equal to the backbone's output grid) and raises ``ValueError`` naming the values.
    ``grid`` is the :class:`BEVGrid` of the backbone's output; ``bev_features(points)`` runs up
    to the backbone (what the head reads).
    """

    def __init__(self, class_names: Sequence[str], voxelizer: nn.Module, encoder: nn.Module,
                 backbone: nn.Module | Callable[..., nn.Module], head: Callable[..., nn.Module],
                 postprocess: nn.Module, name: str = "detector") -> None:
        super().__init__()
        backbone = fit_backbone(backbone, encoder)
        g = encoder.grid
        self.name = name
        self.class_names = list(class_names)
        self.voxelizer, self.encoder, self.backbone = voxelizer, encoder, backbone
        grid = BEVGrid(g.x_min, g.y_min, g.x_max, g.y_max, g.cell_x * backbone.stride,
                       g.cell_y * backbone.stride, g.width // backbone.stride, g.height // backbone.stride)
        self.grid = grid
        """:class:`BEVGrid` of the backbone's output, the map the head reads."""
        self.head = head(in_channels=backbone.out_channels, grid=grid, class_names=self.class_names)
        head_grid = getattr(self.head, "grid", grid)
        if tuple(head_grid) != tuple(grid):
            raise ValueError(f"head grid {head_grid} does not match the backbone's output grid {grid}")
        self.postprocess = postprocess

    @property
    def train_bf16_capable(self) -> tuple[str, ...]:  # type: ignore[override]
        """Every stage, but the encoder only where it can run in bf16 (not spconv's)."""
        return BF16_STAGES if getattr(self.encoder, "bf16", True) else BF16_STAGES[1:]

    def bev_features(self, points: Sequence[Tensor], voxels: Voxels | None = None) -> Tensor:
        """Backbone output (B, C_bb, H, W) for a batch of clouds (N_i, 4) (what the head reads);
        ``voxels``: the clouds' voxels prepared ahead (:meth:`preparer`), else voxelized here."""
        voxels = self.voxelizer(points) if voxels is None else voxels
        if not (self.train_bf16_stages or self.train_channels_last):
            return self.backbone(self.encoder(voxels))
        bev = self._run("encoder", self.encoder, voxels)
        return self._run("backbone", self.backbone, self._bev_layout(bev))

    def forward(self, points: Sequence[Tensor], voxels: Voxels | None = None) -> Any:
        """Raw head output for a batch of clouds, each (N_i, 4) in the LiDAR frame."""
        return self._run("head", self.head, self.bev_features(points, voxels))

    def loss(self, points: Sequence[Tensor], gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor],
             voxels: Voxels | None = None) -> dict[str, Tensor]:
        return self.head.loss(self(points, voxels), gt_boxes, gt_labels)

    @torch.no_grad()
    def predict(self, points: Sequence[Tensor]) -> list[FramePredictions]:
        return self.postprocess(self.head.decode(self(points), self.postprocess.pre_nms_top_k))


def fit_backbone(backbone: nn.Module | Callable[..., nn.Module], encoder: nn.Module) -> nn.Module:
    """The backbone built for (or checked against) ``encoder``: its input width must be the
    encoder's output width, and its levels must tile the encoder's grid exactly, or the grid of
    the maps it returns would not be the one derived from it."""
    if not isinstance(backbone, nn.Module):
        backbone = _build_backbone(backbone, encoder.out_channels)
    if encoder.out_channels != backbone.in_channels:
        raise ValueError(f"encoder.out_channels={encoder.out_channels} does not match "
                         f"backbone.in_channels={backbone.in_channels}")
    g, down = encoder.grid, int(getattr(backbone, "max_downsample", backbone.stride))
    if g.width % down or g.height % down:
        raise ValueError(f"encoder grid (H={g.height}, W={g.width}) is not divisible by the backbone's "
                         f"downsampling {down} (stride {backbone.stride}); change point_cloud_range, "
                         f"voxel_size or the backbone's layer_strides")
    return backbone


def _build_backbone(factory: Callable[..., nn.Module], in_channels: int) -> nn.Module:
    """``factory(in_channels=...)``; a width the factory already holds must agree (a config that
    still says ``in_channels`` and disagrees is an error, not silently overridden)."""
    given = getattr(factory, "keywords", {}).get("in_channels")
    if given is not None and int(given) != int(in_channels):
        raise ValueError(f"encoder.out_channels={in_channels} does not match backbone.in_channels={given} "
                         f"(leave backbone.in_channels out: the detector derives it)")
    return factory(**({} if given is not None else {"in_channels": in_channels}))


def _float_output(out: Any) -> Any:
    """A head output (NamedTuple, tuple or tensor) with its tensors cast to float32, so the
    losses are computed in float32 whatever precision the head ran in."""
    if isinstance(out, Tensor):
        return out.float()
    if isinstance(out, tuple) and hasattr(out, "_fields"):
        return type(out)(*[_float_output(v) for v in out])
    if isinstance(out, (tuple, list)):
        return type(out)(_float_output(v) for v in out)
    if isinstance(out, dict):
        return {k: _float_output(v) for k, v in out.items()}
    return out
