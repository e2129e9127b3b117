# The embedded default: a synthetic KITTI-format dataset (HDL-64E-like LiDAR), generated on first
# use by bench.synth into ${data_dir} and reused afterwards (bench.data.default.ensure_dataset).
name: synth_hdl64
# Where the data is read from. Generation (below) writes only into cache_root, so a dataset.root
# that does not exist is an error naming it; set dataset.cache_root=DIR to generate into DIR.
root: ${.cache_root}
cache_root: ${data_dir}/synth_hdl64_n${.generate.num_frames}_s${.generate.seed}
# Keyword arguments of bench.synth.generate(out_dir=cache_root, ...); remove the block to never generate.
# A cached root made with other values is an error listing them (checked against its synth_meta.json).
generate:
  _target_: bench.synth.generate
  num_frames: 800
  sensor: hdl64
  seed: 0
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
  sample_counts: {Car: 15, Pedestrian: 10, Cyclist: 10}
  min_points: {Car: 5, Pedestrian: 5, Cyclist: 5}
  ignore_difficulty: [-1]
  dontcare_max_overlap: 0.0
  db_root: null          # default <root>/gt_database; set it when the root is read-only
