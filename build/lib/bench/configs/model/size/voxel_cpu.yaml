# @package model
# The CPU size of the sparse-voxel detectors (second_lite_cpu, centerpoint_cpu): 0.1 x 0.1 x 0.4 m
# voxels (11 z cells -> depth 1 after the middle, so conv_out uses a z kernel of 1), a quarter of
# SECOND's sparse channels and a thinner two-level RPN. BEV: 88 x 100 cells of 0.8 m.
voxel_size: [0.1, 0.1, 0.4]
max_voxels: [12000, 20000]
sparse_channels: [4, 8, 16, 16]
sparse_out_channels: 64
sparse_out_kernel_z: 1
detector:
  backbone:
    layer_nums: [2, 2]
    num_filters: [64, 128]
    num_upsample_filters: [64, 64]
