# Primary config of `python -m bench.deploy.compare` (bench/deploy/compare.py): torch fast path,
# ONNX Runtime and OpenVINO timed interleaved in one process on the real KITTI frame.
defaults:
  - _self_
  - override hydra/job_logging: stdout

models: [pointpillars, pillarbin, second_lite]      # KITTI-sized configs
runners: [torch/fp32, onnxruntime/fp32, openvino/fp32, torch/bf16, openvino/bf16]
points: ../shared/kitti_samples/training/velodyne_reduced/000134.bin
seed: 0
threads: null            # null = torch's default (all cores); the ONNX runtimes get the same count
warmup: 3
rounds: 6
per_round: 2
stage_iterations: 3
out_dir: results/runtimes

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
