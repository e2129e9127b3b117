hydra:
  run:
    dir: ${results_dir}/profile/${run_name}
  sweep:
    dir: ${results_dir}/profile
    subdir: ${run_name}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params: null
  help:
    app_name: ${hydra.job.name}
    header: '${hydra.help.app_name} is powered by Hydra.

      '
    footer: 'Powered by Hydra (https://hydra.cc)

      Use --hydra-help to view Hydra specific help

      '
    template: '${hydra.help.header}

      == Configuration groups ==

      Compose your configuration from those groups (group=option)


      $APP_CONFIG_GROUPS


      == Config ==

      Override anything in the config (foo.bar=value)


      $CONFIG


      ${hydra.help.footer}

      '
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: INFO
      handlers:
      - console
      - file
    disable_existing_loggers: false
  env: {}
  mode: MULTIRUN
  searchpath: []
  callbacks: {}
  output_subdir: .hydra
  overrides:
    hydra:
    - hydra.mode=MULTIRUN
    task:
    - model=pointpillars_cpu,voxelnet_cpu,voxelnet
    - points=../shared/kitti_samples/training/velodyne_reduced/000134.bin
    - device=cpu
    - warmup=3
    - iterations=20
    - results_dir=results/profile_voxelnet
  job:
    name: profile
    chdir: false
    override_dirname: ''
    id: ???
    num: ???
    config_name: profile
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys:
        - model
        - device
        - precision
        - results_dir
        - run_name
        - checkpoint
        - points
        - seed
        - warmup
        - iterations
        - threads
        - synthetic.frames
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/wt-issue13
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /work/wt-issue13/configs
      schema: file
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: ???
    choices:
      model: pointpillars_cpu
      model/head: anchor
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: basic
      hydra/output: default
  verbose: false
seed: 0
device: cpu
precision: fp32
bf16_stages:
- backbone
fast_path: true
checkpoint: null
points: ../shared/kitti_samples/training/velodyne_reduced/000134.bin
synthetic:
  frames: 5
  sensor: hdl64
  seed: 0
warmup: 3
iterations: 20
threads: null
results_dir: results/profile_voxelnet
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
  name: pointpillars_cpu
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
      in_channels: 32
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
