#!/usr/bin/env bash
# The main job's recipe (`python -m bench.train`: SECOND-lite, train=quickstart) at other seeds,
# side by side with one torch thread each (nothing else on the machine); records each run's
# leaderboard row, wall time and peak RSS into OUT (atomically, at the end), and copies each
# metrics.json beside it.
#   usage: results/main_job/seeds.sh OUT SEED...      (run from a checkout with its venv active)
set -euo pipefail
out=$(realpath -m "$1"); shift
work=$(mktemp -d)
tmp=$(mktemp)
echo "# python -m bench.train seed=S threads=1 (the main job's recipe) at $(git rev-parse --short HEAD), $(date -u '+%Y-%m-%d %H:%M') UTC, $(nproc) cores, by results/main_job/seeds.sh:" > "$tmp"
for s in "$@"; do
  /usr/bin/time -v python -m bench.train seed="$s" threads=1 results_dir="$work" train.progress=false \
    > "$work/s$s.out" 2> "$work/s$s.err" &
done
wait
for s in "$@"; do
  echo "## seed $s" >> "$tmp"
  grep -aE '^\|' "$work/s$s.out" | tail -3 >> "$tmp"
  grep -aE 'Elapsed|Maximum resident' "$work/s$s.err" >> "$tmp"
  cp "$(ls -d "$work"/runs/*_s"$s"*/ | head -1)metrics.json" "${out%.txt}_s${s}_metrics.json"
done
mv "$tmp" "$out"
cat "$out"
