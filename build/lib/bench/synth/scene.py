"""What a synthetic frame contains: objects built from box primitives standing on a ground plane.

Every object has a class name, its LiDAR *label box* ``(x, y, z, l, w, h, yaw)`` (geometric
centre, :mod:`bench.geometry.boxes` convention) and *parts*: oriented boxes, in the LiDAR frame,
that lie inside the label box and are what rays actually hit. A car is wheels + a body + a
narrower, shorter cabin (glass: partly see-through); a pedestrian is legs, torso and head; a
cyclist is two wheels, a frame and a rider. Distractors (vans, trucks, poles, walls/building
fronts, vegetation) are built the same way; only :data:`LABEL_CLASSES` ever get label lines,
and of those only :data:`bench.data.types.CLASS_NAMES` are detection targets.

Each part carries a reflectivity (albedo in [0, 1], read by the intensity model) and a
porosity (probability that a ray passes through it: glass, foliage).

Builders (``car``, ``pedestrian``, ...) take the label box and an ``rng`` for per-instance
variation and return a :class:`SceneObject`; a later scene generator (e.g. leader-follower UGV
sequences) can call them directly to place a leader of fixed size, crossing occluders, etc.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

LABEL_CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")
"""Classes that get KITTI label lines (targets and the named distractors Van/Truck, as KITTI)."""

GROUND = -1
"""Hit index of a return from the ground."""


@dataclass
class SceneObject:
    """One object of a scene.

    cls:          class name ('Car', 'Van', 'Pole', 'Wall', 'Vegetation', ...).
    box:          (7,) LiDAR label box, float64.
    parts:        (P, 7) LiDAR-frame part boxes inside ``box``.
    reflectivity: (P,) albedo of each part in [0, 1].
    porosity:     (P,) chance that a ray passes through each part.
    """

    cls: str
    box: np.ndarray
    parts: np.ndarray
    reflectivity: np.ndarray
    porosity: np.ndarray

    @property
    def labelled(self) -> bool:
        return self.cls in LABEL_CLASSES


@dataclass
class GroundPlane:
    """The road surface ``z = -height + slope_x * x + slope_y * y`` (LiDAR frame)."""

    height: float = 1.73
    slope_x: float = 0.0
    slope_y: float = 0.0
    reflectivity: float = 0.2

    def z_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray | float:
        return -self.height + self.slope_x * x + self.slope_y * y


@dataclass
class Scene:
    """Objects on a ground plane; object index i is what a ray caster reports for its parts."""

    objects: list[SceneObject] = field(default_factory=list)
    ground: GroundPlane = field(default_factory=GroundPlane)

    def primitives(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """All parts flattened: boxes (K, 7), owner object index (K,), reflectivity (K,), porosity (K,)."""
        if not self.objects:
            z = np.zeros(0)
            return np.zeros((0, 7)), np.zeros(0, dtype=np.int64), z, z
        boxes = np.concatenate([o.parts for o in self.objects])
        owner = np.concatenate([np.full(len(o.parts), i, dtype=np.int64) for i, o in enumerate(self.objects)])
        refl = np.concatenate([o.reflectivity for o in self.objects])
        por = np.concatenate([o.porosity for o in self.objects])
        return boxes, owner, refl, por

    def boxes(self) -> np.ndarray:
        """(O, 7) label boxes of all objects."""
        return np.stack([o.box for o in self.objects]) if self.objects else np.zeros((0, 7))


def place_parts(box: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Parts given in the object's frame -> LiDAR frame.

    Args:
        box: (7,) label box.
        local: (P, 7) parts as (x, y, z_bottom, l, w, h, yaw) with x, y relative to the box
            centre along its heading/left axes and z_bottom measured up from the box's bottom.
    Returns:
        (P, 7) LiDAR-frame part boxes (geometric centres).
    """
    c, s = np.cos(box[6]), np.sin(box[6])
    out = np.empty_like(local, dtype=np.float64)
    out[:, 0] = box[0] + local[:, 0] * c - local[:, 1] * s
    out[:, 1] = box[1] + local[:, 0] * s + local[:, 1] * c
    out[:, 2] = box[2] - box[5] / 2 + local[:, 2] + local[:, 5] / 2
    out[:, 3:6] = local[:, 3:6]
    out[:, 6] = box[6] + local[:, 6]
    return out


