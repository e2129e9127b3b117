#!/bin/sh
# 2026-12-21 (night): Pillar-Bin's Table-5 choices one at a time (issue 12, item 4), each against
# the 5-epoch baseline of run.sh (pillarbin_cpu, model.head.z_init=-1.0, seeds 0-2): the head's
# defaults are bin_width 0.2 m, search_range 0.6 m, bin_yaw 15 deg, templates on
# (configs/model/head/bin.yaml); each line changes one of them. Seed 0, one thread, one run at a
# time beside the 20-epoch SECOND-lite run; in the order they were run (most suspected first).
# The session of 2026-12-21 (night) ran the first three (templates, bin_yaw 30, bin_width 0.4) and
# stopped the loop there; resume=true makes a rerun skip to what is missing (a completed run is only
# evaluated again). Extra seeds: the same lines with seed=1, seed=2.
COMMON="model=pillarbin_cpu model.head.z_init=-1.0 seed=0 eval.every=1 threads=1 train.progress=false results_dir=results/leaderboard_synth_10hz resume=true"
for change in model.head.templates=false model.head.bin_yaw=30 model.head.bin_width=0.4 \
              model.head.search_range=1.0 model.head.bin_width=0.1 model.head.search_range=0.4 \
              model.head.bin_yaw=10 model.head.search_range=0.8; do
  python -m bench.train $COMMON $change
done
