# synth_tiny painted with the simulator's ground-truth semantics (see synth_painted_gt.yaml).
defaults:
  - synth_tiny
  - _self_

name: synth_tiny_painted_gt
velodyne_dir: velodyne_painted_gt
num_features: 8
paint:
  labels_dir: labels
  source_velodyne_dir: velodyne
