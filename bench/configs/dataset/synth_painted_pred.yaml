# The default synthetic set painted with the PREDICTED classes of a trained segmentation network
# (SeSame as deployed: x, y, z, r + one-hot of the argmax, 8 features). Painted once into
# training/velodyne_painted_pred/ with a manifest recording the checkpoint's SHA-256; a later run
# naming another checkpoint stops, naming the manifest (bench/data/painting.py). Train the network
# first (docs/detectors_voxelnet_sesame.md):
#   python -m bench.train model=seg_pillar_cpu dataset=synth_painted_gt
#   python -m bench.train model=sesame_pillar_cpu dataset=synth_painted_pred \
#     dataset.paint.checkpoint=results/runs/seg_pillar_cpu_synth_hdl64_10hz_painted_gt_s0/checkpoints/epoch_005.pt
defaults:
  - synth
  - _self_

name: synth_hdl64_10hz_painted_pred
velodyne_dir: velodyne_painted_pred
num_features: 8
paint:
  source_velodyne_dir: velodyne
  segmenter: seg_pillar_cpu   # configs/model/<name>.yaml: the network the checkpoint was trained as
  checkpoint: null            # its .pt (required to paint; bench.profile times random weights without one)
