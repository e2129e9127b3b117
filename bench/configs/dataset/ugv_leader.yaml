# The leader-follower training set of the pose study (issue 6): ugv32 LiDAR frames of a
# fixed-size leader (labelled Car) ahead of the follower, with crossing occluders, oncoming cars
# and roadside clutter, in KITTI format. Generated on first use by
# bench.pose.sequences.generate_training_set (the `_target_` of the generate block).
defaults:
  - synth
  - _self_

name: ugv_leader
cache_root: ${data_dir}/ugv_leader_n${.generate.num_frames}_s${.generate.seed}
generate:
  _target_: bench.pose.sequences.generate_training_set
  num_frames: 300
  sensor: ugv32
  seed: 0
  val_fraction: 0.25
# Most frames hold one to a few cars and no cyclists: GT sampling of the 3-class recipe would
# paste far more objects than the scene has; keep the global augmentations only.
gt_sampling: null
