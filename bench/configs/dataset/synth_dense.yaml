# The synthetic default at the hdl64 preset's 0.08 deg azimuth step: about 2.2x the points of
# KITTI's 10 Hz frames (docs/data_fidelity.md).
defaults:
  - synth
  - _self_

name: synth_hdl64
generate:
  sensor: hdl64
