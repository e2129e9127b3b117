#!/bin/sh
# Pillar-Bin's Table-5 choices at the leaderboard's 20-epoch recipe (issue 12, item 4), on the
# default synthetic set, with the z loss weight 2.0 (the head's default since 2026-12-24): each
# choice changed alone around the head's defaults (bin_width 0.2 m, search_range 0.6 m, bin_yaw
# 15 deg, templates on; configs/model/head/bin.yaml), seeds 0-2. The default row is not retrained:
# its three 20-epoch runs are those of ../pillarbin_z_weight/ (the same configuration, the weight
# then given on the command line), copied into runs/ (metrics, curves, logs; no checkpoints).
# Run from the repository root: two queues side by side, one torch thread a run, seed 0 of every
# change first; resume=true makes a rerun skip what is done and continue what was interrupted.
R=results/pillarbin_ablation_20ep
COMMON="model=pillarbin_cpu train=cpu eval.every=2 train.until_plateau=true train.max_epochs=20 threads=1 train.progress=false results_dir=$R resume=true"
(
  for s in 0 1 2; do
    python -m bench.train $COMMON seed=$s model.head.search_range=1.0
    python -m bench.train $COMMON seed=$s model.head.templates=false
  done
) >> $R/queue_a.log 2>&1 &
(
  for s in 0 1 2; do
    python -m bench.train $COMMON seed=$s model.head.bin_width=0.4
    python -m bench.train $COMMON seed=$s model.head.bin_yaw=30
  done
) >> $R/queue_b.log 2>&1 &
wait
python -m bench.leaderboard results_dir=$R
# 2026-12-24 13:57-15:23 UTC (at cc07a0d, 5c24e20, 357ecd6: the loop's refactor, bit-identical on
# a smoke run, landed between the first two): one queue on one core, beside PV-RCNN++'s seeds on
# the other, seed 0 of the changes in the order below; bin_yaw=30 and seeds 1-2 not begun (the
# same commands, resume=true, go on):
for o in model.head.search_range=1.0 model.head.templates=false model.head.bin_width=0.4; do
  python -m bench.train $COMMON seed=0 $o
done
python -m bench.leaderboard results_dir=$R
# 2026-12-24 16:42-17:41 UTC (at f0f5520, on a new machine: 2-core AMD EPYC with AVX2 only): two
# queues popping from one list (seed 1 of bin_width, search_range, templates, bin_yaw, then seed 2
# of each), stopped after the first two runs (the rest would not finish before the session's end;
# checkpoints do not outlive a machine); an earlier start of bin_width seed 1 (16:22, on the
# previous machine) was lost with it and trained again from the start:
python -m bench.train $COMMON seed=1 model.head.bin_width=0.4 &
python -m bench.train $COMMON seed=1 model.head.search_range=1.0
wait
python -m bench.leaderboard results_dir=$R
# 2026-12-24 18:27-20:10 UTC (at 780d375, then 06294af-37a7cf9 for the seed-2 runs: changes to the
# CPU's name in timings and to bf16_stages=auto, neither in train=cpu's fp32 path), on a new machine
# (2-core AMD EPYC, family 26 model 2, AVX-512 with AVX512-BF16): two queues popping from one list
# (/work/logs/queue.sh, not committed: each line below run by whichever queue was free), one
# torch thread a run:
for o in "seed=1 model.head.templates=false" "seed=1 model.head.bin_yaw=30" \
         "seed=2 model.head.bin_width=0.4" "seed=2 model.head.search_range=1.0" \
         "seed=2 model.head.templates=false" "seed=2 model.head.bin_yaw=30"; do
  python -m bench.train $COMMON $o    # two at a time
done
python -m bench.leaderboard results_dir=$R
