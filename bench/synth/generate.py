"""Write a synthetic KITTI-format dataset root.

``generate(out_dir, num_frames, sensor="hdl64", seed=0, workers=None, ...)`` writes::

    out_dir/
      training/velodyne/NNNNNN.bin   float32 (x, y, z, reflectance), LiDAR frame, front sector
      training/label_2/NNNNNN.txt    KITTI label rows (see bench.synth.labels)
      training/calib/NNNNNN.txt      KITTI calib (see bench.synth.camera)
      training/planes/NNNNNN.txt     the frame's road plane, as KITTI's planes files (bench.data.road_plane)
      training/labels/NNNNNN.label   per-point SemanticKITTI labels (see bench.synth.semantic)
      training/image_2/NNNNNN.png    only with write_images=True: a depth/intensity render
      ImageSets/train.txt, val.txt   a deterministic split (val_fraction of the frames)
      ImageSets/trainval.txt         all frames
      synth_meta.json                sensor, seed, scene config: how the root was made

Frame i is simulated from ``numpy.random.default_rng([seed, i])`` alone, so the bytes written
do not depend on the worker count or order. Frames are simulated in parallel worker processes
(``workers``, default: all cores) with a tqdm progress bar; every file is written to a temp
name and renamed into place, so an interrupted run leaves no half-written file.
"""
from __future__ import annotations

import multiprocessing as mp
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
import torch

from bench.data.kitti import write_label, write_points
from bench.data.road_plane import PLANES_DIR, lidar_plane_to_rect, plane_from_ground, write_plane
from bench.data.types import KittiObjects
from bench.io_atomic import atomic_write_bytes, atomic_write_json, atomic_write_text
from bench.progress import progress_bar
from bench.synth.camera import IMAGE_SIZE, kitti_calib, render_image
from bench.synth.labels import MIN_HEIGHT_PX, MIN_POINTS, label_objects
from bench.synth.raycast import BEAM_ORDERS, Scan, cast
from bench.synth.sampling import SceneConfig, sample_scene
from bench.synth.scene import GroundPlane, Scene
from bench.synth.semantic import semantic_labels, write_semantic_labels
from bench.synth.sensors import SensorPreset, get_sensor


class Frame(NamedTuple):
    """One simulated frame: its scene, scan and label rows."""

    scene: Scene
    scan: Scan
    labels: KittiObjects


def road_plane(ground: GroundPlane) -> np.ndarray:
    """A scene's ground as a KITTI road plane (4,): rectified camera frame of :func:`kitti_calib`."""
    return lidar_plane_to_rect(plane_from_ground(ground.height, ground.slope_x, ground.slope_y), kitti_calib())


