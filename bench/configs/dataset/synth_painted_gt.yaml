# The default synthetic set with points painted by the simulator's own per-point semantics
# (training/labels/, SemanticKITTI layout): x, y, z, r + one-hot [background, car, pedestrian,
# cyclist] = 8 features, SeSame's input with perfect segmentation (the upper bound of painting).
# Painted once into training/velodyne_painted_gt/ (bench/data/painting.py). Use with a model
# that reads 8 features (model=sesame_pillar_cpu, sesame_voxel_cpu, ...).
defaults:
  - synth
  - _self_

name: synth_hdl64_10hz_painted_gt
velodyne_dir: velodyne_painted_gt
num_features: 8
paint:
  labels_dir: labels              # the simulator's ground truth
  source_velodyne_dir: velodyne
