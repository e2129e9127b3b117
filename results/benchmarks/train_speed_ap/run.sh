#!/bin/sh
# Equal-AP check of the training-speed options, SHORT schedule (see README.md beside this file):
# pointpillars_cpu on the default synthetic set, 1 epoch of 30 batches of 4 (30 steps), scored on
# the first 60 val frames; seeds 0 and 1, before (all options off) and after (train/cpu.yaml's
# defaults), run one after the other. From the repository root:  sh results/benchmarks/train_speed_ap/run.sh
set -e
COMMON="model=pointpillars_cpu train.epochs=1 train.max_batches_per_epoch=30 eval.max_frames=60 eval.bev_frames=0 train.progress=false"
BEFORE="train.speed.bf16_stages=[] train.speed.channels_last=false train.speed.batch_targets=false"
for seed in 0 1; do
  nice -n 10 python -m bench.train $COMMON seed=$seed $BEFORE results_dir=results/benchmarks/train_speed_ap/before
  nice -n 10 python -m bench.train $COMMON seed=$seed results_dir=results/benchmarks/train_speed_ap/after
done
