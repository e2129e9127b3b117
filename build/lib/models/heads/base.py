"""The contract of a dense BEV head: what the detector calls, and what a new head fills in.

A head maps the backbone's (B, C, H, W) features to raw maps (a head-specific NamedTuple), turns
a batch's ground truth into training targets on its grid, scores its maps against them, and
decodes the best candidates to LiDAR boxes. The anchor, center and bin heads implement it::

    class MyHead(DenseHead):
        def forward(self, features):                    # (B, C, H, W) -> MyOutput
            self.check_grid(features)
            ...
        def assign_targets(self, gt_boxes, gt_labels, device) -> MyTargets: ...
        def loss(self, output, gt_boxes, gt_labels) -> dict[str, Tensor]: ...   # 'loss' is the total
        def decode(self, output, top_k) -> list[Detections]: ...                # before NMS

The detector builds a head as ``head_factory(in_channels=..., grid=..., class_names=...)`` (a
Hydra ``_partial_`` node), so what follows from the backbone is derived, never configured twice.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Sequence

import torch
from torch import Tensor, nn

from models.types import BEVGrid, Detections


class DenseHead(nn.Module, ABC):
    """Base of the dense heads.

    Args:
        grid: the :class:`BEVGrid` of the feature map the head reads (the backbone's output).
        class_names: names of label indices 0..C-1.
    """

    def __init__(self, grid: BEVGrid, class_names: Sequence[str]) -> None:
        super().__init__()
        self.grid, self.class_names, self.num_class = grid, list(class_names), len(class_names)

    def check_grid(self, features: Tensor) -> None:
        """Raise ``ValueError`` when (B, C, H, W) ``features`` are not on the head's grid: a head
        on the wrong grid would place every box in the wrong cell without failing otherwise."""
        if features.shape[-2:] != (self.grid.height, self.grid.width):
            raise ValueError(f"{type(self).__name__}: feature map {tuple(features.shape[-2:])} does not match "
                             f"its grid (H={self.grid.height}, W={self.grid.width})")

    @abstractmethod
    def forward(self, features: Tensor) -> Any:
        """(B, C_in, H, W) BEV features -> the head's raw maps."""

    @abstractmethod
    def assign_targets(self, gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor],
                       device: torch.device) -> Any:
        """Training targets of a batch: per frame (M_b, 7) LiDAR boxes and (M_b,) labels."""

    @abstractmethod
    def loss(self, output: Any, gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor]) -> dict[str, Tensor]:
        """Losses of a batch; key ``'loss'`` holds the total to back-propagate."""

    @abstractmethod
    def decode(self, output: Any, top_k: int) -> list[Detections]:
        """The ``top_k`` best-scored candidate boxes of each frame, before NMS."""