def _obj(cls: str, box: np.ndarray, local: list[list[float]], refl: list[float], por: list[float]) -> SceneObject:
    local_arr = np.asarray(local, dtype=np.float64)
    if local_arr.shape[1] == 6:
        local_arr = np.concatenate([local_arr, np.zeros((len(local_arr), 1))], axis=1)
    return SceneObject(cls, np.asarray(box, dtype=np.float64), place_parts(np.asarray(box, np.float64), local_arr),
                       np.asarray(refl, dtype=np.float64), np.asarray(por, dtype=np.float64))


def car(box: np.ndarray, rng: np.random.Generator, cls: str = "Car") -> SceneObject:
    """A car (or van with ``cls='Van'``): 4 wheels, body, cabin. Fits inside ``box``."""
    l, w, h = box[3], box[4], box[5]
    paint = float(rng.uniform(0.08, 0.45))
    wheel_d = min(0.66, 0.42 * h)
    clear = 0.35 * wheel_d                      # body starts above the wheel centres' lower half
    if cls == "Van":
        body_top, cab_len, cab_x, cab_w = 0.55 * h, 0.72 * l, -0.12 * l, 0.98 * w
    else:
        body_top, cab_len, cab_x = float(rng.uniform(0.55, 0.65)) * h, float(rng.uniform(0.42, 0.55)) * l, -0.06 * l
        cab_w = 0.86 * w
    ax = 0.5 * l - 0.85 * wheel_d
    parts = [
        [ax, 0.5 * w - 0.12, 0, wheel_d, 0.22, wheel_d], [ax, -0.5 * w + 0.12, 0, wheel_d, 0.22, wheel_d],
        [-ax, 0.5 * w - 0.12, 0, wheel_d, 0.22, wheel_d], [-ax, -0.5 * w + 0.12, 0, wheel_d, 0.22, wheel_d],
        [0, 0, clear, l, w * 0.98, body_top - clear],
        [cab_x, 0, body_top, cab_len, cab_w, h - body_top],
    ]
    return _obj(cls, box, parts, [0.05] * 4 + [paint, paint * 0.5], [0.0] * 5 + [0.25])


def truck(box: np.ndarray, rng: np.random.Generator) -> SceneObject:
    """A truck: cab at the front, cargo box behind, wheels."""
    l, w, h = box[3], box[4], box[5]
    cab_l = min(2.3, 0.3 * l)
    wheel_d = 1.0
    parts = [
        [0.5 * l - 0.5 * cab_l, 0, 0.3, cab_l, w, 0.85 * h - 0.3],
        [-0.5 * cab_l, 0, 0.9, l - cab_l - 0.1, w, h - 0.9],
        [0.5 * l - 0.6 * cab_l, 0, 0, wheel_d, w * 0.9, wheel_d],
        [-0.3 * l, 0, 0, 2.2, w * 0.9, wheel_d],
    ]
    r = float(rng.uniform(0.15, 0.6))
    return _obj("Truck", box, parts, [r, r * 1.2, 0.05, 0.05], [0.0] * 4)


def pedestrian(box: np.ndarray, rng: np.random.Generator) -> SceneObject:
    """A pedestrian: two legs (in stride), torso, head."""
    l, w, h = box[3], box[4], box[5]
    stride = float(rng.uniform(0.0, 0.5)) * (l - 0.18) / 2
    leg_h, torso_h = 0.47 * h, 0.36 * h
    head = min(0.24, 0.13 * h)
    cloth = float(rng.uniform(0.1, 0.6))
    parts = [
        [stride, 0.1 * w, 0, 0.18, 0.16, leg_h], [-stride, -0.1 * w, 0, 0.18, 0.16, leg_h],
        [0, 0, leg_h, min(0.3, l), min(0.9 * w, 0.5), torso_h],
        [0, 0, h - head, 0.2, 0.18, head],
    ]
    return _obj("Pedestrian", box, parts, [cloth * 0.7, cloth * 0.7, cloth, 0.15], [0.0] * 4)


