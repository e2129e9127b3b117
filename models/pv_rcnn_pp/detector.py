"""PV-RCNN++ (Shi et al., IJCV 2022) as OpenPCDet builds it (``pcdet/models/detectors/pv_rcnn_plusplus.py``,
KITTI config ``tools/cfgs/kitti_models/pv_rcnn_plusplus_reproduced_by_community.yaml``)::

    points ─ Voxelizer ─ SparseVoxelEncoder ─┬─ BEV (B, 256, H, W) ─ RPN ─ CenterHead ─ proposals (RoIs)
                                             └─ sparse stages x_conv1..4
    RoIs (training: sampled 128 a frame) ─ SPC keypoints ─ VectorPool features (BEV, x_conv3, x_conv4,
    raw points) ─ keypoint foreground head ─ RoI-grid pooling (6^3 points a RoI) ─ RoI head
    ─ refined boxes, IoU-guided scores ─ PostProcessor

The first stage is the harness's own voxelizer, sparse encoder, RPN and center head; the
two-stage parts (proposal layer, RoI target sampling, RoI head) are :mod:`models.two_stage`'s;
the keypoint stage and the RoI-grid pooling are this package's.

The loop calls every detector the same way: ``loss(points, gt_boxes, gt_labels)`` (``'loss'``
the total: center head + keypoint head + RoI head) and ``predict(points)``;
``predict_with_proposals`` also returns the first stage's RoIs (the recall-vs-RoIs study).
``profile_stages`` names the stages :mod:`bench.loop.timing` times one by one.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import torch
from torch import Tensor, nn

from models.detector import TrainSpeedStages, _build_backbone
from models.pv_rcnn_pp.keypoints import Keypoints, SparseStage
from models.two_stage.proposals import RoIs
from models.types import BEVGrid, Detections, FramePredictions, Voxels


class FirstStage(NamedTuple):
    """What the first stage hands on: the encoder's BEV map (B, C, H, W) (the keypoints' ``bev``
    source), its sparse stages, and the center head's raw maps."""

    bev: Tensor
    sparse: dict[str, SparseStage]
    head: Any


class SecondStage(NamedTuple):
    """RoIs (B, R, 7) refined, the keypoints, their foreground logits (K,), the RoI head output."""

    rois: RoIs
    keypoints: Keypoints
    keypoint_logits: Tensor
    head: Any


def crop_xy(points: Tensor, point_cloud_range: Sequence[float]) -> Tensor:
    """Points whose x, y lie in the range, bounds included (OpenPCDet's ``mask_points_by_range``,
    the crop its data pipeline applies before the network sees raw points)."""
    x0, y0, _, x1, y1, _ = point_cloud_range
    keep = (points[:, 0] >= x0) & (points[:, 0] <= x1) & (points[:, 1] >= y0) & (points[:, 1] <= y1)
    return points[keep]


