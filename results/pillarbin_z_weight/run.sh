#!/bin/sh
# Pillar-Bin's z loss weight (a hypothesis for its 3D gap: z gets ~2 % of its loss), 5 epochs of
# the benchmark recipe on the top-first default root, seed 0, weight 1 (the default) and 4, one
# thread each, side by side; then the box errors of each on the val split. From the repo root,
# in the project's venv.
R=results/pillarbin_z_weight
COMMON="model=pillarbin_cpu train=cpu seed=0 threads=1 train.progress=false results_dir=$R"
python -m bench.train $COMMON > /dev/null 2>&1 &
python -m bench.train $COMMON model.head.loss_weights.z=4.0 > /dev/null 2>&1 &
wait
VAL=data/synth_hdl64_10hz_n800_s0
for d in $R/runs/*/; do
  n=$(basename "$d")
  python -m bench.eval.box_errors $VAL/training/label_2 "$d/predictions" --split $VAL/ImageSets/val.txt \
      --json "$R/box_errors_$n.json" > "$R/box_errors_$n.txt"
done

# 2026-12-24 (from 05:01 UTC, at 8e889c6): the next step named in README.md - a weight between
# (2.0: the z term's weight per metre then equals CenterPoint's loc_weight 2.0 on z in metres) at
# the leaderboard's 20-epoch recipe, seeds 0 and 1 side by side (the two seeds whose default-weight
# 20-epoch runs in ../leaderboard_synth_10hz scored lowest), beside VoxelNet's 20-epoch seeds 0
# and 1 (four runs of one thread on two cores).
LONG="eval.every=2 train.until_plateau=true train.max_epochs=20 threads=1 train.progress=false results_dir=$R"
python -m bench.train model=pillarbin_cpu seed=0 train=cpu model.head.loss_weights.z=2.0 $LONG resume=true &
python -m bench.train model=pillarbin_cpu seed=1 train=cpu model.head.loss_weights.z=2.0 $LONG resume=true &
wait
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# Then seed 2 alone (beside VoxelNet's two runs), so that the weight has three seeds as the default has.
python -m bench.train model=pillarbin_cpu seed=2 train=cpu model.head.loss_weights.z=2.0 $LONG resume=true
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
