#!/bin/sh
# The committed runs of this leaderboard re-scored on the same val frames listed top beam first
# (KITTI's order; bench.synth since 2026-12-22) instead of bottom beam first (the order they were
# trained and scored on). README.md here. From the repository root, in the project's venv.
set -e
R=results/leaderboard_synth_10hz
ROOT=${ROOT:-data/synth_hdl64_10hz_n800_s0_top_first}
# The default dataset's frames as the simulator now writes them (what dataset=synth generates).
[ -d "$ROOT" ] || python -m bench.synth out_dir=$ROOT num_frames=800 sensor=hdl64_10hz seed=0 beam_order=top_first
score() {   # run folder, checkpoint file (quoted for Hydra: run folder names hold '=' and ',')
    [ -f "$R/beam_order/evals/$1/eval.json" ] && return 0
    OMP_NUM_THREADS=1 python -m bench.eval "checkpoint='$R/runs/$1/checkpoints/$2'" dataset_root=$ROOT \
        "out_dir='$R/beam_order/evals/$1'" > /dev/null
}
# The runs whose checkpoints this checkout still holds (the other 5-epoch rows were trained in
# earlier checkouts); the 20-epoch rows first; two queues side by side. A run already scored is skipped.
(score "pointpillars_cpu_synth_hdl64_10hz_s0__eval.every=2,train.max_epochs=20,train.progress=false,train.until_plateau=true" epoch_020.pt
 score "pillarbin_cpu_synth_hdl64_10hz_s0__eval.every=2,train.max_epochs=20,train.progress=false,train.until_plateau=true" epoch_020.pt
 score "second_lite_cpu_synth_hdl64_10hz_s0__eval.every=2,train.max_epochs=10,train.progress=false,train.until_plateau=true" epoch_010.pt
 score "pillarbin_cpu_synth_hdl64_10hz_s2__eval.every=1,model.head.z_init=-1.0,train.progress=false" epoch_005.pt
 score "pillarbin_cpu_synth_hdl64_10hz_s0__eval.every=1,model.head.bin_width=0.4,model.head.z_init=-1.0,train.progress=false" epoch_005.pt
 score "pillarbin_cpu_synth_hdl64_10hz_s0__eval.every=1,model.head.templates=false,model.head.z_init=-1.0,train.progress=false" epoch_005.pt) &
(score "pointpillars_cpu_synth_hdl64_10hz_s1__eval.every=2,train.max_epochs=20,train.progress=false,train.until_plateau=true" epoch_020.pt
 score "second_lite_cpu_synth_hdl64_10hz_s0__eval.every=2,train.max_epochs=20,train.progress=false,train.until_plateau=true" epoch_020.pt
 score "pointpillars_cpu_synth_hdl64_10hz_s2__eval.every=1,train.progress=false" epoch_005.pt
 score "pointpillars_cpu_synth_hdl64_10hz_s0__eval.every=1,train.progress=false,train.speed.bf16_stages=.backbone." epoch_005.pt
 score "pillarbin_cpu_synth_hdl64_10hz_s0__eval.every=1,model.head.z_init=-1.0,train.progress=false,train.speed.bf16_stages=.backbone." epoch_005.pt
 score "pillarbin_cpu_synth_hdl64_10hz_s0__eval.every=1,model.head.bin_yaw=30,model.head.z_init=-1.0,train.progress=false" epoch_005.pt) &
wait
python $R/beam_order/table.py
