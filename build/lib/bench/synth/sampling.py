"""Random street scenes whose object statistics follow KITTI's.

``sample_scene(rng, config, mount_height) -> Scene`` lays out a straight road (random width,
slight heading and slope) with the ego car in its right lane, then places, without overlaps:

* cars in lanes (heading along the road or against it, right-hand traffic) and parked at the
  kerbs (parallel, or now and then perpendicular in a parking row);
* pedestrians in small groups on the pavements (some crossing), cyclists in the road;
* far traffic beyond 60 m, which mostly ends up as DontCare rows (KITTI has ~1.5 a frame);
* distractors: vans and trucks (labelled by their own names, as KITTI does), poles, trees and
  hedges, garden walls and building fronts lining the street.

Defaults are tuned so that the *labelled* counts per frame come out near KITTI train's
(~3.8 Car, ~0.6 Pedestrian, ~0.2 Cyclist lines a frame; 28.7k/4.5k/1.6k over 7,481 frames):
more objects are placed than labelled because some fall outside the camera, are hidden, or
are too small and become DontCare. Sizes are Gaussian around KITTI's class means (sd from the
KITTI train labels); distances follow a shifted gamma (mode ~15 m, tail to 80 m).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from bench.synth import scene as S

# KITTI train label statistics: mean and sd of (l, w, h) per class, metres.
SIZE_STATS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "Car": ((3.88, 1.63, 1.53), (0.43, 0.10, 0.14)),
    "Van": ((5.08, 1.90, 2.21), (0.45, 0.12, 0.26)),
    "Truck": ((10.1, 2.59, 3.25), (2.6, 0.2, 0.4)),
    "Pedestrian": ((0.84, 0.66, 1.76), (0.23, 0.14, 0.11)),
    "Cyclist": ((1.76, 0.60, 1.74), (0.18, 0.12, 0.09)),
}


@dataclass(frozen=True)
class SceneConfig:
    """Knobs of the street-scene sampler (means of Poisson counts, metres)."""

    cars: float = 3.8
    far_vehicles: float = 1.6                # cars beyond 60 m: KITTI's far DontCare regions
    vans: float = 0.4
    trucks: float = 0.12
    pedestrian_groups: float = 0.37
    pedestrian_group_size: float = 0.8      # extra members per group (Poisson)
    cyclists: float = 0.27
    poles: float = 5.0
    trees: float = 4.0
    hedges: float = 1.5
    building_prob: float = 0.75              # chance that a side of the street is lined
    parked_fraction: float = 0.55
    perpendicular_parking: float = 0.15
    max_distance: float = 100.0
    road_slope_sd: float = 0.01              # rad-ish: slope of the ground plane per axis
    road_heading_sd: float = 0.05            # rad


class _Street:
    """Road geometry and the occupied areas (AABBs in road coordinates s along, u left)."""

    def __init__(self, rng: np.random.Generator, cfg: SceneConfig, ground: S.GroundPlane) -> None:
        self.rng, self.cfg, self.ground = rng, cfg, ground
        self.psi = float(rng.normal(0.0, cfg.road_heading_sd))
        lanes = int(rng.choice([2, 2, 3, 4]))
        self.lane_w = float(rng.uniform(3.0, 3.7))
        ego_lane = int(rng.integers(0, max(1, lanes // 2)))          # ego in a right-hand lane
        self.right = (ego_lane + 0.5) * self.lane_w + float(rng.uniform(-0.4, 0.4))
        self.left = lanes * self.lane_w - self.right
        self.lanes = lanes
        self.sidewalk = float(rng.uniform(1.5, 4.0))
        self.boxes: list[tuple[float, float, float, float]] = [(-5.0, 2.5, -1.3, 1.3)]  # ego car

    def lane_centres(self) -> np.ndarray:
        return -self.right + (np.arange(self.lanes) + 0.5) * self.lane_w

    def to_lidar(self, s: float, u: float) -> tuple[float, float]:
        c, si = np.cos(self.psi), np.sin(self.psi)
        return s * c - u * si, s * si + u * c

    def try_place(self, s: float, u: float, l: float, w: float, rel_yaw: float) -> bool:
        """Reserve the footprint if it is free; ``rel_yaw`` is relative to the road."""
        c, si = abs(np.cos(rel_yaw)), abs(np.sin(rel_yaw))
        hs, hu = (l * c + w * si) / 2 + 0.15, (l * si + w * c) / 2 + 0.15
        for s0, s1, u0, u1 in self.boxes:
            if s - hs < s1 and s + hs > s0 and u - hu < u1 and u + hu > u0:
                return False
        self.boxes.append((s - hs, s + hs, u - hu, u + hu))
        return True

    def reserve(self, box: np.ndarray) -> None:
        """Mark a LiDAR box's footprint (7,) as taken, whatever is there already."""
        c, si = np.cos(self.psi), np.sin(self.psi)
        s, u = box[0] * c + box[1] * si, -box[0] * si + box[1] * c
        rel = box[6] - self.psi
        ac, asn = abs(np.cos(rel)), abs(np.sin(rel))
        hs, hu = (box[3] * ac + box[4] * asn) / 2 + 0.15, (box[3] * asn + box[4] * ac) / 2 + 0.15
        self.boxes.append((s - hs, s + hs, u - hu, u + hu))

    def box(self, s: float, u: float, size: np.ndarray, rel_yaw: float, sink: float = 0.0) -> np.ndarray:
        """LiDAR box standing on the ground at road position (s, u); ``sink`` buries its bottom."""
        x, y = self.to_lidar(s, u)
        z = float(self.ground.z_at(x, y)) - sink + size[2] / 2
        yaw = float(np.arctan2(np.sin(self.psi + rel_yaw), np.cos(self.psi + rel_yaw)))
        return np.array([x, y, z, size[0], size[1], size[2], yaw])


