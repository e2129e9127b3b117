# A tiny synthetic dataset for tests and smoke runs (~24 frames, generated in seconds).
defaults:
  - synth
  - _self_

name: synth_tiny
cache_root: ${data_dir}/synth_tiny_n${.generate.num_frames}_s${.generate.seed}
generate:
  num_frames: 24
  sensor: hdl64
  seed: 0
gt_sampling:
  sample_counts: {Car: 6, Pedestrian: 4, Cyclist: 4}
