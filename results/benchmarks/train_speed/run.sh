#!/bin/sh
# Training throughput before/after, each model's variants interleaved in one run (bench.profile
# mode=train; docs/training_speed.md). From the repository root:
#   sh results/benchmarks/train_speed/run.sh [OUT_DIR]
# Writes OUT_DIR/<model>.json (default results/benchmarks/train_speed/) and prints one line per variant.
set -e
OUT=${1:-results/benchmarks/train_speed}
mkdir -p "$OUT"
for m in pointpillars_cpu pillarbin_cpu second_lite_cpu; do
  python -m bench.profile mode=train model=$m train_bench.rounds=6 train_bench.steps=2 \
      results_dir=/tmp/train_speed_bench
  cp "/tmp/train_speed_bench/profile/profile_${m}_cpu_fp32__mode=train,train_bench.rounds=6,train_bench.steps=2/train_speed.json" \
      "$OUT/$m.json"
done
