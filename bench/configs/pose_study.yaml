# Primary config of `python -m bench.pose_study` (bench/pose_study.py): the leader-follower pose
# study. Trains each detector of `models` on the ugv_leader set with the loop (or takes
# `checkpoints`), runs both paths, writes <results_dir>/runs/pose_<model>_s<seed>/pose_metrics.json
# and the tables and plots in `out_dir`.
defaults:
  - _self_
  - dataset: ugv_leader
  - model: null           # model=NAME studies that one model only (instead of `models`)
  - experiment: null

seed: 0
device: cpu               # cpu | cuda | auto
threads: null             # torch intra-op threads (null: torch's default)
data_dir: data
results_dir: results
out_dir: ${results_dir}/pose_study
models: [pointpillars_cpu, pillarbin_cpu]
# model_name: checkpoint .pt file | training run dir | random; null: train it. (Quote paths with
# '=' or ',' in them: checkpoints.pointpillars_cpu="'results/runs/a=b,c'". Other models: +checkpoints.NAME=...)
checkpoints:
  pointpillars_cpu: null
  pillarbin_cpu: null
  second_lite_cpu: null
  centerpoint_cpu: null
train:
  preset: cpu             # the loop's train=<preset> (configs/train/)
  # More overrides for `python -m bench.train`: 225 train frames x 10 epochs = 560 steps of
  # batch 4 a model (~10 min on the 2-core machine). At 4 epochs neither detector scored the
  # leader above 0.17, so nothing locked at tau = 0.5; [] gives the loop's 5-epoch cpu schedule.
  overrides: ["train.epochs=10"]
  retrain: false          # true: train again even when a completed run exists

sequences:
  paths: [straight, curved]
  seed: 100
  cache_dir: ${data_dir}/pose_sequences
  num_frames: 200
  config: {}              # other bench.pose.sequences.SequenceConfig fields, e.g. {gap_max_m: 20}

pose:
  tau: 0.5                # confidence a Car box needs to start a track (the paper's confidence gate)
  tau_track: 0.4          # ... and to continue one, inside its gate (null = tau; bench/pose/extract.py)
  vehicle_class: Car
  prior_local_xy: [8.0, 0.0]
  acquire_radius_m: 6.0
  filter:
    model: ctrv           # ctrv | cv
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
  gating_taus: [0.3, 0.5, 0.7, 0.8]
  match_iou: 0.5
  ece_bins: 10
  relock: {pos_tol_m: 0.5, yaw_tol_deg: 10.0, hold_frames: 3, max_s: 2.0}
  ap: true
  warmup_frames: 2
plots: true

hydra:
  run:
    dir: ${out_dir}
  output_subdir: .hydra
  job:
    chdir: false
