# CenterPoint sized for a 2-core CPU: the encoder and RPN of configs/model/second_lite_cpu.yaml
# with the center head and CenterPoint's post-processing.
defaults:
  - centerpoint
  - _self_

name: centerpoint_cpu
voxel_size: [0.1, 0.1, 0.4]
max_voxels: [12000, 20000]
sparse_channels: [4, 8, 16, 16]
sparse_out_channels: 64
sparse_out_kernel_z: 1

detector:
  backbone:
    in_channels: 64
    layer_nums: [2, 2]
    num_filters: [64, 128]
    num_upsample_filters: [64, 64]
