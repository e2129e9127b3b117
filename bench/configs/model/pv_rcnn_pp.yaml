# PV-RCNN++ (Shi et al., IJCV 2022) on KITTI as OpenPCDet builds it
# (tools/cfgs/kitti_models/pv_rcnn_plusplus_reproduced_by_community.yaml; models/pv_rcnn_pp/).
# First stage = CenterPoint's (configs/model/centerpoint.yaml): mean VFE on 0.05 x 0.05 x 0.1 m voxels
# over [0, -40, -3, 70.4, 40, 1], VoxelBackBone8x (16, 32, 64, 64 -> 128), height compression to
# 256 BEV channels, RPN [5, 5] (128, 256 -> 256 + 256), CenterHead (one group of 3 classes).
# Second stage: SPC keypoints (4096, 6 sectors, 1.6 m), VectorPool keypoint features from the BEV
# map, raw points, x_conv3 and x_conv4 (-> 90), keypoint foreground head (256, 256), RoI-grid
# pooling (6^3, VectorPool voxel_random_choice) and the RoI head (shared FC 256, 256, dropout 0.3).
defaults:
  - centerpoint
  - _self_

name: pv_rcnn_pp
num_keypoints: 4096
roi_grid_size: 6
max_neighbors: 1000     # support points a keypoint's cube keeps (OpenPCDet's kernel buffer)
neighbor_order: nearest # which of them when more lie in it: nearest | first (storage order, OpenPCDet's kernel;
                        # models.pv_rcnn_pp.load_openpcdet sets first)

head:
  peak_kernel: 1        # OpenPCDet's CenterHead decode has no max-pool peak extraction
  center_limit_range: [-75.2, -75.2, -2, 75.2, 75.2, 4]   # its POST_CENTER_LIMIT_RANGE: centres outside dropped

detector:
  _target_: models.pv_rcnn_pp.detector.PVRCNNPlusPlus
  point_cloud_range: ${model.point_cloud_range}
  # ROI_HEAD.NMS_CONFIG: 512 of the top 9000 at IoU 0.8 in training, 100 of the top 1024 at 0.7 in test.
  # (OpenPCDet's own PV-RCNN++ run bypasses these: its CenterHead hands over <= 500 RoIs after NMS 0.7
  # in both modes and proposal_layer returns early; see models/two_stage/proposals.py.)
  proposals:
    _target_: models.two_stage.proposals.ProposalLayer
    pre_nms_top_n_train: 9000
    post_nms_top_n_train: 512
    nms_iou_train: 0.8
    pre_nms_top_n_test: 1024
    post_nms_top_n_test: 100
    nms_iou_test: 0.7
  pfe:
    _target_: models.pv_rcnn_pp.keypoints.VoxelSetAbstraction
    _partial_: true        # built with bev_channels = the encoder's width
    point_cloud_range: ${model.point_cloud_range}
    voxel_size: ${model.voxel_size}
    num_keypoints: ${model.num_keypoints}
    num_sectors: 6
    sample_radius: 1.6
    num_output_features: 90
    # OpenPCDet lists FEATURES_SOURCE [bev, x_conv3, x_conv4, raw_points] but concatenates bev, then
    # raw_points, then the sparse stages: this is that order.
    sources: [bev, raw_points, x_conv3, x_conv4]
    layers:
      raw_points:
        roi_radius: 2.4
        num_reduced_channels: 1
        num_channels_of_local_aggregation: 32
        msg_post_mlps: [32]
        max_neighbors: ${model.max_neighbors}
        neighbor_order: ${model.neighbor_order}
        groups:
          - {num_local_voxel: [2, 2, 2], radius: 0.2, post_mlps: [32, 32]}
          - {num_local_voxel: [3, 3, 3], radius: 0.4, post_mlps: [32, 32]}
      x_conv3:
        roi_radius: 4.0
        input_channels: ${model.sparse_channels[2]}
        num_reduced_channels: 32
        num_channels_of_local_aggregation: 32
        msg_post_mlps: [128]
        max_neighbors: ${model.max_neighbors}
        neighbor_order: ${model.neighbor_order}
        groups:
          - {num_local_voxel: [3, 3, 3], radius: 1.2, post_mlps: [64, 64]}
          - {num_local_voxel: [3, 3, 3], radius: 2.4, post_mlps: [64, 64]}
      x_conv4:
        roi_radius: 6.4
        input_channels: ${model.sparse_channels[3]}
        num_reduced_channels: 32
        num_channels_of_local_aggregation: 32
        msg_post_mlps: [128]
        max_neighbors: ${model.max_neighbors}
        neighbor_order: ${model.neighbor_order}
        groups:
          - {num_local_voxel: [3, 3, 3], radius: 2.4, post_mlps: [64, 64]}
          - {num_local_voxel: [3, 3, 3], radius: 4.8, post_mlps: [64, 64]}
  point_head:
    _target_: models.pv_rcnn_pp.keypoints.KeypointForegroundHead
    _partial_: true        # built with in_channels = the keypoint features before fusion
    fc: [256, 256]
    gt_extra_width: [0.2, 0.2, 0.2]
  roi_pool:
    _target_: models.pv_rcnn_pp.roi_grid.RoIGridPool
    _partial_: true        # built with input_channels = the fused keypoint width
    grid_size: ${model.roi_grid_size}
    num_reduced_channels: 30
    num_channels_of_local_aggregation: 32
    msg_post_mlps: [128]
    groups:
      - {num_local_voxel: [3, 3, 3], radius: 0.8, post_mlps: [64, 64]}
      - {num_local_voxel: [3, 3, 3], radius: 1.6, post_mlps: [64, 64]}
  postprocess:
    score_threshold: 0.1
    pre_nms_top_k: 4096
    nms_iou: 0.7
    max_detections: 500
    per_class: false
  roi_head:
    _target_: models.two_stage.roi_head.RoIGridHead
    _partial_: true        # built with in_channels = the pooled width, grid_size, class_names
    shared_fc: [256, 256]
    cls_fc: [256, 256]
    reg_fc: [256, 256]
    dropout: 0.3
    target_sampler:        # ROI_HEAD.TARGET_CONFIG
      _target_: models.two_stage.roi_targets.RoITargetSampler
      roi_per_image: 128
      fg_ratio: 0.5
      cls_fg_thresh: 0.75
      cls_bg_thresh: 0.25
      cls_bg_thresh_lo: 0.1
      hard_bg_ratio: 0.8
      reg_fg_thresh: 0.55
      cls_score_type: roi_iou
      sample_by_class: true
