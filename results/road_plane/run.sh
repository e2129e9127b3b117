#!/bin/sh
# Issue 12, item 3: what the road planes give. The main job's recipe (`python -m bench.train`:
# SECOND-lite, train=quickstart, 6 epochs on the default synth_hdl64_10hz) with GT-sampled boxes
# set on the target frame's road plane (the default, use_road_plane=true in the synthetic
# configs) against boxes kept at the height of the frame they came from (use_road_plane=false).
# bf16 for the backbone is forced, not `auto`, so that both arms train in one precision whatever
# a start-of-run timing finds; one torch thread a run. Run from the repository root with the
# venv active; each ARM:SEED item runs in turn (arm: planes | none), e.g.
#   results/road_plane/run.sh planes:0 none:0 planes:1 none:1
set -e
R=results/road_plane
for item in "$@"; do
  arm=${item%%:*}; seed=${item#*:}
  case $arm in
    planes) plane=true ;;
    none) plane=false ;;
    *) echo "unknown arm '$arm' in '$item' (planes | none)" >&2; exit 2 ;;
  esac
  python -m bench.train seed="$seed" threads=1 train.progress=false results_dir=$R \
      "train.speed.bf16_stages=[backbone]" dataset.gt_sampling.use_road_plane=$plane resume=true
done
