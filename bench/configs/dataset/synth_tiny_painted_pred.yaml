# synth_tiny painted with a segmentation network's predictions (see synth_painted_pred.yaml).
defaults:
  - synth_tiny
  - _self_

name: synth_tiny_painted_pred
velodyne_dir: velodyne_painted_pred
num_features: 8
paint:
  source_velodyne_dir: velodyne
  segmenter: seg_pillar_cpu
  checkpoint: null
