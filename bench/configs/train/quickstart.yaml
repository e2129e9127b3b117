# @package _global_
# The main job's schedule (`python -m bench.train` with no overrides; results/main_job/README.md):
# the benchmark recipe of train=cpu with one more epoch (6 x 150 = 900 steps of batch 4) and the
# two step-time options that pay for it on a 2-core CPU: channels-last 2D convolutions and the
# backbone in bf16 where a few timed steps at the start find it >= 1.1x faster on this machine
# (`auto`; fp32 elsewhere: bf16 training was 5-6x slower on an AMX Xeon, docs/training_speed.md).
# With model=second_lite_cpu this is 12.8 min on the 2-core AMD EPYC of 2026-12-22 for Car 3D /
# BEV AP_R40 moderate 51.8 / 84.2 (seed 0). The leaderboard's runs keep train=cpu: fp32 on every
# machine, so two runs of one config always train in the same precision.
defaults:
  - cpu
  - _self_

train:
  name: quickstart
  epochs: 6
  speed:
    bf16_stages: auto
    channels_last: true
