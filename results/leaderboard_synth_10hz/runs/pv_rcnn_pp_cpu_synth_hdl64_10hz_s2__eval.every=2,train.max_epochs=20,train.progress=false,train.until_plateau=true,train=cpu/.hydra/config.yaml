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
    _target_: models.heads.center.CenterHead
    _partial_: true
    shared_channels: 64
    num_conv: 2
    gaussian_overlap: 0.1
    min_radius: 2
    cls_weight: 1.0
    loc_weight: 2.0
    code_weights:
    - 1.0
    - 1.0
    - 1.0
    - 1.0
    - 1.0
    - 1.0
    - 1.0
    - 1.0
    peak_kernel: 1
    center_limit_range:
    - -75.2
    - -75.2
    - -2
    - 75.2
    - 75.2
    - 4
  name: pv_rcnn_pp_cpu
  class_names:
  - Car
  - Pedestrian
  - Cyclist
  point_cloud_range:
  - 0.0
  - -40.0
  - -3.0
  - 70.4
  - 40.0
  - 1.0
  voxel_size:
  - 0.1
  - 0.1
  - 0.4
  max_points_per_voxel: 5
  max_voxels:
  - 12000
  - 20000
  sparse_channels:
  - 4
  - 8
  - 16
  - 16
  sparse_out_channels: 64
  sparse_out_kernel_z: 1
  detector:
    _target_: models.pv_rcnn_pp.detector.PVRCNNPlusPlus
    name: ${model.name}
    class_names: ${model.class_names}
    voxelizer:
      _target_: models.encoders.voxelize.Voxelizer
      point_cloud_range: ${model.point_cloud_range}
      voxel_size: ${model.voxel_size}
      max_points_per_voxel: ${model.max_points_per_voxel}
      max_voxels: ${model.max_voxels}
    encoder:
      _target_: models.encoders.voxel.SparseVoxelEncoder
      point_cloud_range: ${model.point_cloud_range}
      voxel_size: ${model.voxel_size}
      channels: ${model.sparse_channels}
      out_channels_3d: ${model.sparse_out_channels}
      out_kernel_z: ${model.sparse_out_kernel_z}
    backbone:
      _target_: models.backbones.rpn.RPN
      _partial_: true
      layer_nums:
      - 2
      - 2
      layer_strides:
      - 1
      - 2
      num_filters:
      - 64
      - 128
      upsample_strides:
      - 1
      - 2
      num_upsample_filters:
      - 64
      - 64
    head: ${model.head}
    postprocess:
      _target_: models.postprocess.PostProcessor
      score_threshold: 0.1
      pre_nms_top_k: 4096
      nms_iou: 0.7
      max_detections: 500
      per_class: false
    point_cloud_range: ${model.point_cloud_range}
    proposals:
      _target_: models.two_stage.proposals.ProposalLayer
      pre_nms_top_n_train: 1000
      post_nms_top_n_train: 128
      nms_iou_train: 0.8
      pre_nms_top_n_test: 300
      post_nms_top_n_test: 50
      nms_iou_test: 0.7
    pfe:
      _target_: models.pv_rcnn_pp.keypoints.VoxelSetAbstraction
      _partial_: true
      point_cloud_range: ${model.point_cloud_range}
      voxel_size: ${model.voxel_size}
      num_keypoints: ${model.num_keypoints}
      num_sectors: 6
      sample_radius: 1.6
      num_output_features: 32
      sources:
      - bev
      - raw_points
      - x_conv3
      - x_conv4
      layers:
        raw_points:
          roi_radius: 2.4
          num_reduced_channels: 1
          num_channels_of_local_aggregation: 8
          msg_post_mlps:
          - 16
          max_neighbors: ${model.max_neighbors}
          neighbor_order: ${model.neighbor_order}
          groups:
          - num_local_voxel:
            - 2
            - 2
            - 2
            radius: 0.2
            post_mlps:
            - 16
          - num_local_voxel:
            - 3
            - 3
            - 3
            radius: 0.4
            post_mlps:
            - 16
        x_conv3:
          roi_radius: 4.0
          input_channels: ${model.sparse_channels[2]}
          num_reduced_channels: 8
          num_channels_of_local_aggregation: 8
          msg_post_mlps:
          - 32
          max_neighbors: ${model.max_neighbors}
          neighbor_order: ${model.neighbor_order}
          groups:
          - num_local_voxel:
            - 3
            - 3
            - 3
            radius: 1.2
            post_mlps:
            - 32
          - num_local_voxel:
            - 3
            - 3
            - 3
            radius: 2.4
            post_mlps:
            - 32
        x_conv4:
          roi_radius: 6.4
          input_channels: ${model.sparse_channels[3]}
          num_reduced_channels: 8
          num_channels_of_local_aggregation: 8
          msg_post_mlps:
          - 32
          max_neighbors: ${model.max_neighbors}
          neighbor_order: ${model.neighbor_order}
          groups:
          - num_local_voxel:
            - 3
            - 3
            - 3
            radius: 2.4
            post_mlps:
            - 32
          - num_local_voxel:
            - 3
            - 3
            - 3
            radius: 4.8
            post_mlps:
            - 32
    point_head:
      _target_: models.pv_rcnn_pp.keypoints.KeypointForegroundHead
      _partial_: true
      fc:
      - 64
      - 64
      gt_extra_width:
      - 0.2
      - 0.2
      - 0.2
    roi_pool:
      _target_: models.pv_rcnn_pp.roi_grid.RoIGridPool
      _partial_: true
      grid_size: ${model.roi_grid_size}
      num_reduced_channels: 16
      num_channels_of_local_aggregation: 8
      msg_post_mlps:
      - 32
      groups:
      - num_local_voxel:
        - 3
        - 3
        - 3
        radius: 0.8
        post_mlps:
        - 32
      - num_local_voxel:
        - 3
        - 3
        - 3
        radius: 1.6
        post_mlps:
        - 32
    roi_head:
      _target_: models.two_stage.roi_head.RoIGridHead
      _partial_: true
      shared_fc:
      - 128
      - 128
      cls_fc:
      - 128
      reg_fc:
      - 128
      dropout: 0.3
      target_sampler:
        _target_: models.two_stage.roi_targets.RoITargetSampler
        roi_per_image: 64
        fg_ratio: 0.5
        cls_fg_thresh: 0.75
        cls_bg_thresh: 0.25
        cls_bg_thresh_lo: 0.1
        hard_bg_ratio: 0.8
        reg_fg_thresh: 0.55
        cls_score_type: roi_iou
        sample_by_class: true
  num_keypoints: 512
  roi_grid_size: 4
  max_neighbors: 32
  neighbor_order: nearest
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
  until_plateau: true
  max_epochs: 20
  patience: 3
  plateau_min_delta: 0.0
  progress: false
