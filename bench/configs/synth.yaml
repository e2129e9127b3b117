# python -m bench.synth out_dir=DIR num_frames=N sensor=hdl64|ugv32 seed=S
# Writes a KITTI-format root (training/velodyne, label_2, calib[, image_2], ImageSets/*.txt).
out_dir: null          # required: the dataset root to write (relative to where you run it)
num_frames: 100
sensor: hdl64          # hdl64 (HDL-64E, 0.08 deg) | hdl64_10hz (at KITTI's 10 Hz density, the default dataset's) | ugv32 (the Pillar-Bin paper's UGV LiDAR)
seed: 0                # frame i depends on (seed, i) only: same bytes whatever `workers` is
workers: null          # worker processes; null = all cores, 1 = in-process
val_fraction: 0.25     # share of frames in ImageSets/val.txt
write_images: false    # also write training/image_2 depth/intensity renders
min_points: 5          # fewer LiDAR points on an object -> DontCare
min_height_px: 15.0    # lower 2D box -> DontCare (KITTI labels cars to ~70 m, ~15 px)
progress: true
beam_order: top_first  # each cloud beam by beam from the top beam down, as KITTI's files | bottom_first (before 2026-12-22)

# fields of bench.synth.sensors.SensorPreset to change, e.g. {azimuth_step_deg: 0.17}
sensor_overrides: {}

# bench.synth.sampling.SceneConfig: Poisson means of what a street holds
scene:
  cars: 3.8
  far_vehicles: 1.6
  vans: 0.4
  trucks: 0.12
  pedestrian_groups: 0.37
  pedestrian_group_size: 0.8
  cyclists: 0.27
  poles: 5.0
  trees: 4.0
  hedges: 1.5
  building_prob: 0.75
  parked_fraction: 0.55
  perpendicular_parking: 0.15
  max_distance: 100.0
  road_slope_sd: 0.01
  road_heading_sd: 0.05

hydra:
  run:
    dir: outputs/synth/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
