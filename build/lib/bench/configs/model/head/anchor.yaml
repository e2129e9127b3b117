# @package model.head
# OpenPCDet's AnchorHeadSingle as tools/cfgs/kitti_models/pointpillar.yaml configures it.
# Built by the detector as head(in_channels=..., grid=..., class_names=...); the anchor range
# is the head's BEV grid (the model's point_cloud_range), as OpenPCDet's anchor_range.
_target_: models.heads.anchor.AnchorHead
_partial_: true
iou: nearest            # OpenPCDet's axis-aligned "nearest BEV" IoU; "rotated" = exact rotated BEV IoU
dir_offset: 0.78539
dir_limit_offset: 0.0
num_dir_bins: 2
cls_weight: 1.0
loc_weight: 2.0
dir_weight: 0.2
code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
focal_alpha: 0.25
focal_gamma: 2.0
smooth_l1_beta: 0.1111111111111111   # 1/9
encode_angle_by_sincos: false
anchors:                # one entry per class; the head takes those named in dataset.class_names
  - class_name: Car
    anchor_sizes: [[3.9, 1.6, 1.56]]
    anchor_rotations: [0, 1.57]
    anchor_bottom_heights: [-1.78]
    align_center: false
    matched_threshold: 0.6
    unmatched_threshold: 0.45
  - class_name: Pedestrian
    anchor_sizes: [[0.8, 0.6, 1.73]]
    anchor_rotations: [0, 1.57]
    anchor_bottom_heights: [-0.6]
    align_center: false
    matched_threshold: 0.5
    unmatched_threshold: 0.35
  - class_name: Cyclist
    anchor_sizes: [[1.76, 0.6, 1.73]]
    anchor_rotations: [0, 1.57]
    anchor_bottom_heights: [-0.6]
    align_center: false
    matched_threshold: 0.5
    unmatched_threshold: 0.35
