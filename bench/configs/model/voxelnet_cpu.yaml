# VoxelNet sized for a 2-core CPU: 0.4 x 0.4 x 0.4 m voxels (176 x 200 x 10; z as the paper, so
# the middle's depth is the paper's 2), SVFE VFE(7->16), VFE(16->64), FCN 64, middle 32 / 32 / 32
# (-> 64 BEV channels), an RPN of [1, 2, 2] x [32, 64, 128] as pointpillars_cpu's. BEV at
# stride 2: 88 x 100 cells of 0.8 m. Everything else as configs/model/voxelnet.yaml.
defaults:
  - voxelnet
  - _self_

name: voxelnet_cpu
voxel_size: [0.4, 0.4, 0.4]
max_voxels: [12000, 20000]
vfe_channels: [16, 64]
vfe_out_channels: 64
middle_channels: [32, 32, 32]

detector:
  backbone:
    in_channels: 64
    layer_nums: [1, 2, 2]
    num_filters: [32, 64, 128]
    num_upsample_filters: [64, 64, 64]
