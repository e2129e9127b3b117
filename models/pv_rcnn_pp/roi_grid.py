"""RoI-grid pooling of PV-RCNN++: the 6 x 6 x 6 grid points of each RoI gather the keypoints'
features with VectorPool (``voxel_random_choice``), as OpenPCDet's ``PVRCNNHead.roi_grid_pool``
(``pcdet/models/roi_heads/pvrcnn_head.py``) with the KITTI PV-RCNN++ ``ROI_GRID_POOL``.

The keypoint features are first weighted by the keypoint foreground score (OpenPCDet:
``point_features * point_cls_scores``), so background keypoints contribute little.
"""
from __future__ import annotations

from typing import Sequence

from torch import Tensor, nn

from models.pv_rcnn_pp.vector_pool import VectorPoolMSG
from models.two_stage.ops import roi_grid_points


class RoIGridPool(nn.Module):
    """(keypoints, scores, RoIs) -> (B, R, G^3, C) grid features.

    Args:
        input_channels: keypoint feature width (the fused width of the keypoint stage).
        grid_size: G (6).
        **pool: :class:`VectorPoolMSG` keywords (groups, msg_post_mlps, num_reduced_channels, ...);
            the aggregation type defaults to ``voxel_random_choice``.
    Exposes ``out_channels`` (C) and ``grid_size``; the pool is ``roi_grid_pool_layer`` (OpenPCDet's
    name, so its weights load one to one).
    """

    def __init__(self, input_channels: int, grid_size: int = 6, **pool) -> None:
        super().__init__()
        pool.setdefault("local_aggregation_type", "voxel_random_choice")
        self.grid_size = int(grid_size)
        self.roi_grid_pool_layer = VectorPoolMSG(input_channels, **pool)
        self.out_channels = self.roi_grid_pool_layer.out_channels

    def forward(self, rois: Tensor, frame: Tensor, xyz: Tensor, features: Tensor) -> Tensor:
        """Args:
            rois: (B, R, 7) RoIs (padded slots included: they pool like any box, as OpenPCDet's).
            frame (K,), xyz (K, 3), features (K, C_in): the keypoints, already score-weighted.
        Returns:
            (B, R, G^3, C).
        """
        B, R = rois.shape[:2]
        grid = roi_grid_points(rois.reshape(-1, rois.shape[-1])[:, :7], self.grid_size).view(B, -1, 3)
        support: Sequence[Tensor] = [xyz[frame == b] for b in range(B)]
        feats: Sequence[Tensor] = [features[frame == b] for b in range(B)]
        pooled = self.roi_grid_pool_layer(list(grid.unbind(0)), support, feats)
        return pooled.view(B, R, self.grid_size ** 3, -1)


__all__ = ["RoIGridPool"]
