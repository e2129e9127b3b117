# The embedded default: a synthetic KITTI-format dataset (HDL-64E at KITTI's 10 Hz density,
# 0.1728 deg azimuth step; dataset=synth_dense for the 0.08 deg preset), generated on first use by
# bench.synth into ${data_dir} and reused afterwards (bench.data.default.ensure_dataset). Each
# frame has its road plane in training/planes/ (docs/data_fidelity.md).
name: synth_hdl64_10hz
# Where the data is read from. Generation (below) writes only into cache_root, so a dataset.root
# that does not exist is an error naming it; set dataset.cache_root=DIR to generate into DIR.
root: ${.cache_root}
cache_root: ${data_dir}/synth_${.generate.sensor}_n${.generate.num_frames}_s${.generate.seed}
# Keyword arguments of bench.synth.generate(out_dir=cache_root, ...); remove the block to never generate.
# A cached root made with other values is an error listing them (checked against its generate.json).
generate:
  _target_: bench.synth.generate
  num_frames: 800
  sensor: hdl64_10hz
  seed: 0
  # Each cloud's points beam by beam from the top beam down, as KITTI's files (bench.synth.raycast).
  # Roots generated before 2026-12-22 are bottom_first (their generate.json lacks the key: an error
  # naming it). A voxelizer keeps the first points of a crowded voxel at test time, so this matters.
  beam_order: top_first
velodyne_dir: velodyne
num_features: 4
# Keep only points inside the camera image (OpenPCDet KITTI FOV_POINTS_ONLY): labels exist only there.
fov_only: true
class_names: [Car, Pedestrian, Cyclist]
point_cloud_range: [0, -39.68, -3, 69.12, 39.68, 1]
train_split: train
val_split: val
# Train-time augmentation (OpenPCDet's KITTI recipe); set either to null to switch it off.
augment:
  _target_: bench.data.augment.GlobalAugment
  flip_y: true
  rotation: [-0.78539816, 0.78539816]
  scaling: [0.95, 1.05]
  translation_std: [0.0, 0.0, 0.0]
gt_sampling:
  _target_: bench.data.gt_database.GTSampler
  _partial_: true        # the dataset supplies root, class_names, velodyne_dir
  db_split: ${..train_split}
  # OpenPCDet's tools/cfgs/kitti_models/pointpillar.yaml: SAMPLE_GROUPS Car:15, Pedestrian:15,
  # Cyclist:15 drawn every frame (LIMIT_WHOLE_SCENE: False), USE_ROAD_PLANE: True. (Its base
  # dataset_configs/kitti_dataset.yaml, which second.yaml keeps, has 20/15/15 filling each frame up
  # to the count: limit_whole_scene=true; pv_rcnn.yaml has 15/10/10.)
  sample_counts: {Car: 15, Pedestrian: 15, Cyclist: 15}
  limit_whole_scene: false
  use_road_plane: true   # the simulator writes every frame's plane; a root without them is an error
  min_points: {Car: 5, Pedestrian: 5, Cyclist: 5}
  ignore_difficulty: [-1]
  dontcare_max_overlap: 0.0
  db_root: null          # default <root>/gt_database; set it when the root is read-only
