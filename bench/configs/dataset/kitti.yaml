# The real KITTI 3D object benchmark, laid out as the devkit expects under ${data_dir}/kitti
# (ImageSets/{train,val,test}.txt, training/{velodyne,label_2,calib,image_2}, testing/...).
# Nothing is downloaded: put (or link) the dataset there, or override dataset.root.
defaults:
  - synth
  - _self_

name: kitti
root: ${data_dir}/kitti
cache_root: null   # never generated
generate: null
velodyne_dir: velodyne   # or velodyne_reduced (points in the camera's field of view)
gt_sampling:
  use_road_plane: auto   # training/planes/ when present (as OpenPCDet's USE_ROAD_PLANE), else recorded heights
