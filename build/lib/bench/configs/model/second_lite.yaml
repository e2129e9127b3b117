# SECOND-lite: SECOND's topology (OpenPCDet tools/cfgs/kitti_models/second.yaml: mean VFE ->
# VoxelBackBone8x -> HeightCompression -> RPN [5,5] -> anchor head) with half the channels
# everywhere and 0.1 m voxels instead of 0.05 m (so 1/4 of the xy cells): BEV at stride 8 is
# 88 x 100 cells of 0.8 m. The KITTI range SECOND uses, [0, -40, -3, 70.4, 40, 1].
defaults:
  - head: anchor
  - _self_

name: second_lite
class_names: [Car, Pedestrian, Cyclist]
point_cloud_range: [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]
voxel_size: [0.1, 0.1, 0.1]
max_points_per_voxel: 5
max_voxels: [16000, 40000]      # (train, test), as SECOND
sparse_channels: [8, 16, 32, 32]
sparse_out_channels: 64
sparse_out_kernel_z: 3          # 41 z cells -> depth 2 -> 64 * 2 = 128 BEV channels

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
    _target_: models.encoders.voxel.SparseVoxelEncoder
    point_cloud_range: ${model.point_cloud_range}
    voxel_size: ${model.voxel_size}
    channels: ${model.sparse_channels}
    out_channels_3d: ${model.sparse_out_channels}
    out_kernel_z: ${model.sparse_out_kernel_z}
  backbone:
    _target_: models.backbones.rpn.RPN
    _partial_: true            # built by the detector with in_channels = the encoder's out_channels
    layer_nums: [5, 5]
    layer_strides: [1, 2]
    num_filters: [64, 128]
    upsample_strides: [1, 2]
    num_upsample_filters: [128, 128]
  head: ${model.head}
  postprocess:
    _target_: models.postprocess.PostProcessor
    score_threshold: 0.1
    pre_nms_top_k: 4096
    nms_iou: 0.01
    max_detections: 500
    per_class: false           # as OpenPCDet's second.yaml (MULTI_CLASSES_NMS False)
