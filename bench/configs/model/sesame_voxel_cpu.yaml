# SeSame-voxel, CPU-sized (O, Yang & Huh, ACCV 2024; HAMA-DL-dev/SeSame detector/tools/cfgs/kitti_models/second_sem_painted.yaml):
# configs/model/second_lite_cpu.yaml fed painted points - x, y, z, r + one-hot [background, car,
# pedestrian, cyclist], 8 features - from a painted dataset (dataset=synth_painted_gt,
# kitti_painted; bench/data/painting.py). Everything else as second_lite_cpu.
defaults:
  - second_lite_cpu
  - _self_

name: sesame_voxel_cpu
num_point_features: 8

detector:
  encoder:
    num_point_features: ${model.num_point_features}
