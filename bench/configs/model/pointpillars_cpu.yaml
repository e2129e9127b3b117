# PointPillars sized to train on a 2-core CPU in minutes: 0.32 m pillars (216 x 248 grid), half
# the RPN's filters, 8k / 12k pillars. Everything else as configs/model/pointpillars.yaml.
defaults:
  - pointpillars
  - _self_

name: pointpillars_cpu
voxel_size: [0.32, 0.32, 4.0]
max_voxels: [8000, 12000]
pfn_filters: [32]

detector:
  backbone:
    in_channels: 32
    layer_nums: [1, 2, 2]
    num_filters: [32, 64, 128]
    num_upsample_filters: [64, 64, 64]
