#!/bin/sh
# The 20-epoch PointPillars and Pillar-Bin (seed 0) scored on the val split as committed (bottom
# beam first), with each cloud's points in a fixed random order, reversed (top beam first), and
# with 64 points a pillar at test time. Ran 2026-12-21 23:30-23:55 UTC beside two trainings, on
# the bottom-first root, writing to /tmp/order/<model>_<variant>/; the ap.json files are copied
# here as order_variants/<model>_<variant>.json (predictions not kept). From the repository root.
# The runs read data/synth_hdl64_10hz_n800_s0 as it was then (bottom first; in this checkout now
# data/synth_hdl64_10hz_n800_s0_bottom_first, or python -m bench.synth ... beam_order=bottom_first):
# to rerun it, put that root back at the runs' path.
R=results/leaderboard_synth_10hz
S="_synth_hdl64_10hz_s0__eval.every=2,train.max_epochs=20,train.progress=false,train.until_plateau=true"
for m in pointpillars_cpu pillarbin_cpu; do for v in file shuffled reversed cap64; do
  mkdir -p /tmp/order/${m}_$v
  OMP_NUM_THREADS=1 python $R/beam_order/order_variants.py "$R/runs/$m$S/checkpoints/epoch_020.pt" $v /tmp/order/${m}_$v
  cp /tmp/order/${m}_$v/ap.json $R/beam_order/order_variants/${m}_$v.json
done; done
