# @package _global_
# A seconds-long schedule for tests and smoke runs (use with dataset=synth_tiny): 2 epochs of
# at most 3 batches, evaluation on 4 val frames, a short speed measurement.
defaults:
  - cpu
  - _self_

train:
  name: smoke
  epochs: 2
  batch_size: 2
  num_workers: 0
  max_batches_per_epoch: 3
  progress: false

eval:
  max_frames: 4
  bootstrap: 20
  bev_frames: 1
  speed:
    frames: 1
    warmup: 1
    iterations: 2
