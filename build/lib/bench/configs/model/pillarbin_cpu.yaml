# Pillar-Bin at the CPU size of pointpillars_cpu (configs/model/size/pillar_cpu.yaml), so the two
# differ only in the head and compare fairly on a 2-core CPU. The size sets pointpillars_cpu's
# pillar caps (32 points, 8k / 12k pillars): at 0.32 m a pillar covers four of the paper's 0.16 m
# pillars, so the paper's n = 100 is not the same setting here. For the paper's caps add
# model.max_points_per_voxel=100 model.max_voxels=[12000,12000].
defaults:
  - pillarbin
  - size: pillar_cpu
  - _self_

name: pillarbin_cpu
