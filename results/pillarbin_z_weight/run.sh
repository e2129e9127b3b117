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
