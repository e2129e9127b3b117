#!/bin/sh
# Pillar-Bin's Table-5 choices with 3 seeds on the default set as it is now (top beam first, road
# planes; issue 12, item 4), each changed alone around the head's defaults (bin_width 0.2 m,
# search_range 0.6 m, bin_yaw 15 deg, templates on; configs/model/head/bin.yaml), at one equal
# budget: the benchmark recipe train=cpu (5 epochs, 750 steps of batch 4). Run from the repository
# root, two queues side by side, one torch thread a run; resume=true makes a rerun skip what is
# done. The second queue then trains the third 20-epoch SECOND-lite seed on this root for the
# leaderboard (results/leaderboard_synth_10hz/run.sh, last block).
R=results/pillarbin_ablation_top_first
COMMON="model=pillarbin_cpu train=cpu eval.every=1 threads=1 train.progress=false results_dir=$R resume=true"
(
  python -m bench.train -m $COMMON seed=0,1,2
  python -m bench.train -m $COMMON seed=0,1,2 model.head.templates=false
  python -m bench.train -m $COMMON seed=0,1,2 model.head.search_range=1.0
) > $R/queue_a.log 2>&1 &
(
  python -m bench.train -m $COMMON seed=0,1,2 model.head.bin_yaw=30
  python -m bench.train -m $COMMON seed=0,1,2 model.head.bin_width=0.4
  python -m bench.train model=second_lite_cpu seed=0 train=cpu eval.every=2 train.until_plateau=true \
      train.max_epochs=20 threads=1 train.progress=false results_dir=results/leaderboard_synth_10hz resume=true
) > $R/queue_b.log 2>&1 &
wait
python -m bench.leaderboard results_dir=$R
