# PV-RCNN++ sized to train on a 2-core CPU: the first stage of centerpoint_cpu (configs/model/size/
# voxel_cpu.yaml: 0.1 x 0.1 x 0.4 m voxels, sparse channels 4, 8, 16, 16 -> 64 BEV channels, RPN
# [2, 2]); 512 keypoints; VectorPool with fewer channels and at most 32 support points a cube;
# a 4^3 RoI grid, 64 RoIs sampled of 128 kept in training, 50 in test; RoI head FC 128, 128.
defaults:
  - pv_rcnn_pp
  - size: voxel_cpu
  - _self_

name: pv_rcnn_pp_cpu
num_keypoints: 512
roi_grid_size: 4
max_neighbors: 32

detector:
  proposals:
    pre_nms_top_n_train: 1000
    post_nms_top_n_train: 128
    pre_nms_top_n_test: 300
    post_nms_top_n_test: 50
  pfe:
    num_output_features: 32
    layers:
      raw_points:
        num_channels_of_local_aggregation: 8
        msg_post_mlps: [16]
        groups:
          - {num_local_voxel: [2, 2, 2], radius: 0.2, post_mlps: [16]}
          - {num_local_voxel: [3, 3, 3], radius: 0.4, post_mlps: [16]}
      x_conv3:
        num_reduced_channels: 8
        num_channels_of_local_aggregation: 8
        msg_post_mlps: [32]
        groups:
          - {num_local_voxel: [3, 3, 3], radius: 1.2, post_mlps: [32]}
          - {num_local_voxel: [3, 3, 3], radius: 2.4, post_mlps: [32]}
      x_conv4:
        num_reduced_channels: 8
        num_channels_of_local_aggregation: 8
        msg_post_mlps: [32]
        groups:
          - {num_local_voxel: [3, 3, 3], radius: 2.4, post_mlps: [32]}
          - {num_local_voxel: [3, 3, 3], radius: 4.8, post_mlps: [32]}
  point_head:
    fc: [64, 64]
  roi_pool:
    num_reduced_channels: 16
    num_channels_of_local_aggregation: 8
    msg_post_mlps: [32]
    groups:
      - {num_local_voxel: [3, 3, 3], radius: 0.8, post_mlps: [32]}
      - {num_local_voxel: [3, 3, 3], radius: 1.6, post_mlps: [32]}
  roi_head:
    shared_fc: [128, 128]
    cls_fc: [128]
    reg_fc: [128]
    target_sampler:
      roi_per_image: 64
