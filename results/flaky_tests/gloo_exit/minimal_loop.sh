#!/usr/bin/env bash
# N rounds of ddp_exit.py under torchrun (2 ranks), each round every MODE in turn; one line per
# run appended to OUT ("MODE i rc=..."), the output of a failed run kept beside it.
#   usage: results/flaky_tests/gloo_exit/minimal_loop.sh N OUT [MODES]
set -u
n=$1 out=$(realpath "$2") modes=${3:-plain noddp del barrier exit}
here=$(dirname "$(realpath "$0")")
for i in $(seq 1 "$n"); do for mode in $modes; do
  MODE=$mode OMP_NUM_THREADS=1 python -m torch.distributed.run --standalone --nproc_per_node=2 \
    "$here/ddp_exit.py" > "$out.$mode.$i.txt" 2>&1; rc=$?
  echo "$mode $i rc=$rc" >> "$out"; [ $rc = 0 ] && rm "$out.$mode.$i.txt"
done; done
