# Primary config of `python -m bench.export` (see bench/export.py): the detector's network as
# ONNX graphs (bench/deploy/export.py says what exports and what stays in torch).
defaults:
  - _self_
  - model: pointpillars_cpu
  - override hydra/job_logging: stdout   # no log file: the export writes only its own outputs

seed: 0                   # random weights when no checkpoint is given
checkpoint: null          # a bench.train checkpoint (.pt), an OpenPCDet one (model_state) or a state dict
points: null              # a KITTI .bin to trace on; null = one synthetic frame (bench.synth hdl64)
out: ${model.name}.onnx   # the network graph; <stem>.encoder/.backbone/.head.onnx and <stem>.json beside it
stages: true              # also one graph per stage (what bench.profile runtime=... times stage by stage)
opset: 17
verify: true              # run the graphs in ONNX Runtime (when installed) and report max |onnx - torch|
tolerance: 1.0e-4         # verify fails (exit 1) above this absolute difference

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
