# Primary config of `python -m bench.profile` (see bench/profile.py): memory and FPS without
# training, random weights or a checkpoint, synthetic or real frames.
defaults:
  - _self_
  - model: pointpillars_cpu
  - dataset: synth            # mode=train reads its train split (generated on first use)

mode: infer               # infer: inference memory and speed; train: training throughput (train_bench)
seed: 0
data_dir: data            # mode=train: where generated datasets are cached
device: auto              # cpu | cuda | cuda:N | auto
precision: fp32           # fp32 | bf16 (torch, openvino) | int8 (onnxruntime: bench.deploy.quantize)
bf16_stages: [backbone]   # with bf16: which of encoder, backbone, head run in bf16
fast_path: true           # BN folding + channels-last (models.inference); false = the plain Detector
runtime: auto             # auto: openvino for pillar detectors on a CPU when installed, else torch (results/runtimes/NOTES.md) | torch | onnxruntime | openvino
onnx: null                # with an ONNX runtime: a python -m bench.export output; null = export into the run folder
checkpoint: null          # a bench.train checkpoint (.pt), an OpenPCDet one (model_state) or a state dict
points: null              # KITTI .bin file(s): one path or a list; null = synthetic frames
synthetic:
  frames: 5               # frames simulated with bench.synth (hdl64), cycled through
  sensor: hdl64
  seed: 0
warmup: 10
iterations: 50
threads: null             # torch intra-op threads; null = torch's default
# mode=train (bench.loop.train_speed; docs/training_speed.md): forward + backward + optimizer step
# of each variant on the same batches, interleaved round by round; data loading timed apart.
train_bench:
  batch_size: 4
  batches: 4              # distinct batches, read and augmented once (their time is the data figure)
  rounds: 6               # each round runs every variant `steps` steps; order alternates per round
  steps: 2
  variants:               # name: train.speed options; the first is the baseline
    default: {}                             # the loop's default train.speed (train/cpu.yaml): all off
    batch_targets: {batch_targets: true}    # the anchor targets of a batch in one dense pass
    channels_last: {channels_last: true}
    bf16: {bf16_stages: [backbone]}
    bf16_channels_last: {bf16_stages: [backbone], channels_last: true}
results_dir: results
run_name: profile_${model.name}_${device_kind:${device}}_${precision}${run_suffix:${hydra:job.override_dirname}}

hydra:
  run:
    dir: ${results_dir}/profile/${run_name}
  sweep:
    dir: ${results_dir}/profile
    subdir: ${run_name}
  output_subdir: .hydra
  job:
    chdir: false
    config:
      override_dirname:
        kv_sep: "="
        item_sep: ","
        exclude_keys: [model, dataset, data_dir, device, precision, results_dir, run_name, checkpoint, points, seed, warmup, iterations, threads, synthetic.frames, onnx]
