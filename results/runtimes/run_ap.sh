#!/bin/sh
# AP of the val split with the network run by each runtime / precision, against torch fp32
# (results/runtimes/runtime_ap.md). Usage, from the repository root:
#   sh results/runtimes/run_ap.sh [RUN_DIR ...]      # bench.train run folders (default: the one below)
# For each run: its last epoch checkpoint evaluated by bench.eval once per runtime x precision;
# the eval.json of each goes to results/runtimes/runtime_ap/<model>_<runtime>_<precision>.json,
# a refusal (a pair this CPU cannot run) to <model>_<runtime>_<precision>.refused.txt; the load
# average before and after each evaluation to runtime_ap/machine.txt. Then the table.
# PAIRS="onnxruntime:int8 ..." runs only those runtime:precision pairs.
set -u
OUT=results/runtimes/runtime_ap
PY=${PY:-python}
mkdir -p "$OUT"
[ $# -gt 0 ] || set -- "/work/runs/runs/pointpillars_cpu_synth_hdl64_10hz_s0__eval.every=1"
{ echo "host: $(uname -n), $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //')";
  echo "cpu flags (bf16/avx512/amx): $(grep -m1 '^flags' /proc/cpuinfo | tr ' ' '\n' | grep -E 'avx512|bf16|amx' | tr '\n' ' ')"; } > "$OUT/machine.txt"
for RUN in "$@"; do
  MODEL=$($PY -c "import json,sys; print(json.load(open(sys.argv[1]))['model'])" "$RUN/metrics.json")
  CK=$(ls "$RUN"/checkpoints/epoch_*.pt | sort | tail -1)
  echo "$MODEL: $CK" >> "$OUT/machine.txt"
  # The pairs run side by side (AP does not depend on load; their latencies then share the CPU).
  for PAIR in ${PAIRS:-torch:fp32 onnxruntime:fp32 onnxruntime:int8 openvino:fp32 openvino:bf16}; do
    RT=${PAIR%%:*}; P=${PAIR##*:}; NAME=${MODEL}_${RT}_${P}
    (
      echo "$NAME start $(date -u +%H:%M:%S) load $(cut -d' ' -f1-3 /proc/loadavg)" >> "$OUT/machine.txt"
      if nice -n 10 $PY -m bench.eval checkpoint="'$CK'" runtime=$RT precision=$P out_dir=/tmp/runtime_ap/$NAME \
          > /tmp/runtime_ap_$NAME.log 2>&1; then
        cp /tmp/runtime_ap/$NAME/eval.json "$OUT/$NAME.json"
      else
        tail -1 /tmp/runtime_ap_$NAME.log > "$OUT/$NAME.refused.txt"
      fi
      echo "$NAME end   $(date -u +%H:%M:%S) load $(cut -d' ' -f1-3 /proc/loadavg)" >> "$OUT/machine.txt"
    ) &
  done
  wait
done
$PY results/runtimes/runtime_ap_table.py "$OUT"
