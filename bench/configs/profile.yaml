# Primary config of `python -m bench.profile` (see bench/profile.py): memory and FPS without
# training, random weights or a checkpoint, synthetic or real frames.
defaults:
  - _self_
  - model: pointpillars_cpu

seed: 0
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
        exclude_keys: [model, device, precision, results_dir, run_name, checkpoint, points, seed, warmup, iterations, threads, synthetic.frames, onnx]
