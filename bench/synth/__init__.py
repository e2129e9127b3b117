"""A LiDAR simulator that writes KITTI-format datasets.

Command line (Hydra app, primary config ``configs/synth.yaml``)::

    python -m bench.synth out_dir=data/synth_hdl64 num_frames=1000 sensor=hdl64 seed=0
    python -m bench.synth out_dir=data/synth_ugv32 num_frames=200 sensor=ugv32 workers=2 write_images=true

Python API, in the order a frame is made (each piece is usable on its own, e.g. to build
leader-follower sequences from hand-placed objects):

* :mod:`bench.synth.sensors` - :class:`SensorPreset` (frozen dataclass), presets ``HDL64`` and
  ``UGV32`` (``get_sensor(name, **overrides)``), :func:`ray_grid` (the sweep's ray directions).
* :mod:`bench.synth.scene` - :class:`Scene` (objects + :class:`GroundPlane`),
  :class:`SceneObject` (class, LiDAR label box, box parts with reflectivity and porosity) and
  builders ``car``, ``truck``, ``pedestrian``, ``cyclist``, ``pole``, ``wall``, ``tree``, ``hedge``.
* :mod:`bench.synth.sampling` - ``sample_scene(rng, SceneConfig(), mount_height)``: a random
  street whose class, size, distance and heading statistics follow KITTI's.
* :mod:`bench.synth.raycast` - ``cast(scene, sensor, rng) -> Scan``: points (N, 4) float32
  (x, y, z, reflectance), ``hit`` (N,) object index per point (-1 = ground), and per object the
  rays toward it and how many of them something nearer blocks (true occlusion).
* :mod:`bench.synth.labels` - ``label_objects(scene, scan, calib) -> KittiObjects``: 2D box,
  truncation, occlusion level, DontCare rows, computed as KITTI's annotations are.
* :mod:`bench.synth.camera` - ``kitti_calib()`` (the fixed KITTI-like calibration),
  ``IMAGE_SIZE`` (1242, 375), ``render_image`` (optional image_2).
* :mod:`bench.synth.generate` - ``simulate_frame(index, sensor, seed)`` and
  ``generate(out_dir, num_frames, sensor="hdl64", seed=0, workers=None, ...)`` which writes the
  KITTI root in parallel, deterministically for a seed.
* :mod:`bench.synth.density_plot` - points per car against distance for both presets.

Example::

    import numpy as np
    from bench.synth import HDL64, cast, car, Scene, GroundPlane, label_objects, kitti_calib
    rng = np.random.default_rng(0)
    leader = car(np.array([10.0, 0.0, -1.73 + 0.75, 4.0, 1.7, 1.5, 0.0]), rng)
    scene = Scene([leader], GroundPlane(height=HDL64.mount_height))
    scan = cast(scene, HDL64, rng)
    labels = label_objects(scene, scan, kitti_calib())
"""
from bench.synth.camera import IMAGE_SIZE, kitti_calib, render_image
from bench.synth.generate import Frame, generate, simulate_frame
from bench.synth.labels import label_objects
from bench.synth.raycast import Scan, cast
from bench.synth.sampling import SceneConfig, sample_scene
from bench.synth.scene import (
                               GROUND,
                               LABEL_CLASSES,
                               GroundPlane,
                               Scene,
                               SceneObject,
                               car,
                               cyclist,
                               hedge,
                               pedestrian,
                               pole,
                               tree,
                               truck,
                               wall,
)
from bench.synth.sensors import HDL64, SENSORS, UGV32, SensorPreset, get_sensor, ray_grid

__all__ = [
    "IMAGE_SIZE", "kitti_calib", "render_image", "Frame", "generate", "simulate_frame", "label_objects", "Scan",
    "cast", "SceneConfig", "sample_scene", "GROUND", "LABEL_CLASSES", "GroundPlane", "Scene", "SceneObject", "car",
    "cyclist", "hedge", "pedestrian", "pole", "tree", "truck", "wall", "HDL64", "SENSORS", "UGV32", "SensorPreset",
    "get_sensor", "ray_grid",
]
