#!/usr/bin/env bash
# The README's quickstart, verbatim, on a fresh clone of this repository; records what a new user sees.
#   usage: results/main_job/quickstart.sh OUT      (run from a checkout; OUT: the record to write)
# Clones HEAD into a new temporary folder beside ../shared (a symlink to this checkout's), makes a
# fresh venv there, runs the README's four lines, and writes the leaderboard row, /usr/bin/time's
# wall time and peak RSS, and pytest's summary into OUT (atomically, at the end).
set -euo pipefail
out=$(realpath -m "$1")
src=$(git rev-parse --show-toplevel)
shared=$(realpath "$src/../shared")
base=$(mktemp -d)
ln -s "$shared" "$base/shared"
git clone -q "$src" "$base/fresh"
cd "$base/fresh"
commit=$(git rev-parse --short HEAD)
python3 -m venv .venv && . .venv/bin/activate
t0=$(date -u '+%Y-%m-%d %H:%M')
pip install -q torch==2.13.0
pip install -q -e ".[dev]"
/usr/bin/time -v python -m bench.train > train.out 2> train.err
pytest -q > pytest.out 2>&1 || true
t1=$(date -u '+%H:%M')
tmp=$(mktemp)
{
  echo "# README quickstart on a fresh clone of $commit ($t0-$t1 UTC, $(nproc) cores), by results/main_job/quickstart.sh:"
  echo "#   pip install torch==2.13.0; pip install -e \".[dev]\"; /usr/bin/time -v python -m bench.train; pytest -q"
  echo "# python -m bench.train's leaderboard row, /usr/bin/time's wall time and peak RSS, pytest's summary:"
  grep -aE '^\|' train.out | tail -3
  grep -aE 'Elapsed|Maximum resident' train.err
  tail -1 pytest.out
} > "$tmp"
mv "$tmp" "$out"
cat "$out"