class PVRCNNPlusPlus(TrainSpeedStages, nn.Module):
    """PV-RCNN++ (see the module doc). Factories are Hydra ``_partial_`` nodes, built with the
    widths derived from the stage before.

    Args:
        class_names: names of label indices 0..C-1.
        point_cloud_range: the detector's range (raw points are cropped to it, as OpenPCDet's).
        voxelizer, encoder: as :class:`models.detector.Detector`'s; the encoder must offer
            ``forward_multi_scale`` (:class:`models.encoders.voxel.SparseVoxelEncoder`).
        backbone: RPN factory (``in_channels`` = the encoder's width).
        head: center-head factory (``in_channels``, ``grid``, ``class_names``).
        proposals: :class:`models.two_stage.proposals.ProposalLayer` (NMS, top-N; train / test).
        pfe: keypoint-stage factory (:class:`VoxelSetAbstraction`, given ``bev_channels``).
        point_head: keypoint foreground head factory (given ``in_channels``).
        roi_pool: :class:`RoIGridPool` factory (given ``input_channels``, the fused keypoint width).
        roi_head: :class:`models.two_stage.roi_head.RoIHead` factory (given ``in_channels`` = the
            pooled width, ``grid_size`` and ``class_names``); it holds the RoI target sampler.
        postprocess: :class:`models.postprocess.PostProcessor` of the refined boxes.
    """

    def __init__(self, class_names: Sequence[str], point_cloud_range: Sequence[float], voxelizer: nn.Module,
                 encoder: nn.Module, backbone: Callable[..., nn.Module], head: Callable[..., nn.Module],
                 proposals: nn.Module, pfe: Callable[..., nn.Module], point_head: Callable[..., nn.Module],
                 roi_pool: Callable[..., nn.Module], roi_head: Callable[..., nn.Module],
                 postprocess: nn.Module, name: str = "pv_rcnn_pp") -> None:
        super().__init__()
        if not hasattr(encoder, "forward_multi_scale"):
            raise ValueError(f"PV-RCNN++ reads the sparse stages: encoder {type(encoder).__name__} has no "
                             f"forward_multi_scale (use models.encoders.voxel.SparseVoxelEncoder)")
        self.name, self.class_names = name, list(class_names)
        self.point_cloud_range = [float(v) for v in point_cloud_range]
        self.voxelizer, self.encoder = voxelizer, encoder
        self.backbone = backbone if isinstance(backbone, nn.Module) else _build_backbone(backbone, encoder.out_channels)
        g = encoder.grid
        s = self.backbone.stride
        self.grid = BEVGrid(g.x_min, g.y_min, g.x_max, g.y_max, g.cell_x * s, g.cell_y * s, g.width // s, g.height // s)
        """:class:`BEVGrid` of the backbone's output, the map the center head reads."""
        self.head = head(in_channels=self.backbone.out_channels, grid=self.grid, class_names=self.class_names)
        self.proposals = proposals
        self.pfe = pfe(bev_channels=encoder.out_channels)
        self.point_head = point_head(in_channels=self.pfe.channels_before_fusion)
        self.roi_pool = roi_pool(input_channels=self.pfe.out_channels)
        self.roi_head = roi_head(in_channels=self.roi_pool.out_channels, grid_size=self.roi_pool.grid_size,
                                 class_names=self.class_names)
        self.postprocess = postprocess

    # The training-speed options reach the first stage's 2D part (RPN and center head, the
    # largest part of a step); the sparse encoder and the point stages stay float32.
    train_bf16_capable = ("backbone", "head")

    # -- stages -------------------------------------------------------------------------------
    def first_stage(self, points: Sequence[Tensor], voxels: Voxels | None = None) -> FirstStage:
        """Voxelize (unless ``voxels`` were prepared ahead), sparse encoder (keeping its
        stages), RPN, center head."""
        bev, stages = self.encoder.forward_multi_scale(self.voxelizer(points) if voxels is None else voxels)
        sparse = {k: SparseStage(v.indices.long(), v.features) for k, v in stages.items()}
        rpn = self._run("backbone", self.backbone, self._bev_layout(bev))
        return FirstStage(bev, sparse, self._run("head", self.head, rpn))

    def propose(self, first: FirstStage, num_rois: int | None = None) -> RoIs:
        """The center head's candidates -> RoIs (NMS, top-N of the current mode, or ``num_rois``)."""
        # As many peaks as the proposal layer's pre-NMS count of the current mode.
        numbers = self.proposals.train_numbers if self.proposals.training else self.proposals.test_numbers
        return self.proposals(self.head.decode(first.head, numbers[0]), num_rois=num_rois)

    def second_stage(self, points: Sequence[Tensor], first: FirstStage, rois: RoIs) -> SecondStage:
        """Keypoints around the RoIs, their features and foreground logits, RoI-grid pooling, RoI head."""
        clouds = [crop_xy(p, self.point_cloud_range) for p in points]
        clouds = [c if len(c) else c.new_zeros((1, c.shape[1])) for c in clouds]   # an empty frame
        frame_rois = [self._sampling_rois(rois, b) for b in range(len(clouds))]
        kp = self.pfe(clouds, frame_rois, first.bev, first.sparse)
        logits = self.point_head(kp.features_before_fusion)
        weighted = kp.features * torch.sigmoid(logits)[:, None]
        pooled = self.roi_pool(rois.boxes, kp.frame, kp.xyz, weighted)             # (B, R, G^3, C)
        # (B*R, C, G^3), channel-major per RoI as OpenPCDet's permute(0, 2, 1) before the FCs.
        return SecondStage(rois, kp, logits, self.roi_head(pooled.flatten(0, 1).transpose(1, 2)))

    @staticmethod
    def _sampling_rois(rois: RoIs, b: int) -> Tensor:
        """Frame b's valid RoIs (R_b, 7); a frame without one gets a single zero box, as OpenPCDet's
        ``reorder_rois_for_refining`` pads ("at least one faked roi")."""
        boxes = rois.boxes[b][rois.valid[b]]
        return boxes if len(boxes) else rois.boxes.new_zeros((1, 7))

    # -- the loop's interface -----------------------------------------------------------------
    def forward(self, points: Sequence[Tensor], num_rois: int | None = None) -> SecondStage:
        """Both stages on a batch of clouds (N_i, 4) (no targets: training uses :meth:`loss`);
        ``num_rois`` refines only the first K RoIs (the AP-at-K study) instead of the mode's count."""
        first = self.first_stage(points)
        return self.second_stage(points, first, self.propose(first, num_rois))

    def loss(self, points: Sequence[Tensor], gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor],
             voxels: Voxels | None = None) -> dict[str, Tensor]:
        """'loss' = center head + keypoint foreground + RoI head (OpenPCDet's ``get_training_loss``);
        also each part and its own terms. ``voxels``: prepared ahead (``preparer``), or None."""
        first = self.first_stage(points, voxels)
        rpn = self.head.loss(first.head, gt_boxes, gt_labels)
        rois = self.propose(first)
        targets = self.roi_head.assign_targets(rois, gt_boxes, gt_labels)
        second = self.second_stage(points, first, targets.rois)
        kp_labels = self.point_head.targets(second.keypoints, gt_boxes)
        loss_point = self.point_head.loss(second.keypoint_logits, kp_labels)
        rcnn = self.roi_head.loss(second.head, targets)
        out = {"loss": rpn["loss"] + loss_point + rcnn["loss"], "loss_rpn": rpn["loss"], "loss_point": loss_point,
               "loss_rcnn": rcnn["loss"]}
        out.update({f"rpn_{k}": v for k, v in rpn.items() if k != "loss"})
        out.update({f"rcnn_{k}": v for k, v in rcnn.items() if k != "loss"})
        return out

    def _detections(self, second: SecondStage) -> list[Detections]:
        return self.roi_head.decode(second.head, second.rois)

    @torch.no_grad()
    def predict_with_proposals(self, points: Sequence[Tensor],
                               num_rois: int | None = None) -> tuple[list[FramePredictions], RoIs]:
        """Final predictions and the first stage's RoIs they refine (the test-mode count, or ``num_rois``)."""
        second = self(points, num_rois)
        return self.postprocess(self._detections(second)), second.rois

    @torch.no_grad()
    def predict(self, points: Sequence[Tensor]) -> list[FramePredictions]:
        return self.predict_with_proposals(points)[0]

    def profile_stages(self) -> list[tuple[str, Callable[[Any], Any]]]:
        """(name, fn) pairs timed one after the other by :mod:`bench.loop.timing`, each fn taking
        the previous one's output (the first takes the list of clouds)."""
        state: dict[str, Any] = {}

        def voxelize(points: Sequence[Tensor]) -> Any:
            state["points"] = points
            return self.voxelizer(points)

        def encode(voxels: Any) -> Any:
            bev, stages = self.encoder.forward_multi_scale(voxels)
            state["sparse"] = {k: SparseStage(v.indices.long(), v.features) for k, v in stages.items()}
            state["bev"] = bev
            return bev

        def head(bev: Tensor) -> FirstStage:
            return FirstStage(state["bev"], state["sparse"], self.head(self.backbone(bev)))

        def second(first: FirstStage) -> SecondStage:
            return self.second_stage(state["points"], first, self.propose(first))

        def post(sec: SecondStage) -> list[FramePredictions]:
            return self.postprocess(self._detections(sec))

        return [("voxelize", voxelize), ("encode", encode), ("backbone_head", head), ("roi_stage", second),
                ("postprocess", post)]
