# @package model.head
# Pillar-Bin's bin-based head (Drones 2025, 9, 686, Sec. 2.1.3 / Algorithm 1): per foreground
# BEV cell, x / y offset bins over +-search_range, yaw bins over the full turn, per-class size
# templates, a residual inside each chosen bin, z regressed directly (starting from z_init). See models/heads/bin.py.
# Built by the detector as head(in_channels=..., grid=..., class_names=...).
# The paper's ablation grid is these four keys: bin_width {0.1, 0.2, 0.4},
# search_range {0.4, 0.6, 0.8, 1.0}, bin_yaw {10, 15, 30}, templates {true, false}
# (configs/experiment/pillarbin_ablation.yaml sweeps them).
_target_: models.heads.bin.BinHead
_partial_: true
bin_width: 0.2          # metres; x / y bins: n_xy = 2 * search_range / bin_width
search_range: 0.6       # metres; a cell is foreground when the centre is within +-search_range in x and y
bin_yaw: 15.0           # degrees; n_yaw = 360 / bin_yaw
templates: true         # false: regress log(l, w, h) directly instead of template + residual
size_templates:         # (l, w, h) per class, K rows each (same K for every class); KITTI means
  Car: [[3.9, 1.6, 1.56]]
  Pedestrian: [[0.8, 0.6, 1.73]]
  Cyclist: [[1.76, 0.6, 1.73]]
# z 2.0 (1.0 until 2026-12-24): the z term's weight per metre then equals CenterPoint's (loc_weight
# 2.0 on z in metres). At the 20-epoch CPU recipe, three seeds: Car 3D AP_R40 moderate 76.79 +- 2.68
# against 51.75 +- 19.74 with 1.0, BEV 94.52 against 95.31 (results/pillarbin_z_weight/README.md).
loss_weights: {cls: 1.0, bin: 1.0, res: 1.0, z: 2.0, size: 1.0}
focal_alpha: 0.25
focal_gamma: 2.0
smooth_l1_beta: 0.1111111111111111   # 1/9, as the anchor head
prior_prob: 0.01
z_init: -1.0            # metres: the z output's starting bias, the Car anchors' centre height (0 = the sensor's; results/leaderboard_synth_10hz)
