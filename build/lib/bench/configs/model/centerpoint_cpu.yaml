# CenterPoint at the CPU size of second_lite_cpu (configs/model/size/voxel_cpu.yaml), with the
# center head and CenterPoint's post-processing of configs/model/centerpoint.yaml.
defaults:
  - centerpoint
  - size: voxel_cpu
  - _self_

name: centerpoint_cpu
