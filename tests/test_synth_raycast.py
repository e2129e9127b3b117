"""The simulator's ray caster: exact hits, culling that loses no hit, occlusion, porosity, noise model."""
from __future__ import annotations

import numpy as np
import pytest

from bench.synth import raycast
from bench.synth.sampling import sample_scene
from bench.synth.scene import GROUND, GroundPlane, Scene, SceneObject, car
from bench.synth.sensors import HDL64, UGV32, get_sensor, ray_grid

EXACT = dict(range_noise_std=0.0, dropout=0.0, far_dropout=0.0, intensity_noise_std=0.0)


def _box_obj(box, cls="Wall", porosity=0.0) -> SceneObject:
    box = np.asarray(box, dtype=np.float64)
    return SceneObject(cls, box, box[None].copy(), np.array([0.5]), np.array([porosity]))


def test_presets_match_the_issue():
    assert HDL64.n_beams == 64 and UGV32.n_beams == 32
    assert max(HDL64.elevations_deg) == pytest.approx(2.0) and min(HDL64.elevations_deg) == pytest.approx(-24.9)
    assert max(UGV32.elevations_deg) == pytest.approx(10.0) and min(UGV32.elevations_deg) == pytest.approx(-30.0)
    assert (HDL64.azimuth_step_deg, HDL64.max_range, HDL64.mount_height) == (0.08, 120.0, 1.73)
    assert (UGV32.azimuth_step_deg, UGV32.max_range, UGV32.range_noise_std, UGV32.rate_hz) == (0.2, 100.0, 0.03, 10.0)
    assert 125_000 <= HDL64.n_rays <= 135_000          # an HDL-64E's ~130k rays a frame
    dirs = ray_grid(HDL64).directions
    assert dirs.shape == (HDL64.n_rays, 3) and np.allclose(np.linalg.norm(dirs, axis=1), 1, atol=1e-6)
    with pytest.raises(KeyError, match="not_a_field"):
        get_sensor("hdl64", not_a_field=1)


def test_ground_only_scene_hits_the_plane_exactly():
    sensor = get_sensor("ugv32", **EXACT)
    scan = raycast.cast(Scene([], GroundPlane(height=sensor.mount_height)), sensor, np.random.default_rng(0))
    assert scan.points.dtype == np.float32 and scan.points.shape[1] == 4
    assert (scan.hit == GROUND).all()
    np.testing.assert_allclose(scan.points[:, 2], -sensor.mount_height, atol=1e-4)
    # every downward ray whose ground hit is within range returns, no upward ray does
    grid = ray_grid(sensor)
    d = grid.directions
    t = np.where(d[:, 2] < 0, -sensor.mount_height / np.minimum(d[:, 2], -1e-12), np.inf)
    expected = np.flatnonzero((t <= sensor.max_range) & (t >= sensor.min_range))
    np.testing.assert_array_equal(np.sort(scan.ray_id), expected)


def test_wall_hit_at_its_face_distance():
    sensor = get_sensor("hdl64", **EXACT)
    wall_box = [20.0, 0.0, 0.0, 1.0, 30.0, 10.0, 0.0]             # front face at x = 19.5
    scan = raycast.cast(Scene([_box_obj(wall_box)], GroundPlane(height=sensor.mount_height)), sensor,
                        np.random.default_rng(0))
    on = scan.points[scan.hit == 0]
    assert len(on) > 1000
    np.testing.assert_allclose(on[:, 0], 19.5, atol=1e-3)
    assert (np.abs(on[:, 1]) <= 15.0 + 1e-3).all()
    behind = scan.points[:, 0] > 19.5 + 1e-3
    assert behind.any() and (np.abs(scan.points[behind, 1]) > 15.0).all()   # only seen around it, never through
    assert 0.0 <= scan.points[:, 3].min() and scan.points[:, 3].max() <= 1.0


def test_culling_loses_no_hit():
    """Every ray/part pair that really intersects (brute force over all rays x parts) is enumerated."""
    sensor = UGV32
    rng = np.random.default_rng(5)
    scene = sample_scene(rng, mount_height=sensor.mount_height)
    boxes, *_ = scene.primitives()
    grid = ray_grid(sensor)
    n_rays, n_prim = len(grid.directions), len(boxes)
    ray_all = np.repeat(np.arange(n_rays), n_prim)
    prim_all = np.tile(np.arange(n_prim), n_rays)
    t, _ = raycast._slab(grid.directions_t[:, ray_all], raycast.box_params(boxes)[:, prim_all])
    true = set((ray_all * n_prim + prim_all)[np.isfinite(t) & (t <= sensor.max_range)].tolist())
    assert len(true) > 1000
    r0, r1, c0, c1 = raycast._footprints(boxes, sensor, grid.elevations, grid.azimuths)
    ray, prim = raycast._pairs(r0, r1, c0, c1, len(grid.azimuths))
    enumerated = set((ray * n_prim + prim).tolist())
    assert true <= enumerated
    assert len(enumerated) < 0.2 * n_rays * n_prim             # and culling does cull


