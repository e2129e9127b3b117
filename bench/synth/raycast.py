"""Vectorized ray casting of a :class:`~bench.synth.scene.Scene` by a spinning LiDAR.

``cast(scene, sensor, rng) -> Scan``: every ray of the sensor's sweep (see
:func:`bench.synth.sensors.ray_grid`) is intersected with the ground plane and with every
box part that could lie on it; the nearest hit wins, so nearer objects truly occlude farther
ones. Porous parts (glass, foliage) let a ray through with their porosity's probability; the
next-nearest hit then wins. The surviving returns get range noise, dropout and an intensity.

Speed: a ray/part pair is only tested when the ray's azimuth column and elevation row fall
inside the part's conservative angular footprint (azimuth hull of its BEV corners, elevation
bounds from its nearest and farthest horizontal distance), so the work is the sum of the
parts' footprints, not rays x parts. All steps are numpy array operations (no Python loop over
rays, pairs or parts).

Point order: the returns are listed beam by beam from the highest beam down, each beam's in
azimuth order (``beam_order="top_first"``), as KITTI's HDL-64E files list them (frame 000134 of
``kitti_samples``: elevation +2 deg first, falling to -14 deg at the end). The order matters at
test time: a voxelizer keeps the *first* points of a crowded voxel (spconv's ``PointToVoxel``,
OpenPCDet's test pipeline, which shuffles only in training), so with the lowest beam first a
crowded pillar kept the car's lower points (docs/data_fidelity.md). ``"bottom_first"`` is the
order of the data written before 2026-12-22.

Intensity model: ``albedo * (0.3 + 0.7 * |cos(incidence)|)`` plus Gaussian noise, clipped to
[0, 1] (KITTI's reflectance column). Dropout: a return is lost with probability
``dropout + far_dropout * (range / max_range)^2 * (1 - albedo)`` (weak far returns vanish first).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from bench.synth.scene import GROUND, GroundPlane, Scene
from bench.synth.sensors import SensorPreset, ray_grid


class Scan(NamedTuple):
    """One simulated sweep.

    points:       (N, 4) float32 LiDAR-frame x, y, z and reflectance in [0, 1].
    hit:          (N,) int64 index into ``scene.objects`` of what each point hit; ``GROUND`` (-1)
                  for the road.
    ray_id:       (N,) int64 ray of each point (row * n_columns + column of the sensor's grid).
    rays_toward:  (O,) int64 rays (within max range) whose line meets object o, whatever is in
                  front of it: what the object would get if it stood alone.
    rays_blocked: (O,) int64 of those, the rays whose first surface is something nearer
                  (another object, the ground, an opaque bit of foliage).
    """

    points: np.ndarray
    hit: np.ndarray
    ray_id: np.ndarray
    rays_toward: np.ndarray
    rays_blocked: np.ndarray

    @property
    def occluded_fraction(self) -> np.ndarray:
        """(O,) rays_blocked / rays_toward (NaN where no ray goes toward the object)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.rays_blocked / self.rays_toward


def _footprints(boxes: np.ndarray, sensor: SensorPreset, elevations: np.ndarray, azimuths: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Row and column ranges [r0, r1], [c0, c1] (inclusive, (K,) each) of rays that may meet each box."""
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
    sx = np.array([1, -1, -1, 1])[None, :]
    sy = np.array([1, 1, -1, -1])[None, :]
    cx = boxes[:, :1] + (sx * hl[:, None]) * c[:, None] - (sy * hw[:, None]) * s[:, None]
    cy = boxes[:, 1:2] + (sx * hl[:, None]) * s[:, None] + (sy * hw[:, None]) * c[:, None]
    ang = np.arctan2(cy, cx)                                          # (K, 4)
    a0, a1 = ang.min(1), ang.max(1)
    # origin in each box's frame -> horizontal distance to the rectangle (0 when inside)
    ox = -(boxes[:, 0] * c + boxes[:, 1] * s)
    oy = -(-boxes[:, 0] * s + boxes[:, 1] * c)
    rmin = np.hypot(np.maximum(np.abs(ox) - hl, 0), np.maximum(np.abs(oy) - hw, 0))
    rmax = np.sqrt(cx ** 2 + cy ** 2).max(1)
    inside = rmin <= 1e-6
    wraps = (a1 - a0) > np.pi                                        # straddles the rear axis
    half = np.radians(sensor.azimuth_fov_deg) / 2
    full = inside | wraps
    a0 = np.where(full, -np.pi, a0)
    a1 = np.where(full, np.pi, a1)
    zt = boxes[:, 2] + boxes[:, 5] / 2
    zb = boxes[:, 2] - boxes[:, 5] / 2
    rsafe = np.maximum(rmin, 1e-6)
    e1 = np.where(zt >= 0, np.arctan2(zt, rsafe), np.arctan2(zt, rmax))
    e0 = np.where(zb >= 0, np.arctan2(zb, rmax), np.arctan2(zb, rsafe))
    e0 = np.where(inside, -np.pi / 2, e0)
    e1 = np.where(inside, np.pi / 2, e1)
    step = np.radians(sensor.azimuth_step_deg)
    col0 = np.ceil((a0 + half) / step - 0.5).astype(np.int64)
    col1 = np.floor((a1 + half) / step - 0.5).astype(np.int64)
    col0, col1 = np.clip(col0, 0, len(azimuths) - 1), np.clip(col1, -1, len(azimuths) - 1)
    row0 = np.searchsorted(elevations, e0, side="left")
    row1 = np.searchsorted(elevations, e1, side="right") - 1
    far = rmin > sensor.max_range
    empty = far | (col0 > col1) | (row0 > row1) | ((a1 < -half) & ~full) | ((a0 > half) & ~full)
    col1 = np.where(empty, col0 - 1, col1)
    return row0, row1, col0, col1


def _pairs(row0: np.ndarray, row1: np.ndarray, col0: np.ndarray, col1: np.ndarray, n_cols: int
           ) -> tuple[np.ndarray, np.ndarray]:
    """Enumerate (ray id, primitive index) of every ray in every primitive's footprint."""
    nr = np.maximum(row1 - row0 + 1, 0)
    nc = np.maximum(col1 - col0 + 1, 0)
    counts = nr * nc
    total = int(counts.sum())
    prim = np.repeat(np.arange(len(counts)), counts)
    start = np.cumsum(counts) - counts
    local = np.arange(total, dtype=np.int64) - start[prim]
    width = nc[prim]
    rows = row0[prim] + local // np.maximum(width, 1)
    cols = col0[prim] + local % np.maximum(width, 1)
    return rows * n_cols + cols, prim


def box_params(boxes: np.ndarray) -> np.ndarray:
    """(8, K) float32, one row per quantity of each box: cos and sin of yaw, the LiDAR origin in
    the box's frame (3 rows), and the half sizes (3 rows). Computed once per part, then gathered
    per ray/part pair; rows (not columns) so every pairwise operation runs on contiguous arrays."""
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    o = [-(boxes[:, 0] * c + boxes[:, 1] * s), -(-boxes[:, 0] * s + boxes[:, 1] * c), -boxes[:, 2]]
    return np.stack([c, s, *o, *(boxes[:, 3:6] * 0.5).T]).astype(np.float32)


def _slab(dirs: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry distance of rays from the origin into oriented boxes, pairwise (slab method in
    each box's own frame).

    Args:
        dirs: (3, P) float32 unit ray directions (rows x, y, z).
        params: (8, P) :func:`box_params` of the box each ray is tested against.
    Returns:
        t (P,) float32 entry distance (inf where the ray misses or starts inside the box),
        cos (P,) float32 |cosine| between the ray and the entered face's normal (that normal is a
        local axis, so the cosine is the ray's local component along it).
    """
    c, s = params[0], params[1]
    local = (dirs[0] * c + dirs[1] * s, dirs[1] * c - dirs[0] * s, dirs[2])
    tnear = tfar = cos = None
    for k, dk in enumerate(local):
        dk = np.where(np.abs(dk) < 1e-9, np.float32(1e-9), dk)
        inv = np.float32(1.0) / dk
        a = (-params[5 + k] - params[2 + k]) * inv
        b = (params[5 + k] - params[2 + k]) * inv
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        if tnear is None:
            tnear, tfar, cos = lo, hi, dk.copy()
        else:
            later = lo > tnear
            cos[later] = dk[later]
            tnear, tfar = np.maximum(tnear, lo), np.minimum(tfar, hi)
    hit = (tnear <= tfar) & (tnear > 0)
    return np.where(hit, tnear, np.float32(np.inf)), np.abs(cos)


BEAM_ORDERS = ("top_first", "bottom_first")


def cast(scene: Scene, sensor: SensorPreset, rng: np.random.Generator, beam_order: str = "top_first") -> Scan:
    """Simulate one sweep of ``sensor`` over ``scene`` (see the module docstring). ``beam_order``
    only orders the returns; the points and every random draw are the same for both."""
    if beam_order not in BEAM_ORDERS:
        raise ValueError(f"beam_order={beam_order!r}: choose from {BEAM_ORDERS}")
    grid = ray_grid(sensor)
    dirs = grid.directions_t                                         # (3, R) rows x, y, z
    n_rays, n_cols = dirs.shape[1], len(grid.azimuths)
    t_ground, cos_ground = _ground_hits(dirs, scene.ground)

    boxes, owner, refl, por = scene.primitives()
    r0, r1, c0, c1 = _footprints(boxes, sensor, grid.elevations, grid.azimuths)
    ray, prim = _pairs(r0, r1, c0, c1, n_cols)
    t_geo, cos = _slab(dirs[:, ray], box_params(boxes)[:, prim])
    hit = t_geo <= sensor.max_range
    ray, prim, t_geo, cos = ray[hit], prim[hit], t_geo[hit], cos[hit]
    # porous parts let a ray through; the next surface along it then wins
    passes = rng.random(len(ray)) < por[prim]
    t_eff = np.where(passes, np.float32(np.inf), t_geo)
    best = t_ground.copy()
    np.minimum.at(best, ray, t_eff)
    winner = np.full(n_rays, -1, dtype=np.int64)                     # pair index, -1 = ground/none
    won = np.flatnonzero(t_eff == best[ray])
    winner[ray[won]] = won
    occ_toward, occ_blocked = _occlusion(ray, owner[prim], t_geo, best, len(scene.objects))

    ids = np.flatnonzero((best <= sensor.max_range) & (best >= sensor.min_range))
    w = winner[ids]
    on_obj = w >= 0
    wo = w[on_obj]
    albedo = np.full(len(ids), scene.ground.reflectivity, dtype=np.float32)
    albedo[on_obj] = refl[prim[wo]]
    cos_inc = cos_ground[ids]
    cos_inc[on_obj] = cos[wo]
    hit_idx = np.full(len(ids), GROUND, dtype=np.int64)
    hit_idx[on_obj] = owner[prim[wo]]

    keep, pts = _returns(dirs, ids, best[ids], albedo, cos_inc, sensor, rng)
    ids, hit_kept = ids[keep], hit_idx[keep]
    if beam_order == "top_first":               # ray ids are row-major with rows ascending in elevation
        n_rows = n_rays // n_cols
        order = np.argsort((n_rows - 1 - ids // n_cols) * n_cols + ids % n_cols, kind="stable")
        pts, hit_kept, ids = pts[order], hit_kept[order], ids[order]
    return Scan(pts, hit_kept, ids, occ_toward, occ_blocked)


def _ground_hits(dirs: np.ndarray, g: GroundPlane) -> tuple[np.ndarray, np.ndarray]:
    """(R,) range to the ground plane along each ray (inf where it never meets it) and the
    |cosine| of the incidence angle there."""
    # ground plane z = -H + a x + b y  ->  t = -H / (dz - a dx - b dy) for a downward-facing denominator
    denom = dirs[2] - np.float32(g.slope_x) * dirs[0] - np.float32(g.slope_y) * dirs[1]
    with np.errstate(divide="ignore"):
        t_ground = np.where(denom < -1e-6, np.float32(-g.height) / denom, np.float32(np.inf)).astype(np.float32)
    cos_ground = np.abs(denom) / np.float32(np.sqrt(1.0 + g.slope_x ** 2 + g.slope_y ** 2))
    return t_ground, cos_ground


def _returns(dirs: np.ndarray, ids: np.ndarray, t: np.ndarray, albedo: np.ndarray, cos_inc: np.ndarray,
             sensor: SensorPreset, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Dropout, range noise and intensity for the N rays ``ids`` that hit something at range ``t``:
    the indices (into the N) of the returns kept and their (K, 4) points x, y, z, intensity."""
    drop_p = sensor.dropout + sensor.far_dropout * (t / np.float32(sensor.max_range)) ** 2 * (1.0 - albedo)
    u_drop = rng.random(len(ids), dtype=np.float32)
    noise_r = rng.standard_normal(len(ids), dtype=np.float32)
    noise_i = rng.standard_normal(len(ids), dtype=np.float32)
    keep = np.flatnonzero(u_drop >= drop_p)
    t_noisy = np.maximum(t[keep] + noise_r[keep] * np.float32(sensor.range_noise_std), np.float32(sensor.min_range))
    pts = np.empty((len(keep), 4), dtype=np.float32)
    for k in range(3):
        pts[:, k] = dirs[k, ids[keep]] * t_noisy
    pts[:, 3] = np.clip(albedo[keep] * (0.3 + 0.7 * cos_inc[keep]) + noise_i[keep] * np.float32(sensor.intensity_noise_std),
                        0.0, 1.0)
    return keep, pts


def _occlusion(ray: np.ndarray, obj: np.ndarray, t_geo: np.ndarray, best: np.ndarray, n_obj: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """Per object: rays that meet it, and of those the rays whose first surface is nearer than it."""
    if len(ray) == 0:
        z = np.zeros(n_obj, dtype=np.int64)
        return z, z.copy()
    key = ray * n_obj + obj
    uniq, inv = np.unique(key, return_inverse=True)
    t_obj = np.full(len(uniq), np.inf, dtype=np.float32)
    np.minimum.at(t_obj, inv, t_geo)                                   # object's own nearest surface
    u_ray, u_obj = uniq // n_obj, uniq % n_obj
    blocked = best[u_ray] < t_obj - 1e-3
    toward = np.bincount(u_obj, minlength=n_obj).astype(np.int64)
    return toward, np.bincount(u_obj, weights=blocked, minlength=n_obj).astype(np.int64)
