# python -m bench.eval gt_dir=LABEL_DIR pred_dir=PRED_DIR [out=FILE.json] [split=FILE]
# KITTI AP as the official devkit computes it (R11 and R40; bbox, aos, bev, 3d), plus bootstrap
# 95% intervals over frames. Paths are relative to where you run it.
gt_dir: null           # required: ground-truth label_2 folder (NNNNNN.txt, 15 fields a line)
pred_dir: null         # required: predictions (NNNNNN.txt, 16 fields: score last); a missing file = no detections
split: null            # optional: file with one frame id a line (default: every label in gt_dir)
out: null              # optional: write the result JSON here (atomically)
classes: [Car, Pedestrian, Cyclist]
relaxed: false         # also BEV / 3D at 0.5 / 0.25 / 0.25 (under "relaxed" in the JSON)
bootstrap: 200         # resamples for the 95% intervals; 0 switches them off
seed: 0                # resampling seed
show_intervals: true   # print the intervals under the table
# Or evaluate a trained checkpoint on its run's val split (bench.api.evaluate_checkpoint):
checkpoint: null       # RUN/checkpoints/epoch_NNN.pt of a bench.train run (its metrics.json gives the config)
runtime: torch         # torch | onnxruntime | openvino: what runs the network (docs/deployment.md)
precision: fp32        # torch: fp32 | bf16 (models.inference's fast path); onnxruntime: fp32 | int8; openvino: fp32 | bf16
bf16_stages: [backbone]   # with bf16: which of encoder, backbone, head run in bf16
onnx: null             # ONNX runtimes: a bench.export output of this checkpoint (null: exported now)
threads: null          # ONNX runtimes' threads (null: torch's)
calibration_frames: 8  # int8: calibrated on the first N train-split frames
num_rois: null         # two-stage detectors: refine only the first K RoIs (the AP-at-K-RoIs study)
out_dir: null          # default RUN/eval_<precision>/ (torch), RUN/eval_<runtime>_<precision>/
max_frames: null       # first N val frames only (null: the run's own eval.max_frames)
device: cpu            # cpu | cuda | auto
dataset_root: null     # score the val split as read from this KITTI root (null: the run's own root)

# Nothing but the files asked for (out=, out_dir=): no outputs/<timestamp>/ folder, no log file.
defaults:
  - _self_
  - override hydra/job_logging: stdout

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
