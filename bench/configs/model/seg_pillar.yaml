# A light pillar segmentation network (models/segmentation/pillar_seg.py): each point classified
# into SeSame's 4 classes [background, car, pedestrian, cyclist], the source of predicted painting
# (dataset=synth_painted_pred). The detectors' PillarEncoder (0.16 m pillars over the
# PointPillars range, 432 x 496) and RPN at stride 1 (levels at strides 1 / 2 / 4, upsampled back
# and concatenated), then a per-point classifier on [point MLP ‖ its pillar cell's BEV feature].
# Trained by bench.train on a dataset with ground-truth semantics (dataset=synth_painted_gt):
# python -m bench.train model=seg_pillar_cpu dataset=synth_painted_gt (docs/detectors_voxelnet_sesame.md).
name: seg_pillar
class_names: [background, car, pedestrian, cyclist]   # bench.data.semantic_kitti.DETECTION_CLASSES
point_cloud_range: [0.0, -39.68, -3.0, 69.12, 39.68, 1.0]
voxel_size: [0.16, 0.16, 4.0]
max_points_per_voxel: 32
max_voxels: [16000, 40000]      # (train, test)
num_point_features: 4           # x, y, z, r: the network paints plain clouds
pfn_filters: [64]

segmenter:
  _target_: models.segmentation.pillar_seg.PillarSegmenter
  name: ${model.name}
  class_names: ${model.class_names}
  num_point_features: ${model.num_point_features}
  point_channels: 32
  head_channels: [64]
  # Points are mostly background (4 val frames of synth_tiny: 92 % background, 7.6 % car, 0.2 %
  # pedestrian, 0.2 % cyclist); the rarer classes weigh more in the cross-entropy.
  class_weights: [1.0, 2.0, 8.0, 8.0]
  voxelizer:
    _target_: models.encoders.voxelize.Voxelizer
    point_cloud_range: ${model.point_cloud_range}
    voxel_size: ${model.voxel_size}
    max_points_per_voxel: ${model.max_points_per_voxel}
    max_voxels: ${model.max_voxels}
  encoder:
    _target_: models.encoders.pillar.PillarEncoder
    point_cloud_range: ${model.point_cloud_range}
    voxel_size: ${model.voxel_size}
    num_filters: ${model.pfn_filters}
    num_point_features: ${model.num_point_features}
  backbone:
    _target_: models.backbones.rpn.RPN
    _partial_: true            # built with in_channels = the encoder's out_channels
    layer_nums: [1, 2, 2]
    layer_strides: [1, 2, 2]   # the first level at the pillar resolution: one BEV cell a pillar
    num_filters: [64, 128, 256]
    upsample_strides: [1, 2, 4]
    num_upsample_filters: [64, 64, 64]