def _car_scene(with_occluder: bool, porosity: float = 0.0) -> Scene:
    rng = np.random.default_rng(0)
    objs = [car(np.array([20.0, 0.0, -1.73 + 0.75, 4.0, 1.7, 1.5, 0.3]), rng)]
    objs[0].porosity[:] = 0.0                    # opaque glass: every ray toward the car can be counted
    if with_occluder:
        objs.append(_box_obj([10.0, 0.3, -1.73 + 1.0, 0.5, 1.2, 2.0, 0.0], porosity=porosity))
    return Scene(objs, GroundPlane(height=1.73))


def test_occlusion_hides_points_behind_a_nearer_object():
    sensor = get_sensor("hdl64", **EXACT)
    alone = raycast.cast(_car_scene(False), sensor, np.random.default_rng(0))
    hidden = raycast.cast(_car_scene(True), sensor, np.random.default_rng(0))
    n_alone, n_hidden = (alone.hit == 0).sum(), (hidden.hit == 0).sum()
    assert n_alone > 300 and n_hidden < 0.6 * n_alone
    assert alone.rays_blocked[0] == 0
    # the same rays go toward the car either way; the blocked ones are exactly those the car lost
    assert hidden.rays_toward[0] == alone.rays_toward[0]
    assert hidden.rays_blocked[0] == n_alone - n_hidden
    # the rays the car lost are the occluder's now
    lost = np.setdiff1d(alone.ray_id[alone.hit == 0], hidden.ray_id[hidden.hit == 0])
    assert np.isin(lost, hidden.ray_id[hidden.hit == 1]).all()


def test_porous_parts_let_rays_through():
    sensor = get_sensor("hdl64", **EXACT)
    clear = raycast.cast(_car_scene(True, porosity=1.0), sensor, np.random.default_rng(0))
    half = raycast.cast(_car_scene(True, porosity=0.5), sensor, np.random.default_rng(0))
    opaque = raycast.cast(_car_scene(True, porosity=0.0), sensor, np.random.default_rng(0))
    assert (clear.hit == 1).sum() == 0 and clear.rays_blocked[0] == 0
    assert (opaque.hit == 0).sum() < (half.hit == 0).sum() < (clear.hit == 0).sum()


def test_noise_and_dropout_follow_the_preset():
    scene = _car_scene(False)
    exact = raycast.cast(scene, get_sensor("hdl64", **EXACT), np.random.default_rng(0))
    noisy_sensor = get_sensor("hdl64", range_noise_std=0.05, dropout=0.2, far_dropout=0.0, intensity_noise_std=0.0)
    noisy = raycast.cast(scene, noisy_sensor, np.random.default_rng(0))
    assert 0.75 < len(noisy.points) / len(exact.points) < 0.85          # ~20 % dropped
    common, ie, i_n = np.intersect1d(exact.ray_id, noisy.ray_id, return_indices=True)
    dr = np.linalg.norm(noisy.points[i_n, :3], axis=1) - np.linalg.norm(exact.points[ie, :3], axis=1)
    assert abs(dr.std() - 0.05) < 0.005 and abs(dr.mean()) < 0.005


def test_same_rng_same_scan():
    scene = sample_scene(np.random.default_rng(3))
    a = raycast.cast(scene, HDL64, np.random.default_rng(9))
    b = raycast.cast(scene, HDL64, np.random.default_rng(9))
    assert a.points.tobytes() == b.points.tobytes() and (a.hit == b.hit).all()


def test_points_are_listed_top_beam_first_as_kitti():
    """KITTI's HDL-64E files list the returns beam by beam from the top beam down (frame 000134:
    +2 deg first); a voxelizer keeps a crowded voxel's first points at test time, so the order
    decides which points a detector sees. ``bottom_first`` (the order before 2026-12-22) holds the
    same points and draws: only the order differs."""
    sensor = get_sensor("hdl64_10hz")
    scene = sample_scene(np.random.default_rng(3), mount_height=sensor.mount_height)
    top = raycast.cast(scene, sensor, np.random.default_rng(4))
    bottom = raycast.cast(scene, sensor, np.random.default_rng(4), beam_order="bottom_first")
    n_cols = len(ray_grid(sensor).azimuths)
    row_top, row_bottom = top.ray_id // n_cols, bottom.ray_id // n_cols
    assert (np.diff(row_top) <= 0).all() and (np.diff(row_bottom) >= 0).all()
    assert row_top[0] > row_top[-1]                                      # several beams, top one first
    same_row = np.diff(row_top) == 0
    assert (np.diff(top.ray_id)[same_row] > 0).all()                     # a beam's returns in azimuth order
    order = np.argsort(bottom.ray_id)
    back = np.argsort(top.ray_id)
    np.testing.assert_array_equal(top.points[back], bottom.points[order])
    np.testing.assert_array_equal(top.hit[back], bottom.hit[order])
    elev = np.arcsin(top.points[:, 2] / np.linalg.norm(top.points[:, :3], axis=1))
    assert elev[: len(elev) // 10].mean() > elev[-len(elev) // 10:].mean() + 0.2
    with pytest.raises(ValueError, match="beam_order='sideways'"):
        raycast.cast(scene, sensor, np.random.default_rng(4), beam_order="sideways")
