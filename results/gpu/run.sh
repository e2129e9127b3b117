#!/bin/sh
# GPU latency, FPS and memory of the detectors that run without spconv, and the training step's
# throughput, on a lent device machine (its image has torch and CUDA but neither Hydra nor
# spconv, and no package index). One prepared command, so that a session's 15 device minutes
# are spent measuring. Before the call, in the checkout (the folder is git-ignored):
#   mkdir -p .gpu_wheels && cp ../shared/wheels/gpu/*.whl .gpu_wheels/
# then the device tool's run with command="sh results/gpu/run.sh", carry=[".gpu_wheels"],
# timeout_s=540. It writes into $OUT: gpu_profiles.json (every profile record, each naming its
# device), run.log and nvidia_smi.txt. Copy them into results/gpu/<date>_<gpu>/ and say there
# which machine gave them. Locally (a smoke test of this script): OUT=/tmp/o DEV=cpu ITER=2 WARM=1.
set -u
OUT=${OUT:?set OUT (the device tool sets it)}
DEV=${DEV:-cuda}; ITER=${ITER:-100}; WARM=${WARM:-20}; PER=${PER:-90}
site=${TMPDIR:-/tmp}/gpu_site; R=${TMPDIR:-/tmp}/gpu_results; D=${TMPDIR:-/tmp}/gpu_data
mkdir -p "$OUT" "$R"
log="$OUT/run.log"
if ! python -c "import hydra" 2>/dev/null; then
  python -m pip install -q --no-index --no-deps --target "$site" .gpu_wheels/*.whl >> "$log" 2>&1
  export PYTHONPATH="$site:$PWD"
else
  export PYTHONPATH="$PWD"
fi
(nvidia-smi || echo "no nvidia-smi") > "$OUT/nvidia_smi.txt" 2>&1
python -c "import torch, sys; print('python', sys.version.split()[0], 'torch', torch.__version__, 'cuda', torch.cuda.is_available())" >> "$log" 2>&1
step() {   # NAME COMMAND...: one measurement, its own time limit, its failure logged and passed over
  name=$1; shift
  echo "== $name: $*" >> "$log"
  timeout "$PER" "$@" >> "$log" 2>&1 || echo "!! $name failed or timed out (rc=$?)" >> "$log"
}
P="device=$DEV results_dir=$R warmup=$WARM iterations=$ITER synthetic.frames=3"
# Inference: the paper-sized (KITTI) and the CPU-sized pillar detectors, float32 and bf16.
for m in ${MODELS:-pointpillars pillarbin sesame_pillar pointpillars_cpu pillarbin_cpu sesame_pillar_cpu}; do
  for p in fp32 bf16; do step "$m/$p" python -m bench.profile model=$m precision=$p $P; done
done
# A sparse (spconv) detector: recorded as refused (spconv is not on the image) or measured.
step second_lite_cpu/fp32 python -m bench.profile model=second_lite_cpu precision=fp32 $P
# Training throughput (forward + backward + optimizer step, each timed to a CUDA synchronisation;
# data loading timed apart) on the tiny set, float32: train.speed's bf16 stages and channels-last
# are CPU options (`apply` turns them off elsewhere; CUDA's mixed precision is train.amp).
for m in pointpillars_cpu pillarbin_cpu pointpillars; do
  step "$m/train" python -m bench.profile mode=train model=$m dataset=synth_tiny data_dir="$D" \
      '~train_bench.variants' '+train_bench.variants={default:{}}' device=$DEV results_dir=$R
done
python results/gpu/collect.py "$R" "$OUT/gpu_profiles.json" >> "$log" 2>&1
tail -n 40 "$log"
