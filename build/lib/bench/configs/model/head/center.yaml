# @package model.head
# CenterPoint head (OpenPCDet's CenterHead with a single class group, as its Waymo configs).
_target_: models.heads.center.CenterHead
_partial_: true
shared_channels: 64
num_conv: 2             # per branch: one 3x3 conv + BN + ReLU, then the output conv
gaussian_overlap: 0.1
min_radius: 2
cls_weight: 1.0
loc_weight: 2.0
code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]   # dx, dy, z, log l, log w, log h, cos, sin
peak_kernel: 3          # 3x3 max-pool peak extraction in decode; 1 turns it off (OpenPCDet's decode)
