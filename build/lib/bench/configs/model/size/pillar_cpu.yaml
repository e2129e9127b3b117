# @package model
# The CPU size of the pillar detectors (pointpillars_cpu, pillarbin_cpu): trains on a 2-core CPU
# in minutes. 0.32 m pillars (216 x 248 grid, OpenPCDet's pointpillar.yaml uses 0.16 m), 32
# points a pillar, 8k / 12k pillars, PFN(32), RPN [1,2,2] x [32,64,128] upsampled to 3 x 64.
voxel_size: [0.32, 0.32, 4.0]
max_points_per_voxel: 32
max_voxels: [8000, 12000]
pfn_filters: [32]
detector:
  backbone:
    layer_nums: [1, 2, 2]
    num_filters: [32, 64, 128]
    num_upsample_filters: [64, 64, 64]