def _size(rng: np.random.Generator, cls: str) -> np.ndarray:
    mean, sd = SIZE_STATS[cls]
    v = rng.normal(mean, sd)
    return np.clip(v, np.array(mean) * 0.7, np.array(mean) * 1.3)


def _distance(rng: np.random.Generator, cfg: SceneConfig, scale: float = 11.0) -> float:
    return float(min(2.0 + rng.gamma(2.0, scale), cfg.max_distance))


def _place_vehicles(st: _Street, cls: str, n: int, out: list[S.SceneObject], far: bool = False) -> None:
    """``n`` vehicles; ``far`` ones stand 60 m .. max_distance away (mostly DontCare, as in KITTI)."""
    rng, cfg = st.rng, st.cfg
    for _ in range(n):
        size = _size(rng, cls)
        for _try in range(8):
            if far:
                s = float(rng.uniform(60.0, max(cfg.max_distance, 61.0)))
            else:
                s = _distance(rng, cfg, 12.0) - float(rng.uniform(0, 6))
            if rng.random() < cfg.parked_fraction:
                side = 1.0 if rng.random() < 0.5 else -1.0
                if rng.random() < cfg.perpendicular_parking and cls == "Car":
                    rel = side * np.pi / 2 + float(rng.normal(0, 0.05)) + (np.pi if rng.random() < 0.5 else 0.0)
                    edge = st.left if side > 0 else st.right
                    u = side * (edge + st.sidewalk + size[0] / 2 + 0.3)
                else:
                    rel = (0.0 if rng.random() < 0.6 else np.pi) + float(rng.normal(0, 0.03))
                    edge = st.left if side > 0 else st.right
                    u = side * (edge - size[1] / 2 - float(rng.uniform(0.1, 0.4)))
            else:
                u = float(rng.choice(st.lane_centres())) + float(rng.normal(0, 0.25))
                centre_line = 0.5 * (st.left - st.right)          # right-hand traffic
                rel = (0.0 if u < centre_line else np.pi) + float(rng.normal(0, 0.04))
            if st.try_place(s, u, size[0], size[1], rel):
                box = st.box(s, u, size, rel)
                out.append(S.truck(box, rng) if cls == "Truck" else S.car(box, rng, cls))
                break


def _place_people(st: _Street, out: list[S.SceneObject]) -> None:
    rng, cfg = st.rng, st.cfg
    for _ in range(rng.poisson(cfg.pedestrian_groups)):
        s0 = _distance(rng, cfg, 9.0)
        crossing = rng.random() < 0.15
        side = 1.0 if rng.random() < 0.5 else -1.0
        edge = st.left if side > 0 else st.right
        u0 = float(rng.uniform(-st.right, st.left)) if crossing else side * (edge + float(rng.uniform(0.3, st.sidewalk)))
        heading = float(rng.uniform(-np.pi, np.pi))
        for _m in range(1 + rng.poisson(cfg.pedestrian_group_size)):
            size = _size(rng, "Pedestrian")
            for _try in range(6):
                s, u = s0 + float(rng.normal(0, 1.0)), u0 + float(rng.normal(0, 0.6))
                rel = heading + float(rng.normal(0, 0.4))
                if st.try_place(s, u, size[0], size[1], rel):
                    out.append(S.pedestrian(st.box(s, u, size, rel), rng))
                    break
    for _ in range(rng.poisson(cfg.cyclists)):
        size = _size(rng, "Cyclist")
        for _try in range(6):
            s = _distance(rng, cfg, 10.0)
            forward = rng.random() < 0.6
            u = (-st.right + 0.8 if forward else st.left - 0.8) + float(rng.normal(0, 0.3))
            rel = (0.0 if forward else np.pi) + float(rng.normal(0, 0.15))
            if st.try_place(s, u, size[0], size[1], rel):
                out.append(S.cyclist(st.box(s, u, size, rel), rng))
                break


