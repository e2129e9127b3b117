#!/bin/sh
# The runs of this leaderboard (README.md), from the repository root, as they were run on
# 2026-12-20: two queues side by side, one torch thread each, on the 2-core development machine.
# Every run: the default synthetic set, the default 5-epoch CPU recipe, the val split scored after
# every epoch (the learning curve). Run names get the overrides as a suffix.
set -e
R=results/leaderboard_synth_10hz
COMMON="eval.every=1 threads=1 train.progress=false results_dir=$R"
# queue A
python -m bench.train -m model=pointpillars_cpu,pillarbin_cpu,centerpoint_cpu seed=0 $COMMON &
# queue B
python -m bench.train -m model=second_lite_cpu,voxelnet_cpu seed=0 $COMMON &
wait
# Pillar-Bin with its z output starting at the Car anchors' centre (the default since this run)
python -m bench.train model=pillarbin_cpu model.head.z_init=-1.0 seed=0 $COMMON &
# SeSame-pillar on ground-truth painted points (stopped at epoch 2 and resumed with resume=true
# after rotated_nms was made blockwise; the result does not depend on it: NMS is exact either way)
python -m bench.train model=sesame_pillar_cpu dataset=synth_painted_gt seed=0 $COMMON &
wait
# second seeds, as far as the session allowed
python -m bench.train model=pointpillars_cpu seed=1 $COMMON
python -m bench.train model=pillarbin_cpu model.head.z_init=-1.0 seed=1 $COMMON
python -m bench.train model=second_lite_cpu seed=1 $COMMON
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15]"
