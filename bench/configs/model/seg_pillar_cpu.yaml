# seg_pillar at the CPU size (trains on a 2-core CPU): 0.32 m pillars (216 x 248), 8k / 12k
# pillars, PFN(32), RPN [1, 1, 1] x [16, 32, 64] at strides 1 / 2 / 4 upsampled to 3 x 32.
defaults:
  - seg_pillar
  - _self_

name: seg_pillar_cpu
voxel_size: [0.32, 0.32, 4.0]
max_voxels: [8000, 12000]
pfn_filters: [32]
segmenter:
  point_channels: 16
  head_channels: [32]
  backbone:
    layer_nums: [1, 1, 1]
    num_filters: [16, 32, 64]
    num_upsample_filters: [32, 32, 32]
