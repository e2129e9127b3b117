# @package _global_
# The pose study in seconds, for tests: untrained (random) weights, 12-frame sequences, a
# 12-frame training set that is generated but not trained on. Use with a temporary results_dir.
checkpoints:
  pointpillars_cpu: random
  pillarbin_cpu: random
dataset:
  generate:
    num_frames: 12
sequences:
  num_frames: 12
  config: {gap_max_m: 5.5, speed_period_s: 4.0, clutter_density: 0.5, occluder_speed: 20.0}
pose:
  warmup_frames: 0