def cyclist(box: np.ndarray, rng: np.random.Generator) -> SceneObject:
    """A cyclist: two wheels, frame, rider's legs, torso and head."""
    l, w, h = box[3], box[4], box[5]
    wheel = min(0.68, 0.4 * l)
    cloth = float(rng.uniform(0.1, 0.6))
    parts = [
        [0.5 * l - wheel / 2, 0, 0, wheel, 0.06, wheel], [-0.5 * l + wheel / 2, 0, 0, wheel, 0.06, wheel],
        [0, 0, 0.4 * wheel, l - wheel, 0.08, 0.5 * wheel],
        [-0.05 * l, 0, 0.3 * h, 0.3, min(0.3, w), 0.25 * h],
        [0.0, 0, 0.55 * h, 0.4, min(0.42, w), 0.3 * h],
        [0.1 * l, 0, h - 0.13 * h, 0.2, 0.18, 0.13 * h],
    ]
    return _obj("Cyclist", box, parts, [0.05, 0.05, 0.4, cloth * 0.8, cloth, 0.15], [0.3, 0.3] + [0.0] * 4)


def pole(x: float, y: float, z_ground: float, height: float, width: float, rng: np.random.Generator) -> SceneObject:
    """A pole (lamp post, sign post, tree-less trunk): one thin upright box."""
    box = np.array([x, y, z_ground + height / 2, width, width, height, rng.uniform(0, np.pi)])
    return _obj("Pole", box, [[0, 0, 0, width, width, height]], [float(rng.uniform(0.2, 0.7))], [0.0])


def wall(box: np.ndarray, rng: np.random.Generator, cls: str = "Wall") -> SceneObject:
    """A wall or building front: one box (a building may get a recessed upper storey)."""
    l, w, h = box[3], box[4], box[5]
    r = float(rng.uniform(0.15, 0.55))
    parts = [[0, 0, 0, l, w, h]]
    if cls == "Building" and h > 6:
        parts = [[0, 0, 0, l, w, 0.7 * h], [0, -0.1 * w, 0.7 * h, 0.9 * l, 0.8 * w, 0.3 * h]]
    return _obj(cls, box, parts, [r] * len(parts), [0.0] * len(parts))


def tree(x: float, y: float, z_ground: float, rng: np.random.Generator) -> SceneObject:
    """A tree: trunk plus a crown of three jittered, porous boxes."""
    trunk_h = float(rng.uniform(1.8, 3.5))
    crown = float(rng.uniform(2.0, 5.0))
    top = trunk_h + crown
    box = np.array([x, y, z_ground + top / 2, crown, crown, top, rng.uniform(0, np.pi)])
    local = [[0, 0, 0, 0.3, 0.3, trunk_h + 0.3, 0]]
    for _ in range(3):
        sx, sy = rng.uniform(0.5, 1.0, size=2) * crown
        dx, dy = rng.uniform(-0.5, 0.5, size=2) * (crown - np.array([sx, sy]))
        sz = float(rng.uniform(0.5, 1.0)) * crown
        local.append([dx, dy, trunk_h + float(rng.uniform(0, crown - sz)), sx, sy, sz, float(rng.uniform(0, 0.5))])
    leaf = float(rng.uniform(0.3, 0.7))
    return _obj("Vegetation", box, local, [0.25] + [leaf] * 3, [0.0] + [float(rng.uniform(0.3, 0.6))] * 3)


def hedge(box: np.ndarray, rng: np.random.Generator) -> SceneObject:
    """A hedge or bush row: one porous box."""
    return _obj("Vegetation", box, [[0, 0, 0, box[3], box[4], box[5]]], [float(rng.uniform(0.3, 0.7))],
                [float(rng.uniform(0.2, 0.5))])
