# SeSame-pillar (O, Yang & Huh, ACCV 2024; HAMA-DL-dev/SeSame detector/tools/cfgs/kitti_models/pointpillar_sem_painted.yaml):
# configs/model/pointpillars.yaml fed painted points - x, y, z, r + one-hot [background, car,
# pedestrian, cyclist], 8 features - from a painted dataset (dataset=synth_painted_gt,
# kitti_painted; bench/data/painting.py). Everything else as pointpillars.
defaults:
  - pointpillars
  - _self_

name: sesame_pillar
num_point_features: 8

detector:
  encoder:
    num_point_features: ${model.num_point_features}
