# Pillar-Bin sized like configs/model/pointpillars_cpu.yaml, so the two differ only in the head
# and compare fairly on a 2-core CPU: 0.32 m pillars (216 x 248 grid), PFN(32), RPN [1,2,2] x
# [32,64,128], and pointpillars_cpu's pillar caps (32 points, 8k / 12k pillars) - at 0.32 m a
# pillar covers four of the paper's 0.16 m pillars, so the paper's n = 100 is not the same
# setting here. For the paper's caps add model.max_points_per_voxel=100 model.max_voxels=[12000,12000].
# tests/test_pillarbin.py checks that these values stay equal to pointpillars_cpu's.
defaults:
  - pillarbin
  - _self_

name: pillarbin_cpu
voxel_size: [0.32, 0.32, 4.0]
max_points_per_voxel: 32
max_voxels: [8000, 12000]
pfn_filters: [32]

detector:
  backbone:
    in_channels: 32
    layer_nums: [1, 2, 2]
    num_filters: [32, 64, 128]
    num_upsample_filters: [64, 64, 64]
