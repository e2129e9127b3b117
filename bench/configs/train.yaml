# Primary config of `python -m bench.train` (see bench/train.py). Groups: model/, dataset/,
# train/ (schedule presets: quickstart = the main job's default, cpu = the benchmark recipe the
# leaderboard runs use, smoke = seconds), experiment/ (sweeps such as pillarbin_ablation).
# The defaults are the main job: the detector and schedule that reach the most Car 3D AP within
# 15 minutes on a 2-core CPU (results/main_job/README.md); pass model=... train=cpu for the
# leaderboard's recipe (e.g. model=pointpillars_cpu train=cpu). Every run writes
# <results_dir>/runs/<run_name>/ and nothing elsewhere.
defaults:
  - _self_
  - model: second_lite_cpu
  - dataset: synth
  - train: quickstart
  - experiment: null

seed: 0
device: auto            # cpu | cuda | cuda:N | auto (cuda when available)
threads: null           # torch intra-op threads; null = torch's default (all cores)
data_dir: data          # where generated datasets are cached (relative to the launch directory)
results_dir: results
# Overrides other than seed/model/dataset/paths are appended (e.g. "__train=smoke"), so the
# jobs of a sweep (e.g. the Pillar-Bin ablation grid) never share a folder.
run_name: ${model.name}_${dataset.name}_s${seed}${run_suffix:${hydra:job.override_dirname}}
resume: false           # true: continue from <run dir>/checkpoints/latest.json if present

# Distributed data-parallel training under torchrun (see bench/distributed.py). train.batch_size
# stays the GLOBAL batch: each of the world_size ranks takes batch_size / world_size frames.
dist:
  sync_bn: false        # synchronised BatchNorm (statistics over the global batch; CPU and CUDA)
  timeout_s: 300        # every collective fails after this long (a dead or hung rank stops the job)

log:
  tensorboard: auto     # true | false | auto (on when tensorboard is installed): <run dir>/tensorboard/ event files

eval:
  every: null           # also score the val split every N epochs during training: learning curve, best
                        # checkpoint, plateau (docs/learning_curves.md); null = only at the end
  metric: Car.3d.R40.moderate   # CLASS.METRIC.SET.DIFFICULTY: the curve's figure (best checkpoint, plateau)
  precision: fp32       # fp32 | bf16: predict (and time) the val split under bf16 autocast (models.inference)
  bf16_stages: [backbone]   # with bf16: which of encoder, backbone, head run in bf16 (models.inference)
  batch_size: 1
  num_workers: 0
  max_frames: null      # evaluate only the first N val frames (null = all)
  image_size: [1242, 375]
  fov_only: true        # drop detections outside the camera's view before AP (labels cover only it)
  relaxed: false        # also the relaxed overlaps (Car 0.5, Ped/Cyc 0.25) the toolkits print
  bootstrap: 200        # resamples for the 95 % intervals of every AP (0 = off)
  recall_ks: [10, 20, 50, 100, 200, 300, 500]
  recall_ious: [0.5, 0.7]
  bev_frames: 4         # BEV pictures of the first N val frames
  speed:
    fast_path: true     # time the deployed form (models.inference: BN folded, channels-last, fp32)
    frames: 5           # val clouds cycled through at batch 1
    warmup: 5
    iterations: 20

hydra:
  run:
    dir: ${results_dir}/runs/${run_name}
  sweep:
    dir: ${results_dir}/runs
    subdir: ${run_name}
  output_subdir: .hydra
  job:
    chdir: false
    config:
      override_dirname:
        kv_sep: "="
        item_sep: ","
        exclude_keys: ${run_name_excluded:}   # bench.loop.config.RUN_NAME_EXCLUDED
