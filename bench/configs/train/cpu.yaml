# @package _global_
# The benchmark recipe, sized for a 2-core CPU (train=cpu: the leaderboard's runs; the main job's
# preset, train=quickstart, builds on it): on the default synthetic set (600 train frames) 5 x 150
# = 750 steps of batch 4, fp32. Until 2026-12-22 it was also the main job's default with
# model=pointpillars_cpu (8 min, 25.2 / 71.4 Car 3D / BEV AP_R40 moderate,
# results/main_job/quickstart_071b7d2.txt; 8 epochs went over 15 minutes on a slow evening,
# results/main_job/schedule/README.md). Commands recorded before then that name no train= preset
# ran this one: add train=cpu to rerun them.
# Longer: train.epochs=N, and on a CPU where bf16 pays train.speed.bf16_stages=auto.
# AdamW + one-cycle as OpenPCDet's adam_onecycle (lr 0.003, wd 0.01, moms 0.95/0.85,
# pct_start 0.4, div_factor 10), gradient norm clipped at 10. Weight decay on every parameter,
# BatchNorm and biases included, as its OptimWrapper(true_wd=True, bn_wd=True) does
# (tools/train_utils/optimization/__init__.py); weight_decay_all=false spares 1-D parameters.
train:
  name: cpu
  epochs: 5
  batch_size: 4
  num_workers: 1                # one loader process: the two cores go to the network
  drop_last: true
  max_batches_per_epoch: null   # cap batches per epoch (null = the whole train split)
  lr: 0.003
  weight_decay: 0.01
  weight_decay_all: true
  betas: [0.95, 0.99]
  moms: [0.95, 0.85]
  pct_start: 0.4
  div_factor: 10.0
  final_div_factor: 10000.0
  grad_clip: 10.0
  amp: true                     # mixed precision on CUDA only (ignored on CPU)
  amp_dtype: float16            # float16 (with a GradScaler) | bfloat16
  keep_checkpoints: 2
  # CPU training speed (bench.loop.train_speed, docs/training_speed.md): bf16 autocast for these
  # stages (or `auto`: the backbone in bf16 when a few timed steps at the start find it >= 1.1x
  # faster here), channels-last 2D convolutions, the anchor targets of a batch in one dense pass.
  # All off by default (results/benchmarks/train_speed.md): batched targets and channels-last were
  # never faster; bf16_stages=[backbone] made the step 1.2-1.3x faster on an AMD EPYC with
  # AVX512-BF16 but 5-6x slower on a Xeon with AMX, so it is a per-machine choice.
  speed:
    bf16_stages: []
    channels_last: false
    batch_targets: false
    # The loader's worker voxelizes each batch and plans a sparse encoder's rulebook (spconv's
    # index pairs, 11-20 % of SECOND-lite's step) while the step before runs: the same model bit
    # for bit, so it is not part of a run's config_key.
    prepare_in_loader: false
  # Stop at a plateau of the learning curve (needs eval.every; docs/learning_curves.md): when the
  # last `patience` evaluations of eval.metric are no better than the earlier best by more than its
  # bootstrap 95 % half-width (or plateau_min_delta AP points, the larger), or at max_epochs.
  until_plateau: false
  max_epochs: null              # with until_plateau: the cap and the schedule's length (null = epochs)
  patience: 3
  plateau_min_delta: 0.0
  progress: true
