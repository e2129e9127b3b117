seed: 2
device: auto
threads: 1
data_dir: data
results_dir: results/leaderboard_synth_10hz
run_name: ${model.name}_${dataset.name}_s${seed}${run_suffix:${hydra:job.override_dirname}}
resume: true
dist:
  sync_bn: false
  timeout_s: 300
log:
  tensorboard: auto
eval:
  every: 2
  metric: Car.3d.R40.moderate
  precision: fp32
  bf16_stages:
  - backbone
  batch_size: 1
  num_workers: 0
  max_frames: null
  image_size:
  - 1242
  - 375
  fov_only: true
  relaxed: false
  bootstrap: 200
  recall_ks:
  - 10
  - 20
  - 50
  - 100
  - 200
  - 300
  - 500
  recall_ious:
  - 0.5
  - 0.7
  bev_frames: 4
  speed:
    fast_path: true
    frames: 5
    warmup: 5
    iterations: 20
model:
  head:
    _target_: models.heads.bin.BinHead
    _partial_: true
    bin_width: 0.2
    search_range: 0.6
    bin_yaw: 15.0
    templates: true
    size_templates:
      Car:
      - - 3.9
        - 1.6
        - 1.56
      Pedestrian:
      - - 0.8
        - 0.6
        - 1.73
      Cyclist:
      - - 1.76
        - 0.6
        - 1.73
    loss_weights:
      cls: 1.0
      bin: 1.0
      res: 1.0
      z: 2.0
      size: 1.0
    focal_alpha: 0.25
    focal_gamma: 2.0
    smooth_l1_beta: 0.1111111111111111
    prior_prob: 0.01
    z_init: -1.0
  name: pillarbin_cpu
  class_names:
  - Car
  - Pedestrian
  - Cyclist
  point_cloud_range:
  - 0.0
  - -39.68
  - -3.0
  - 69.12
  - 39.68
  - 1.0
  voxel_size:
  - 0.32
  - 0.32
  - 4.0
  max_points_per_voxel: 32
  max_voxels:
  - 8000
  - 12000
  pillar_features: pillarbin10
  pfn_filters:
  - 32
  detector:
    _target_: models.detector.Detector
    name: ${model.name}
    class_names: ${model.class_names}
    voxelizer:
      _target_: models.encoders.voxelize.Voxelizer
      point_cloud_range: ${model.point_cloud_range}
      voxel_size: ${model.voxel_size}
      max_points_per_voxel: ${model.max_points_per_voxel}
      max_voxels: ${model.max_voxels}
    encoder:
      _target_: models.encoders.pillar.PillarEncoder
      point_cloud_range: ${model.point_cloud_range}
      voxel_size: ${model.voxel_size}
      num_filters: ${model.pfn_filters}
      features: ${model.pillar_features}
    backbone:
      _target_: models.backbones.rpn.RPN
      _partial_: true
      layer_nums:
      - 1
      - 2
      - 2
      layer_strides:
      - 2
      - 2
      - 2
      num_filters:
      - 32
      - 64
      - 128
      upsample_strides:
      - 1
      - 2
      - 4
      num_upsample_filters:
      - 64
      - 64
      - 64
    head: ${model.head}
    postprocess:
      _target_: models.postprocess.PostProcessor
      score_threshold: 0.1
      pre_nms_top_k: 4096
      nms_iou: 0.01
      max_detections: 500
      per_class: false
dataset:
  name: synth_hdl64_10hz
  root: ${.cache_root}
  cache_root: ${data_dir}/synth_${.generate.sensor}_n${.generate.num_frames}_s${.generate.seed}
  generate:
    _target_: bench.synth.generate
    num_frames: 800
    sensor: hdl64_10hz
    seed: 0
    beam_order: top_first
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
  gt_sampling:
    _target_: bench.data.gt_database.GTSampler
    _partial_: true
    db_split: ${..train_split}
    sample_counts:
      Car: 15
      Pedestrian: 15
      Cyclist: 15
    limit_whole_scene: false
    use_road_plane: true
    min_points:
      Car: 5
      Pedestrian: 5
      Cyclist: 5
    ignore_difficulty:
    - -1
    dontcare_max_overlap: 0.0
    db_root: null
train:
  name: cpu
  epochs: 5
  batch_size: 4
  num_workers: 1
  drop_last: true
  max_batches_per_epoch: null
  lr: 0.003
  weight_decay: 0.01
  weight_decay_all: true
  betas:
  - 0.95
  - 0.99
  moms:
  - 0.95
  - 0.85
  pct_start: 0.4
  div_factor: 10.0
  final_div_factor: 10000.0
  grad_clip: 10.0
  amp: true
  amp_dtype: float16
  keep_checkpoints: 2
  speed:
    bf16_stages: []
    channels_last: false
    batch_targets: false
    prepare_in_loader: false
  until_plateau: true
  max_epochs: 40
  patience: 3
  plateau_min_delta: 0.0
  progress: false
