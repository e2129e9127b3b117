# SECOND-lite at the CPU size (configs/model/size/voxel_cpu.yaml); everything else as
# configs/model/second_lite.yaml.
defaults:
  - second_lite
  - size: voxel_cpu
  - _self_

name: second_lite_cpu
