# Real KITTI painted with semantic labels you supply: one SemanticKITTI-layout .label per
# velodyne frame (uint32, class id in the lower 16 bits, SemanticKITTI's ids: 10 car, 30 person,
# 31 bicyclist, ...) in training/${.paint.labels_dir}/, e.g. Cylinder3D's predictions as SeSame
# makes them. See docs/detectors_voxelnet_sesame.md.
defaults:
  - kitti
  - _self_

name: kitti_painted
velodyne_dir: velodyne_painted
num_features: 8
paint:
  labels_dir: labels_cylinder3d
  source_velodyne_dir: velodyne
