# PointPillars at the CPU size (configs/model/size/pillar_cpu.yaml); everything else as
# configs/model/pointpillars.yaml.
defaults:
  - pointpillars
  - size: pillar_cpu
  - _self_

name: pointpillars_cpu
