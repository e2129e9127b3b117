#!/usr/bin/env bash
# N two-rank smoke runs of bench.train under torchrun (the run of
# tests/test_distributed_cli.py's resume step, without the failure injection), one line per run
# appended to OUT ("i rc=... seconds"), the output of a failed run kept beside it. Run from the
# repository root, in its venv; the tiny dataset is generated into DATA on first use.
#   usage: results/flaky_tests/gloo_exit/smoke_loop.sh N OUT DATA
set -u
n=$1 out=$(realpath "$2") data=$(realpath -m "$3")
export OMP_NUM_THREADS=1 PYTHONPATH=$PWD
[ -d "$data" ] || python -c "
from hydra import compose, initialize_config_dir
from bench.data.default import ensure_dataset
with initialize_config_dir(config_dir='$PWD/configs', version_base='1.3'):
    ensure_dataset(compose('train', overrides=['dataset=synth_tiny', 'data_dir=$data']).dataset)"
for i in $(seq 1 "$n"); do
  res=$(mktemp -d); t0=$(date +%s)
  python -m torch.distributed.run --standalone --nproc_per_node=2 -m bench.train model=pointpillars_cpu \
    train=smoke dataset=synth_tiny data_dir="$data" results_dir="$res" threads=1 train.max_batches_per_epoch=2 \
    eval.bootstrap=0 dist.timeout_s=60 > "$out.$i.txt" 2>&1; rc=$?
  echo "$i rc=$rc $(( $(date +%s) - t0 ))s" >> "$out"; [ $rc = 0 ] && rm "$out.$i.txt"; rm -rf "$res"
done
