#!/usr/bin/env bash
# Run one test file N times in a checkout and count the outcomes, to measure a flaky test.
#   usage: results/flaky_tests/repeat.sh CHECKOUT TEST_FILE N OUT
# CHECKOUT's own `bench` is imported (python -m pytest puts the working directory first on
# sys.path); the file it loaded is recorded. OUT is written at the end, atomically.
set -euo pipefail
checkout=$1 test=$2 n=$3 out=$4
cd "$checkout"
tmp=$(mktemp)
{
  echo "# $n runs of: python -m pytest -q -p no:cacheprovider $test"
  echo "# checkout $(git rev-parse --short HEAD) ($(python -c 'import bench; print(bench.__file__)')),"
  echo "# $(date -u '+%Y-%m-%d %H:%M UTC'), $(nproc) cores, torch $(python -c 'import torch; print(torch.__version__)')"
  for _ in $(seq 1 "$n"); do
    python -m pytest -q -p no:cacheprovider "$test" 2>&1 | tail -1 | sed 's/ in [0-9.]*s.*//' || true
  done | sort | uniq -c | sed 's/^ */count /'
} > "$tmp"
mv "$tmp" "$out"
cat "$out"
