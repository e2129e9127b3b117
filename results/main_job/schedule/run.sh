#!/bin/sh
# 2026-12-21 evening: how many epochs the main job can afford (issue 12, item 5). The default
# recipe (model=pointpillars_cpu, train=cpu, dataset=synth) with a longer one-cycle schedule,
# seed 0, one thread a run, the two runs side by side on the 2-core machine.
R=results/main_job/schedule
COMMON="seed=0 threads=1 train.progress=false results_dir=$R"
python -m bench.train train.epochs=8 $COMMON &
python -m bench.train train.epochs=10 $COMMON &
wait
