seed: 1
device: cpu
threads: 1
data_dir: /tmp/pose_d_1223
results_dir: /tmp/pose_1223
out_dir: results/pose_study/seed1
models:
- pointpillars_cpu
- pillarbin_cpu
checkpoints:
  pointpillars_cpu: null
  pillarbin_cpu: null
  second_lite_cpu: null
  centerpoint_cpu: null
train:
  preset: cpu
  overrides:
  - train.epochs=10
  retrain: false
sequences:
  paths:
  - straight
  - curved
  seed: 100
  cache_dir: ${data_dir}/pose_sequences
  num_frames: 200
  config: {}
pose:
  tau: 0.5
  tau_track: 0.4
  vehicle_class: Car
  prior_local_xy:
  - 8.0
  - 0.0
  acquire_radius_m: 6.0
  filter:
    model: ctrv
    accel_sigma: 1.0
    yaw_accel_sigma: 0.5
    meas_pos_sigma: 0.15
    meas_yaw_sigma_deg: 5.0
    gate_chi2: 13.8
    gate_m: 2.0
    relock_gate_m: 6.0
    relock_sigma_m: 1.0
    max_coast: 5
    flip_speed: 0.3
    drop_after: 30
  gating_taus:
  - 0.3
  - 0.5
  - 0.7
  - 0.8
  match_iou: 0.5
  ece_bins: 10
  relock:
    pos_tol_m: 0.5
    yaw_tol_deg: 10.0
    hold_frames: 3
    max_s: 2.0
  ap: true
  warmup_frames: 2
plots: true
dataset:
  name: ugv_leader
  root: ${.cache_root}
  cache_root: ${data_dir}/ugv_leader_n${.generate.num_frames}_s${.generate.seed}
  generate:
    _target_: bench.pose.sequences.generate_training_set
    num_frames: 300
    sensor: ugv32
    seed: 0
    beam_order: top_first
    val_fraction: 0.25
  velodyne_dir: velodyne
  num_features: 4
  fov_only: true
  class_names:
  - Car
  - Pedestrian
  - Cyclist
  point_cloud_range:
  - 0
  - -39.68
  - -3
  - 69.12
  - 39.68
  - 1
  train_split: train
  val_split: val
  augment:
    _target_: bench.data.augment.GlobalAugment
    flip_y: true
    rotation:
    - -0.78539816
    - 0.78539816
    scaling:
    - 0.95
    - 1.05
    translation_std:
    - 0.0
    - 0.0
    - 0.0
  gt_sampling: null