def frame_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of frame ``index`` of a run seeded ``seed``."""
    return np.random.default_rng([int(seed), int(index)])


def simulate_frame(index: int, sensor: SensorPreset, seed: int = 0, scene_config: SceneConfig = SceneConfig(),
                   min_points: int = MIN_POINTS, min_height_px: float = MIN_HEIGHT_PX,
                   beam_order: str = "top_first") -> Frame:
    """Sample, cast and label frame ``index`` (deterministic in (seed, index)); ``beam_order``
    orders the returns (:func:`bench.synth.raycast.cast`)."""
    rng = frame_rng(seed, index)
    scene = sample_scene(rng, scene_config, mount_height=sensor.mount_height)
    scan = cast(scene, sensor, rng, beam_order)
    labels = label_objects(scene, scan, kitti_calib(), IMAGE_SIZE, min_points, min_height_px)
    return Frame(scene, scan, labels)


class _Job(NamedTuple):
    root: str
    sensor: SensorPreset
    seed: int
    scene_config: SceneConfig
    min_points: int
    min_height_px: float
    write_images: bool
    beam_order: str


def _write_frame(job: _Job, index: int) -> tuple[int, int, dict[str, int]]:
    """Simulate and write frame ``index``; returns (index, points, label-name counts)."""
    frame = simulate_frame(index, job.sensor, job.seed, job.scene_config, job.min_points, job.min_height_px,
                           job.beam_order)
    root, name = Path(job.root) / "training", f"{index:06d}"
    write_points(root / "velodyne" / f"{name}.bin", frame.scan.points)
    write_label(root / "label_2" / f"{name}.txt", frame.labels)
    write_semantic_labels(root / "labels" / f"{name}.label", semantic_labels(frame.scene, frame.scan.hit))
    atomic_write_text(root / "calib" / f"{name}.txt", kitti_calib().to_text())
    write_plane(root / PLANES_DIR / f"{name}.txt", road_plane(frame.scene.ground))
    if job.write_images:
        ok, png = cv2.imencode(".png", render_image(frame.scan.points, kitti_calib()))
        if not ok:
            raise RuntimeError(f"OpenCV could not encode image {name}.png")
        atomic_write_bytes(root / "image_2" / f"{name}.png", png.tobytes())
    names, counts = np.unique(frame.labels.name, return_counts=True)
    return index, len(frame.scan.points), {str(n): int(c) for n, c in zip(names, counts)}


_JOB: _Job | None = None


def _init_worker(job: _Job) -> None:
    global _JOB
    _JOB = job

    torch.set_num_threads(1)                      # one frame per core; calib maths is tiny


def _worker(index: int) -> tuple[int, int, dict[str, int]]:
    assert _JOB is not None
    return _write_frame(_JOB, index)


def split_frames(num_frames: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Deterministic (train, val) frame indices: a seeded shuffle, val the first share, both sorted."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    perm = np.random.default_rng([int(seed), 2**31 - 1]).permutation(num_frames)
    n_val = int(round(val_fraction * num_frames))
    return sorted(perm[n_val:].tolist()), sorted(perm[:n_val].tolist())


def _scene_config(scene_config: SceneConfig | dict[str, Any] | None) -> SceneConfig:
    """A :class:`SceneConfig` from itself, a dict of its fields (KeyError naming unknown keys) or None."""
    if scene_config is None:
        return SceneConfig()
    if isinstance(scene_config, SceneConfig):
        return scene_config
    unknown = sorted(set(scene_config) - set(SceneConfig.__dataclass_fields__))
    if unknown:
        raise KeyError(f"scene_config key(s) {unknown} are not SceneConfig fields; "
                       f"known: {sorted(SceneConfig.__dataclass_fields__)}")
    return SceneConfig(**dict(scene_config))


def _write_frames(job: _Job, num_frames: int, workers: int | None,
                  progress: bool) -> list[tuple[int, int, dict[str, int]]]:
    """:func:`_write_frame` for frames 0..num_frames-1, in this process (``workers=1``) or a spawn
    pool (None: all cores); the results in completion order."""
    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    workers = max(1, min(workers, max(num_frames, 1)))
    results = []
    bar = progress_bar(total=num_frames, desc=f"synth {job.sensor.name}", unit="frame", disable=not progress)
    if workers == 1:                              # in this process: leave its torch threads alone
        for i in range(num_frames):
            results.append(_write_frame(job, i))
            bar.update()
    else:
        ctx = mp.get_context("spawn")             # no fork after torch/OpenMP threads exist
        with ctx.Pool(workers, initializer=_init_worker, initargs=(job,)) as pool:
            for r in pool.imap_unordered(_worker, range(num_frames), chunksize=4):
                results.append(r)
                bar.update()
    bar.close()
    return results


def generate(out_dir: str | Path, num_frames: int, sensor: str | SensorPreset = "hdl64", seed: int = 0,
             workers: int | None = None, val_fraction: float = 0.25, write_images: bool = False,
             scene_config: SceneConfig | dict[str, Any] | None = None,
             sensor_overrides: dict[str, Any] | None = None, min_points: int = MIN_POINTS, min_height_px: float = MIN_HEIGHT_PX,
             progress: bool = True, beam_order: str = "top_first") -> dict[str, Any]:
    """Write a KITTI-format root of ``num_frames`` simulated frames to ``out_dir``.

    Args:
        out_dir: dataset root to create (existing frame files are overwritten).
        num_frames: frames to simulate (indices 0..num_frames-1).
        sensor: preset name ('hdl64', 'hdl64_10hz', 'ugv32') or a :class:`SensorPreset`.
        seed: run seed; frame i depends on (seed, i) only.
        workers: worker processes (None: all cores; 1: in this process).
        val_fraction: share of frames listed in ImageSets/val.txt (the rest in train.txt).
        write_images: also write training/image_2 depth/intensity renders.
        scene_config: :class:`SceneConfig` or a dict of its fields.
        sensor_overrides: fields of the preset to change, e.g. ``{"range_noise_std": 0.05}``.
        min_points, min_height_px: DontCare thresholds (see :mod:`bench.synth.labels`).
        progress: show a tqdm bar.
        beam_order: the order of each cloud's points: ``top_first`` (KITTI's files) or
            ``bottom_first`` (this generator before 2026-12-22); see :mod:`bench.synth.raycast`.
    Returns:
        summary dict (also stored in ``synth_meta.json``): frames, points and label counts.
    """
    if num_frames < 0:
        raise ValueError(f"num_frames must be >= 0, got {num_frames}")
    if beam_order not in BEAM_ORDERS:
        raise ValueError(f"beam_order={beam_order!r}: choose from {BEAM_ORDERS}")
    preset = sensor if isinstance(sensor, SensorPreset) else get_sensor(sensor)
    if sensor_overrides:
        preset = preset.with_overrides(**dict(sensor_overrides))
    scene_config = _scene_config(scene_config)
    root = Path(out_dir)
    dirs = ["velodyne", "label_2", "calib", PLANES_DIR, "labels"] + (["image_2"] if write_images else [])
    for d in dirs:
        (root / "training" / d).mkdir(parents=True, exist_ok=True)
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    job = _Job(str(root), preset, int(seed), scene_config, int(min_points), float(min_height_px), bool(write_images),
               beam_order)
    results = _write_frames(job, num_frames, workers, progress)

    train, val = split_frames(num_frames, val_fraction, seed)
    for name, ids in (("train", train), ("val", val), ("trainval", list(range(num_frames)))):
        atomic_write_text(root / "ImageSets" / f"{name}.txt", "".join(f"{i:06d}\n" for i in ids))
    labels: dict[str, int] = {}
    for _, _, counts in results:
        for k, v in counts.items():
            labels[k] = labels.get(k, 0) + v
    summary = {
        "frames": num_frames, "seed": int(seed), "sensor": asdict(preset), "scene_config": asdict(scene_config),
        "min_points": int(min_points), "min_height_px": float(min_height_px),
        "points_per_frame_mean": float(np.mean([r[1] for r in results])) if results else 0.0,
        "labels": dict(sorted(labels.items())), "train": len(train), "val": len(val),
        "val_fraction": float(val_fraction), "write_images": bool(write_images), "beam_order": beam_order,
    }
    atomic_write_json(root / "synth_meta.json", summary)
    return summary
