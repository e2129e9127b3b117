# Real KITTI painted with the predictions of a segmentation network of the harness (see
# synth_painted_pred.yaml): training/velodyne_painted_pred/ is written into the KITTI root, with a
# manifest of the checkpoint's SHA-256. The network must have been trained on data like KITTI's
# (docs/detectors_voxelnet_sesame.md, "Real KITTI"); one trained on the simulator alone carries
# its domain gap into the painting. Predicted labels of another network (Cylinder3D): kitti_painted.
defaults:
  - kitti
  - _self_

name: kitti_painted_pred
velodyne_dir: velodyne_painted_pred
num_features: 8
paint:
  source_velodyne_dir: velodyne
  segmenter: seg_pillar
  checkpoint: null
