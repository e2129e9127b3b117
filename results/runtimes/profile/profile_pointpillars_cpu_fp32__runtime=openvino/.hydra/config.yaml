seed: 0
device: cpu
precision: fp32
bf16_stages:
- backbone
fast_path: true
runtime: openvino
onnx: null
checkpoint: null
points: ../shared/kitti_samples/training/velodyne_reduced/000134.bin
synthetic:
  frames: 5
  sensor: hdl64
  seed: 0
warmup: 3
iterations: 10
threads: null
results_dir: results/runtimes
run_name: profile_${model.name}_${device_kind:${device}}_${precision}${run_suffix:${hydra:job.override_dirname}}
model:
  head:
    _target_: models.heads.anchor.AnchorHead
    _partial_: true
    iou: nearest
    dir_offset: 0.78539
    dir_limit_offset: 0.0
    num_dir_bins: 2
    cls_weight: 1.0
    loc_weight: 2.0
    dir_weight: 0.2
    code_weights:
    - 1.0
    - 1.0
    - 1.0
    - 1.0
    - 1.0
    - 1.0
    - 1.0
    focal_alpha: 0.25
    focal_gamma: 2.0
    smooth_l1_beta: 0.1111111111111111
    encode_angle_by_sincos: false
    anchors:
    - class_name: Car
      anchor_sizes:
      - - 3.9
        - 1.6
        - 1.56
      anchor_rotations:
      - 0
      - 1.57
      anchor_bottom_heights:
      - -1.78
      align_center: false
      matched_threshold: 0.6
      unmatched_threshold: 0.45
    - class_name: Pedestrian
      anchor_sizes:
      - - 0.8
        - 0.6
        - 1.73
      anchor_rotations:
      - 0
      - 1.57
      anchor_bottom_heights:
      - -0.6
      align_center: false
      matched_threshold: 0.5
      unmatched_threshold: 0.35
    - class_name: Cyclist
      anchor_sizes:
      - - 1.76
        - 0.6
        - 1.73
      anchor_rotations:
      - 0
      - 1.57
      anchor_bottom_heights:
      - -0.6
      align_center: false
      matched_threshold: 0.5
      unmatched_threshold: 0.35
  name: pointpillars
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
  - 0.16
  - 0.16
  - 4.0
  max_points_per_voxel: 32
  max_voxels:
  - 16000
  - 40000
  pillar_features: pillarbin10
  pfn_filters:
  - 64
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
      in_channels: 64
      layer_nums:
      - 3
      - 5
      - 5
      layer_strides:
      - 2
      - 2
      - 2
      num_filters:
      - 64
      - 128
      - 256
      upsample_strides:
      - 1
      - 2
      - 4
      num_upsample_filters:
      - 128
      - 128
      - 128
    head: ${model.head}
    postprocess:
      _target_: models.postprocess.PostProcessor
      score_threshold: 0.1
      pre_nms_top_k: 4096
      nms_iou: 0.01
      max_detections: 500
      per_class: false
