# @package _global_
# Pillar-Bin's ablation (Drones 2025, 9, 686): the bin head's four design choices as a Hydra
# sweep, run with
#   python -m bench.train -m experiment=pillarbin_ablation
# Full grid: 3 bin widths x 4 search ranges x 3 yaw bins x templates on/off = 72 runs, on the
# CPU-sized model so each run is affordable; for the paper-sized model add model=pillarbin
# (the command line wins over this default). Narrow the grid on the command line, e.g.
#   python -m bench.train -m experiment=pillarbin_ablation model.head.search_range=0.6 model.head.templates=true
# (command-line values replace the sweep's list for that key). Each job writes
# results/runs/<run_name>/ as every train run does; run_name carries the swept values.
# Every combination tiles: 2 * search_range / bin_width is a whole number for all of them.
defaults:
  - override /model: pillarbin_cpu

hydra:
  sweeper:
    params:
      model.head.bin_width: 0.1,0.2,0.4
      model.head.search_range: 0.4,0.6,0.8,1.0
      model.head.bin_yaw: 10,15,30
      model.head.templates: true,false
