seed: 0
device: auto
threads: 1
data_dir: data
results_dir: results/leaderboard_synth_10hz/segmentation
run_name: ${model.name}_${dataset.name}_s${seed}${run_suffix:${hydra:job.override_dirname}}
resume: true
dist:
  sync_bn: false
  timeout_s: 300
log:
  tensorboard: auto
eval:
  every: null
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
  name: seg_pillar_cpu
  class_names:
  - background
  - car
  - pedestrian
  - cyclist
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
  num_point_features: 4
  pfn_filters:
  - 32
  segmenter:
    _target_: models.segmentation.pillar_seg.PillarSegmenter
    name: ${model.name}
    class_names: ${model.class_names}
    num_point_features: ${model.num_point_features}
    point_channels: 16
    head_channels:
    - 32
    class_weights:
    - 1.0
    - 2.0
    - 8.0
    - 8.0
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
      num_point_features: ${model.num_point_features}
    backbone:
      _target_: models.backbones.rpn.RPN
      _partial_: true
      layer_nums:
      - 1
      - 1
      - 1
      layer_strides:
      - 1
      - 2
      - 2
      num_filters:
      - 16
      - 32
      - 64
      upsample_strides:
      - 1
      - 2
      - 4
      num_upsample_filters:
      - 32
      - 32
      - 32
dataset:
  name: synth_hdl64_10hz_painted_gt
  root: ${.cache_root}
  cache_root: ${data_dir}/synth_${.generate.sensor}_n${.generate.num_frames}_s${.generate.seed}
  generate:
    _target_: bench.synth.generate
    num_frames: 800
    sensor: hdl64_10hz
    seed: 0
    beam_order: top_first
  velodyne_dir: velodyne_painted_gt
  num_features: 8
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
  paint:
    labels_dir: labels
    source_velodyne_dir: velodyne
train:
  name: quickstart
  epochs: 6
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
    bf16_stages: auto
    channels_last: true
    batch_targets: false
  until_plateau: false
  max_epochs: null
  patience: 3
  plateau_min_delta: 0.0
  progress: false
