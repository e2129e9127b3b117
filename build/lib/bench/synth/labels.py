"""KITTI ``label_2`` rows for a simulated frame, computed the way KITTI's annotations are.

``label_objects(scene, scan, calib, ...) -> KittiObjects`` considers the objects of
:data:`bench.synth.scene.LABEL_CLASSES` (poles, walls, buildings and vegetation never get a
row) and, for each:

* camera field of view: the 3D box's 8 corners must lie in front of the camera (depth > 0.5 m)
  and its projected 2D box must overlap the 1242 x 375 image, else the object is omitted, as
  KITTI only annotates what the camera sees;
* ``bbox``: hull of the projected corners, clipped to the image;
* ``truncated``: the fraction of the unclipped 2D box's area outside the image;
* ``occluded``: from the fraction f of the LiDAR rays toward the object whose first surface is
  something nearer (:class:`bench.synth.raycast.Scan`): 0 if f < 0.1, 1 if f < 0.5, else 2;
* an object every ray of which is blocked is omitted (an annotator would not see it); one with
  fewer than ``min_points`` (5) points or a 2D box under ``min_height_px`` (15 px) tall becomes a
  ``DontCare`` row (bbox only, other fields KITTI's -1 / -10 / -1000 placeholders), as KITTI's
  annotators marked far and tiny objects;
* ``alpha``, ``location``, ``dimensions``, ``rotation_y`` by :mod:`bench.geometry.calib`.

Rows are ordered by distance with the DontCare rows last, as in KITTI's files.
"""
from __future__ import annotations

import numpy as np
import torch

from bench.data.kitti import empty_objects
from bench.data.types import KittiObjects
from bench.geometry.boxes import box_corners
from bench.geometry.calib import Calib, boxes_lidar_to_camera, boxes_to_image, observation_angle
from bench.synth.camera import IMAGE_SIZE
from bench.synth.raycast import Scan
from bench.synth.scene import LABEL_CLASSES, Scene

OCCLUSION_THRESHOLDS = (0.1, 0.5)
"""Blocked-ray fractions that separate occlusion levels 0 | 1 | 2."""

MIN_POINTS = 5
"""Fewer LiDAR points than this on an object -> DontCare."""

MIN_HEIGHT_PX = 15.0
"""A clipped 2D box lower than this -> DontCare. KITTI labels cars well below the metric's
25 px cut (the devkit ignores those at evaluation, as it ignores DontCare regions), out to
~70 m, where a 1.5 m car is ~15 px tall; a 25 px cut would end the labels at ~43 m."""


def label_objects_indexed(scene: Scene, scan: Scan, calib: Calib, image_size: tuple[int, int] = IMAGE_SIZE,
                          min_points: int = MIN_POINTS, min_height_px: float = MIN_HEIGHT_PX) -> tuple[KittiObjects, np.ndarray]:
    """Like :func:`label_objects`, also returning (K,) int64: the scene object of each row."""
    idx = np.array([i for i, o in enumerate(scene.objects) if o.cls in LABEL_CLASSES], dtype=np.int64)
    if len(idx) == 0:
        return empty_objects(), idx
    boxes = torch.from_numpy(scene.boxes()[idx])
    _, depth = calib.lidar_to_image(box_corners(boxes).reshape(-1, 3))
    in_front = (depth.reshape(-1, 8) > 0.5).all(dim=1).numpy()
    raw = boxes_to_image(boxes, calib, image_size=None).numpy()
    w, h = image_size
    clip = raw.copy()
    clip[:, [0, 2]] = clip[:, [0, 2]].clip(0, w - 1)
    clip[:, [1, 3]] = clip[:, [1, 3]].clip(0, h - 1)
    area_raw = (raw[:, 2] - raw[:, 0]) * (raw[:, 3] - raw[:, 1])
    area_clip = np.maximum(clip[:, 2] - clip[:, 0], 0) * np.maximum(clip[:, 3] - clip[:, 1], 0)
    in_image = in_front & (clip[:, 2] > clip[:, 0]) & (clip[:, 3] > clip[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        truncation = np.clip(1.0 - area_clip / area_raw, 0.0, 1.0)
    n_points = np.bincount(scan.hit[scan.hit >= 0], minlength=len(scene.objects))[idx]
    toward, blocked = scan.rays_toward[idx], scan.rays_blocked[idx]
    hidden = (toward > 0) & (blocked >= toward)
    frac = np.where(toward > 0, blocked / np.maximum(toward, 1), 0.0)
    occluded = np.digitize(frac, OCCLUSION_THRESHOLDS).astype(np.int64)
    height_px = clip[:, 3] - clip[:, 1]
    keep = in_image & ~hidden
    dontcare = (n_points < min_points) | (height_px < min_height_px)
    dist = np.hypot(boxes[:, 0].numpy(), boxes[:, 1].numpy())
    order = np.lexsort((dist, dontcare))                              # labelled by distance, DontCare last
    order = order[keep[order]]

    loc, dims, ry = boxes_lidar_to_camera(boxes, calib)
    alpha = observation_angle(loc, ry)
    dc = dontcare[order]
    names = np.array([scene.objects[i].cls for i in idx[order]], dtype="<U16")
    names[dc] = "DontCare"

    def fill(v: np.ndarray, value: float) -> np.ndarray:
        v = v.astype(np.float64).copy()
        v[dc] = value
        return v

    objs = KittiObjects(
        name=names,
        truncated=fill(truncation[order], -1.0),
        occluded=np.where(dc, -1, occluded[order]).astype(np.int64),
        alpha=fill(alpha.numpy()[order], -10.0),
        bbox=clip[order].astype(np.float64),
        dimensions=fill(dims.numpy()[order], -1.0),
        location=fill(loc.numpy()[order], -1000.0),
        rotation_y=fill(ry.numpy()[order], -10.0),
    )
    return objs, idx[order]


def label_objects(scene: Scene, scan: Scan, calib: Calib, image_size: tuple[int, int] = IMAGE_SIZE,
                  min_points: int = MIN_POINTS, min_height_px: float = MIN_HEIGHT_PX) -> KittiObjects:
    """The KITTI label rows of one simulated frame (see the module docstring).

    Args:
        scene: the frame's scene; objects are indexed as in ``scan.hit``.
        scan: its :func:`bench.synth.raycast.cast` result.
        calib: the frame's calibration (e.g. :func:`bench.synth.camera.kitti_calib`).
        image_size: (width, height) of the camera.
        min_points: fewer LiDAR points than this on an object -> DontCare.
        min_height_px: a clipped 2D box lower than this -> DontCare.
    """
    return label_objects_indexed(scene, scan, calib, image_size, min_points, min_height_px)[0]
