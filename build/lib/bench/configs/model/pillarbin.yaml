# Pillar-Bin (Drones 2025, 9, 686): PointPillars' pillar encoder and RPN with the paper's Pillar
# Feature Net caps (Sec. 2.1.1: P = 12,000 pillars, n = 100 points per pillar, zero padding below
# and random sampling above, 10 per-point features x, y, z, r, xc, yc, zc, xp, yp, zp) and the
# bin-based head (Sec. 2.1.3, configs/model/head/bin.yaml). Same KITTI range and 0.16 m pillars as
# configs/model/pointpillars.yaml, whose RPN and post-processing it inherits unchanged.
defaults:
  - pointpillars
  - override head: bin
  - _self_

name: pillarbin
max_points_per_voxel: 100       # n
max_voxels: [12000, 12000]      # P, (train, test)
pillar_features: pillarbin10
