# Primary config of `python -m bench.leaderboard` (see bench/leaderboard.py).
results_dir: results
out_dir: ${results_dir}/leaderboard   # leaderboard.{md,csv,tex} + tables/*.csv + *.png
format: md                            # what is printed: md | csv | latex (all three are written)
ap_set: R40                           # R40 | R11
metrics: [3d, bev]                    # AP tables, in order
classes: null                         # null: every class the runs report
main: {cls: Car, metric: 3d, difficulty: moderate}   # the figure for the noise check and AP-vs-FPS
recall: {stage: pre_nms, metric: 3d, iou: 0.7}       # the recall-vs-RoIs table and plot
budgets_cpu_min: [10, 20, 30]         # the equal-budget table: main figure within B training CPU-minutes
title: "Leaderboard"

hydra:
  run:
    dir: ${out_dir}
  output_subdir: null                 # no .hydra/ folder
  job:
    chdir: false
defaults:
  - _self_
  - override hydra/job_logging: stdout   # no log file: the leaderboard writes only its own outputs
