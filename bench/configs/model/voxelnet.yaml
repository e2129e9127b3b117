# VoxelNet (Zhou & Tuzel, CVPR 2018; no official code), the paper's Car configuration: range
# x 0..70.4, y -40..40, z -3..1 m; 0.2 x 0.2 x 0.4 m voxels (352 x 400 x 10), at most 35 points a
# voxel; SVFE: VFE(7->32), VFE(32->128), FCN 128 and a max; middle Conv3D 128->64 (stride 2 in z),
# 64->64, 64->64 (stride 2 in z) -> (64 x 2) = 128 BEV channels; RPN blocks of 4 / 6 / 6 convs
# (128 / 128 / 256 channels; the first of each has stride 2), deconvolved to 256 each and
# concatenated (768) at 200 x 176; the anchor head. The middle runs on spconv (a dense
# 10 x 400 x 352 x 128 grid is 0.72 GB a frame and ~109 GFLOP); model.middle=dense is the same
# function without spconv, model.middle=dense_all the re-implementations' BN over every cell.
# Classes: the paper trains Car alone (model.class_names=[Car]); here the harness's three.
defaults:
  - head: anchor
  - _self_

name: voxelnet
class_names: [Car, Pedestrian, Cyclist]
point_cloud_range: [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]
voxel_size: [0.2, 0.2, 0.4]
max_points_per_voxel: 35
max_voxels: [16000, 40000]      # (train, test); the paper keeps every non-empty voxel (~5-8k on KITTI's front view)
vfe_channels: [32, 128]
vfe_out_channels: 128
middle_channels: [64, 64, 64]
middle: sparse                  # sparse | dense | dense_all (models/encoders/voxelnet.py)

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
    _target_: models.encoders.voxelnet.VoxelNetEncoder
    point_cloud_range: ${model.point_cloud_range}
    voxel_size: ${model.voxel_size}
    vfe_channels: ${model.vfe_channels}
    vfe_out_channels: ${model.vfe_out_channels}
    middle_channels: ${model.middle_channels}
    middle: ${model.middle}
  backbone:
    _target_: models.backbones.rpn.RPN
    in_channels: 128
    layer_nums: [3, 5, 5]       # + the stride-2 conv that opens each block: 4 / 6 / 6 convolutions
    layer_strides: [2, 2, 2]
    num_filters: [128, 128, 256]
    upsample_strides: [1, 2, 4]
    num_upsample_filters: [256, 256, 256]
  head: ${model.head}
  postprocess:
    _target_: models.postprocess.PostProcessor
    score_threshold: 0.1
    pre_nms_top_k: 4096
    nms_iou: 0.01
    max_detections: 500
    per_class: false
