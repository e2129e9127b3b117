# CenterPoint (Yin et al., CVPR 2021), voxel variant on KITTI: SECOND's full sparse middle
# (OpenPCDet VoxelBackBone8x, 0.05 x 0.05 x 0.1 m voxels over [0, -40, -3, 70.4, 40, 1]) ->
# HeightCompression (256) -> SECOND's RPN -> center head at stride 8 (0.4 m cells).
# Post-processing as OpenPCDet's tools/cfgs/waymo_models/centerpoint.yaml: score 0.1, 4096 before
# NMS, IoU 0.7, 500 kept, class-agnostic (its NMS_TYPE nms_gpu goes to class_agnostic_nms in
# pcdet/models/dense_heads/center_head.py generate_predicted_boxes).
defaults:
  - second_lite
  - override head: center
  - _self_

name: centerpoint
voxel_size: [0.05, 0.05, 0.1]
sparse_channels: [16, 32, 64, 64]
sparse_out_channels: 128
sparse_out_kernel_z: 3

detector:
  backbone:
    layer_nums: [5, 5]
    layer_strides: [1, 2]
    num_filters: [128, 256]
    upsample_strides: [1, 2]
    num_upsample_filters: [256, 256]
  postprocess:
    nms_iou: 0.7
    per_class: false
