"""The leader-follower world: objects built once in the world frame, moved rigidly per frame,
and seen from the follower's LiDAR through the simulator's ray caster.

Frames: the world frame is flat ground at ``z = -mount_height`` (so z values are already LiDAR
heights above/below the sensor), x/y as :mod:`bench.pose.paths`. An object is a
:class:`bench.synth.scene.SceneObject` built at the world origin (heading +x) by the simulator's
builders (:func:`bench.synth.scene.car`, ``pole``, ``wall``, ``tree``, ``hedge``); per frame it is
placed at its world pose and then expressed in the follower's LiDAR frame by
:func:`transform_object`, so its shape never changes between frames. Nothing here edits the
simulator; this is the thin adapter the pose study needs on top of it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.pose.paths import Path2D
from bench.synth import scene as S

LEADER_SIZE = (3.5, 1.6, 1.5)
"""Default (l, w, h) of the leader, metres: fixed and known (car-sized, so the standard Car
anchors of the 3-class detectors fit it)."""

VAN_SIZE = (5.0, 1.9, 2.2)


def transform_object(obj: S.SceneObject, pose: np.ndarray) -> S.SceneObject:
    """``obj`` moved by the planar rigid motion ``pose = (tx, ty, theta)`` (rotate about +z by
    theta, then translate); box and parts alike."""
    c, s = np.cos(pose[2]), np.sin(pose[2])

    def move(b: np.ndarray) -> np.ndarray:
        out = b.copy()
        out[..., 0] = c * b[..., 0] - s * b[..., 1] + pose[0]
        out[..., 1] = s * b[..., 0] + c * b[..., 1] + pose[1]
        out[..., 6] = np.arctan2(np.sin(b[..., 6] + pose[2]), np.cos(b[..., 6] + pose[2]))
        return out

    return S.SceneObject(obj.cls, move(obj.box), move(obj.parts), obj.reflectivity, obj.porosity)


def inverse_pose(pose: np.ndarray) -> np.ndarray:
    """The motion that undoes ``pose``: world -> the frame whose world pose is ``pose``."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.array([-(c * pose[0] + s * pose[1]), s * pose[0] - c * pose[1], -pose[2]])


def at_origin_box(size: tuple[float, float, float] | np.ndarray, mount_height: float) -> np.ndarray:
    """A label box standing on the ground at the world origin, heading +x."""
    l, w, h = (float(v) for v in size)
    return np.array([0.0, 0.0, -mount_height + h / 2, l, w, h, 0.0])


@dataclass
class Actor:
    """An object and its world pose per frame: ``poses`` (T, 3), NaN rows where it is absent.
    ``role``: 'leader', 'occluder', 'oncoming', 'static'."""

    obj: S.SceneObject
    poses: np.ndarray
    role: str


def path_point(path: Path2D, s: float, u: float, rel_yaw: float = 0.0) -> np.ndarray:
    """World pose at arc length ``s``, ``u`` metres left of the path, heading path + rel_yaw."""
    x, y, psi = path.pose(np.clip(s, 0.0, path.length))
    return np.array([x - u * np.sin(psi), y + u * np.cos(psi), psi + rel_yaw])


def static_clutter(path: Path2D, rng: np.random.Generator, s_range: tuple[float, float],
                   mount_height: float, density: float = 1.0) -> list[S.SceneObject]:
    """Roadside clutter along ``path`` (world frame): parked cars (labelled Car, valid targets),
    parked vans (neighbour class), poles, trees, hedges and wall/building segments beyond.
    ``density`` scales every count."""
    out: list[S.SceneObject] = []
    s0, s1 = s_range

    def along(mean_gap: float):
        s = s0 + float(rng.uniform(0, mean_gap))
        while s < s1:
            yield s
            s += float(rng.exponential(mean_gap / density)) + 2.0

    for s in along(18.0):                                   # parked cars, both sides
        side = 1.0 if rng.random() < 0.5 else -1.0
        cls = "Van" if rng.random() < 0.15 else "Car"
        size = VAN_SIZE if cls == "Van" else (rng.normal(3.9, 0.3), rng.normal(1.63, 0.08), rng.normal(1.53, 0.08))
        yaw = float(rng.choice([0.0, np.pi])) + float(rng.normal(0, 0.05))
        pose = path_point(path, s, side * float(rng.uniform(5.0, 5.6)), yaw)   # clear of the oncoming lane
        out.append(transform_object(S.car(at_origin_box(size, mount_height), rng, cls=cls), pose))
    for s in along(14.0):                                   # poles
        side = 1.0 if rng.random() < 0.5 else -1.0
        p = path_point(path, s, side * float(rng.uniform(6.8, 7.4)))
        out.append(S.pole(p[0], p[1], -mount_height, float(rng.uniform(3.0, 8.0)), float(rng.uniform(0.12, 0.3)), rng))
    for s in along(16.0):                                   # trees and hedges
        side = 1.0 if rng.random() < 0.5 else -1.0
        p = path_point(path, s, side * float(rng.uniform(7.5, 9.5)))
        if rng.random() < 0.6:
            out.append(S.tree(p[0], p[1], -mount_height, rng))
        else:
            box = at_origin_box((float(rng.uniform(2, 6)), float(rng.uniform(0.8, 1.5)), float(rng.uniform(0.8, 1.6))),
                                mount_height)
            out.append(transform_object(S.hedge(box, rng), p))
    for side in (1.0, -1.0):                                # walls / building fronts
        s = s0
        while s < s1:
            seg = float(rng.uniform(6.0, 14.0))
            if rng.random() < 0.6 * min(1.0, density):
                cls = "Building" if rng.random() < 0.5 else "Wall"
                h = float(rng.uniform(5, 12)) if cls == "Building" else float(rng.uniform(1.5, 3.0))
                p = path_point(path, s + seg / 2, side * float(rng.uniform(11.0, 13.0)))
                box = at_origin_box((seg, float(rng.uniform(0.3, 1.0)), h), mount_height)
                out.append(transform_object(S.wall(box, rng, cls), p))
            s += seg + float(rng.exponential(4.0))
    return out


def frame_scene(actors: list[Actor], static: list[S.SceneObject], follower: np.ndarray, frame: int,
                mount_height: float, max_range: float = 90.0) -> tuple[S.Scene, dict[str, int]]:
    """The scene seen from the follower's true world pose ``follower`` (3,) at ``frame``, in its
    LiDAR frame. Returns the scene and the scene index of each present actor role (first of
    each role; -1 when absent)."""
    to_local = inverse_pose(follower)
    objects: list[S.SceneObject] = []
    index: dict[str, int] = {}
    for a in actors:
        pose = a.poses[frame]
        if not np.isfinite(pose).all():
            index.setdefault(a.role, -1)
            continue
        o = transform_object(transform_object(a.obj, pose), to_local)
        if a.role not in index or index[a.role] < 0:
            index[a.role] = len(objects)
        objects.append(o)
    for o in static:
        lo = transform_object(o, to_local)
        if np.hypot(lo.box[0], lo.box[1]) <= max_range + lo.box[3]:
            objects.append(lo)
    return S.Scene(objects, S.GroundPlane(height=mount_height)), index