def _place_street_furniture(st: _Street, out: list[S.SceneObject]) -> None:
    rng, cfg = st.rng, st.cfg
    for _ in range(rng.poisson(cfg.poles)):
        side = 1.0 if rng.random() < 0.5 else -1.0
        edge = st.left if side > 0 else st.right
        s, u = float(rng.uniform(-5, cfg.max_distance)), side * (edge + float(rng.uniform(0.2, 0.8)))
        wdt = float(rng.uniform(0.1, 0.35))
        if st.try_place(s, u, wdt, wdt, 0.0):
            x, y = st.to_lidar(s, u)
            out.append(S.pole(x, y, float(st.ground.z_at(x, y)) - 0.2, float(rng.uniform(2.5, 9.0)), wdt, rng))
    for _ in range(rng.poisson(cfg.trees)):
        side = 1.0 if rng.random() < 0.5 else -1.0
        edge = st.left if side > 0 else st.right
        s, u = float(rng.uniform(-5, cfg.max_distance)), side * (edge + st.sidewalk + float(rng.uniform(0.5, 6.0)))
        if st.try_place(s, u, 1.0, 1.0, 0.0):
            x, y = st.to_lidar(s, u)
            out.append(S.tree(x, y, float(st.ground.z_at(x, y)) - 0.2, rng))
    for _ in range(rng.poisson(cfg.hedges)):
        side = 1.0 if rng.random() < 0.5 else -1.0
        edge = st.left if side > 0 else st.right
        size = np.array([rng.uniform(3, 15), rng.uniform(0.6, 1.5), rng.uniform(0.6, 1.8)])
        s, u = float(rng.uniform(-5, cfg.max_distance)), side * (edge + st.sidewalk + size[1] / 2 + 0.2)
        if st.try_place(s, u, size[0], size[1], 0.0):
            out.append(S.hedge(st.box(s, u, size + [0, 0, 0.2], 0.0, sink=0.2), rng))
    for side in (1.0, -1.0):
        if rng.random() >= cfg.building_prob:
            continue
        edge = st.left if side > 0 else st.right
        s = float(rng.uniform(-25, -5))
        while s < cfg.max_distance + 20:
            seg = float(rng.uniform(8, 35))
            if rng.random() < 0.3:                                    # garden wall / fence
                size = np.array([seg, 0.3, rng.uniform(0.8, 2.2)])
                cls, back = "Wall", float(rng.uniform(0.3, 2.0))
            else:
                size = np.array([seg, rng.uniform(6, 15), rng.uniform(4, 16)])
                cls, back = "Building", float(rng.uniform(0.5, 8.0))
            u = side * (edge + st.sidewalk + back + size[1] / 2)
            if st.try_place(s + seg / 2, u, seg, size[1], 0.0):
                out.append(S.wall(st.box(s + seg / 2, u, size + [0, 0, 0.5], 0.0, sink=0.5), rng, cls))
            s += seg + float(rng.exponential(6.0))


def sample_scene(rng: np.random.Generator, config: SceneConfig = SceneConfig(), mount_height: float = 1.73,
                 keep_clear: Sequence[np.ndarray] = ()) -> S.Scene:
    """A random street scene (see the module docstring) for a LiDAR ``mount_height`` above the road.

    Args:
        keep_clear: LiDAR boxes (7,) whose footprints no sampled object may overlap, e.g. where
            a caller will put its own objects (a leader vehicle, a crossing occluder).
    """
    ground = S.GroundPlane(height=mount_height, slope_x=float(rng.normal(0, config.road_slope_sd)),
                           slope_y=float(rng.normal(0, config.road_slope_sd)),
                           reflectivity=float(rng.uniform(0.1, 0.3)))
    st = _Street(rng, config, ground)
    for box in keep_clear:
        st.reserve(np.asarray(box, dtype=np.float64))
    objects: list[S.SceneObject] = []
    # people and cyclists first: they are few and must not lose their places to parked cars
    _place_people(st, objects)
    _place_vehicles(st, "Truck", rng.poisson(config.trucks), objects)
    _place_vehicles(st, "Van", rng.poisson(config.vans), objects)
    _place_vehicles(st, "Car", rng.poisson(config.cars), objects)
    _place_vehicles(st, "Car", rng.poisson(config.far_vehicles), objects, far=True)
    _place_street_furniture(st, objects)
    return S.Scene(objects, ground)
