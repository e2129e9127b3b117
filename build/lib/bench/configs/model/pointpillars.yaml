# PointPillars (Lang et al., CVPR 2019) as OpenPCDet's tools/cfgs/kitti_models/pointpillar.yaml:
# 0.16 m pillars over [0, -39.68, -3, 69.12, 39.68, 1] (432 x 496 grid), 32 points a pillar,
# 16k / 40k pillars (train / test), PillarVFE(64) -> RPN [3,5,5] x [64,128,256] -> anchor head.
# Override the head with model/head=center or model/head=bin.
defaults:
  - head: anchor
  - _self_

name: pointpillars
class_names: [Car, Pedestrian, Cyclist]
point_cloud_range: [0.0, -39.68, -3.0, 69.12, 39.68, 1.0]
voxel_size: [0.16, 0.16, 4.0]
max_points_per_voxel: 32
max_voxels: [16000, 40000]      # (train, test)
pillar_features: pillarbin10    # OpenPCDet's 10 (USE_ABSLOTE_XYZ); pointpillars9 = the paper's 9
pfn_filters: [64]

detector:
  _target_: models.detector.Detector
  name: ${model.name}
  class_names: ${model.class_names}
  voxelizer:
    _target_: models.encoders.voxelize.Voxelizer
    point_cloud_range: ${model.point_cloud_range}
    voxel_size: ${model.voxel_size}
    max_points_per_voxel: ${model.max_points_per_voxel}
    max_voxels: ${model.max_voxels}
  encoder:
    _target_: models.encoders.pillar.PillarEncoder
    point_cloud_range: ${model.point_cloud_range}
    voxel_size: ${model.voxel_size}
    num_filters: ${model.pfn_filters}
    features: ${model.pillar_features}
  backbone:
    _target_: models.backbones.rpn.RPN
    _partial_: true            # built by the detector with in_channels = the encoder's out_channels
    layer_nums: [3, 5, 5]
    layer_strides: [2, 2, 2]
    num_filters: [64, 128, 256]
    upsample_strides: [1, 2, 4]
    num_upsample_filters: [128, 128, 128]
  head: ${model.head}
  postprocess:
    _target_: models.postprocess.PostProcessor
    score_threshold: 0.1
    pre_nms_top_k: 4096
    nms_iou: 0.01
    max_detections: 500
    per_class: false           # OpenPCDet's KITTI PointPillars: MULTI_CLASSES_NMS False
