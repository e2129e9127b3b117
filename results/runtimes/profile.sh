#!/bin/sh
# Peak memory and latency of KITTI PointPillars on the real frame in each runtime, one
# bench.profile process per runtime (the same protocol; run one after another, so their
# latencies are NOT interleaved: for ratios see compare.json).
set -e
F=../shared/kitti_samples/training/velodyne_reduced/000134.bin
for rt in torch onnxruntime openvino; do
  python -m bench.profile model=pointpillars points=$F device=cpu warmup=3 iterations=10 runtime=$rt results_dir=results/runtimes
done
