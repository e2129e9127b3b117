"""Simulated leader-follower drives with the ugv32 LiDAR at 10 Hz, and the KITTI training set.

A sequence (``build_sequence(cfg, seed)``):

* a path (``straight`` or ``curved``: a 90 deg left turn on a 25 m radius, eased in and out),
  see :mod:`bench.pose.paths`;
* the follower on it with speed ``v0 + dv cos(2 pi t / period)``; the leader (fixed size
  :data:`bench.pose.world.LEADER_SIZE`, built by the simulator's car builder, class ``Car``) ahead
  on the same path at an arc-length gap that rises from ``gap_min_m`` to ``gap_max_m`` and back
  (``gap_min + (gap_max - gap_min) (1 - cos(2 pi t / T)) / 2``, T = ``gap_period_s``, 20 s: one
  rise and fall over the default 200-frame drive);
* occlusion events: for each ``occlusions`` entry (a fraction of the drive), a van crosses the path
  between the two, perpendicular to it, at ``occluder_speed``, centred at that time, halfway
  between them; the frames in which the leader is occluded are measured from the ray caster
  (the share of rays toward the leader that something nearer blocks >= ``occluded_fraction``);
* distractors: an oncoming car in the opposite lane and roadside clutter (parked cars and vans,
  poles, trees, hedges, walls, buildings);
* ground truth for both vehicles (world poses; the leader's pose and box in the follower's frame),
  and the follower's IMU/GNSS ego-pose estimate (:mod:`bench.pose.ego`).

Written as a KITTI root (``training/{velodyne,label_2,calib}``, ``ImageSets/val.txt`` listing all
frames) plus ``sequence.npz`` (the arrays of :class:`SequenceTruth`) and ``sequence.json`` (the
config, seed and occlusion spans). Everything is a function of (config, seed).

The training set (``generate_training_set``) draws independent frames of such scenes (random
curvature, gap 3-22 m, optional crossing occluder and oncoming car) and labels them as KITTI
does (:func:`bench.synth.labels.label_objects`), the leader as ``Car``.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from bench.data.kitti import write_label, write_points
from bench.pose.ego import GnssSpec, ImuSpec, simulate_ego
from bench.pose.metrics import event_spans
from bench.pose.paths import SpeedProfile, integrate_path, kinematics, make_path
from bench.pose.world import LEADER_SIZE, VAN_SIZE, Actor, at_origin_box, frame_scene, path_point, static_clutter
from bench.progress import progress_bar
from bench.synth import scene as S
from bench.synth.camera import IMAGE_SIZE, kitti_calib
from bench.synth.generate import split_frames
from bench.synth.labels import label_objects_indexed
from bench.synth.raycast import cast
from bench.synth.sensors import get_sensor


@dataclass(frozen=True)
class SequenceConfig:
    path: str = "straight"
    num_frames: int = 200
    rate_hz: float = 10.0
    sensor: str = "ugv32"
    leader_size: tuple[float, float, float] = LEADER_SIZE
    speed: float = 3.0
    speed_variation: float = 0.3
    speed_period_s: float = 8.0
    gap_min_m: float = 5.0
    gap_max_m: float = 18.0
    gap_period_s: float = 20.0
    occlusions: tuple[float, ...] = (0.5,)
    occluder_speed: float = 4.0
    occluder_travel_m: float = 12.0
    occluded_fraction: float = 0.5
    oncoming: bool = True
    clutter_density: float = 1.0
    start_s: float = 20.0
    imu_rate_hz: float = 100.0
    imu: ImuSpec = field(default_factory=ImuSpec)
    gnss: GnssSpec = field(default_factory=GnssSpec)

    @property
    def duration(self) -> float:
        return (self.num_frames - 1) / self.rate_hz


@dataclass
class SequenceTruth:
    """Ground truth of a sequence (T frames).

    t (T,); follower (T, 3) and leader (T, 3) true world poses; ego (T, 3) the follower's
    IMU/GNSS estimate; leader_local (T, 3) the leader's true pose in the follower's frame;
    leader_box (T, 7) its LiDAR box; occluded_frac (T,) share of its rays blocked (NaN if none
    reach it); leader_points (T,); occluded (T,) bool; cars (K, 8) every Car box in the
    follower's frame as (frame, box7); vans (J, 8) likewise for vans (the devkit's neighbour
    class).
    """

    t: np.ndarray
    follower: np.ndarray
    leader: np.ndarray
    ego: np.ndarray
    leader_local: np.ndarray
    leader_box: np.ndarray
    occluded_frac: np.ndarray
    leader_points: np.ndarray
    occluded: np.ndarray
    cars: np.ndarray
    vans: np.ndarray

    def cars_in(self, frame: int) -> np.ndarray:
        return self.cars[self.cars[:, 0] == frame, 1:]

    def vans_in(self, frame: int) -> np.ndarray:
        return self.vans[self.vans[:, 0] == frame, 1:]

    @property
    def occlusion_spans(self) -> list[tuple[int, int]]:
        return event_spans(self.occluded)


@dataclass
class SequenceRoot:
    """A sequence on disk: its KITTI root, frame ids, truth and metadata."""

    root: Path
    name: str
    frame_ids: list[str]
    truth: SequenceTruth
    meta: dict[str, Any]

    def velodyne(self, i: int) -> Path:
        return self.root / "training" / "velodyne" / f"{self.frame_ids[i]}.bin"

    def label(self, i: int) -> Path:
        return self.root / "training" / "label_2" / f"{self.frame_ids[i]}.txt"


def _gap(cfg: SequenceConfig, t: np.ndarray) -> np.ndarray:
    T = cfg.gap_period_s
    return cfg.gap_min_m + (cfg.gap_max_m - cfg.gap_min_m) * (1 - np.cos(2 * np.pi * t / T)) / 2


def _gap_rate(cfg: SequenceConfig, t: np.ndarray) -> np.ndarray:
    T = cfg.gap_period_s
    return (cfg.gap_max_m - cfg.gap_min_m) * np.pi / T * np.sin(2 * np.pi * t / T)


def _actors(cfg: SequenceConfig, path, sp: SpeedProfile, t: np.ndarray, rng: np.random.Generator,
            mount: float) -> list[Actor]:
    s_f = sp.s(t)
    s_l = s_f + _gap(cfg, t)
    leader_obj = S.car(at_origin_box(cfg.leader_size, mount), rng, cls="Car")
    actors = [Actor(leader_obj, path.pose(s_l), "leader")]
    for frac in cfg.occlusions:
        tc = frac * cfg.duration
        sc = float(np.interp(tc, t, s_f + 0.5 * _gap(cfg, t)))
        x0, y0, psi = path.pose(np.array(sc))
        u = cfg.occluder_speed * (t - tc) - 0.0   # lateral offset, moving right to left
        present = np.abs(u) <= cfg.occluder_travel_m
        poses = np.stack([x0 - u * np.sin(psi), y0 + u * np.cos(psi), np.full_like(t, psi + np.pi / 2)], axis=1)
        poses[~present] = np.nan
        actors.append(Actor(S.car(at_origin_box(VAN_SIZE, mount), rng, cls="Van"), poses, "occluder"))
    if cfg.oncoming:
        t_meet = 0.3 * cfg.duration
        v_o = 4.0
        s_o = float(np.interp(t_meet, t, s_f)) - v_o * (t - t_meet)
        size = (float(rng.normal(3.9, 0.2)), float(rng.normal(1.63, 0.05)), float(rng.normal(1.5, 0.05)))
        ok = (s_o >= 0) & (s_o <= path.length)
        poses = np.full((len(t), 3), np.nan)
        lane = 3.5
        for i in np.flatnonzero(ok):       # one pose per frame
            poses[i] = path_point(path, float(s_o[i]), lane, np.pi)
        actors.append(Actor(S.car(at_origin_box(size, mount), rng), poses, "oncoming"))
    return actors


def build_sequence(cfg: SequenceConfig, seed: int, out_dir: str | Path, name: str | None = None) -> SequenceRoot:
    """Simulate and write one sequence (module docstring) into ``out_dir``; returns it loaded."""
    if cfg.num_frames < 2:
        raise ValueError(f"a sequence needs at least 2 frames, got num_frames={cfg.num_frames}")
    rng = np.random.default_rng([int(seed), 7])
    sensor = get_sensor(cfg.sensor)
    mount = sensor.mount_height
    sp = SpeedProfile(s0=cfg.start_s, v0=cfg.speed, dv=cfg.speed_variation, period=cfg.speed_period_s)
    t = np.arange(cfg.num_frames) / cfg.rate_hz
    v_leader = sp.v(t) + _gap_rate(cfg, t)
    if v_leader.min() < 0.2:
        raise ValueError(f"sequence config makes the leader stop or reverse (min speed {v_leader.min():.2f} m/s): "
                         f"the gap changes too fast; lower gap_max_m - gap_min_m, lengthen gap_period_s or raise speed")
    length = float(sp.s(t[-1:])[0]) + cfg.gap_max_m + 60.0
    path = make_path(cfg.path, length)
    # Follower truth at the IMU rate (frames are every imu_rate / rate samples).
    every = int(round(cfg.imu_rate_hz / cfg.rate_hz))
    t_imu = np.arange((cfg.num_frames - 1) * every + 1) / cfg.imu_rate_hz
    kin = kinematics(path, sp.s(t_imu), sp.v(t_imu), sp.a(t_imu))
    ego = simulate_ego(t_imu, kin, every, np.random.default_rng([int(seed), 11]), cfg.imu, cfg.gnss)
    follower = path.pose(sp.s(t))
    actors = _actors(cfg, path, sp, t, rng, mount)
    static = static_clutter(path, rng, (max(0.0, cfg.start_s - 10.0), length), mount, cfg.clutter_density)

    root = Path(out_dir)
    ids = [f"{i:06d}" for i in range(cfg.num_frames)]
    fr = _write_frames(root, ids, actors, static, follower, sensor, int(seed))
    occluded = np.nan_to_num(fr.occluded_fraction, nan=1.0) >= cfg.occluded_fraction
    truth = SequenceTruth(t, follower, np.stack([a.poses for a in actors if a.role == "leader"])[0], ego.estimate,
                          fr.leader_box[:, [0, 1, 6]], fr.leader_box, fr.occluded_fraction, fr.leader_points,
                          occluded, fr.boxes["Car"], fr.boxes["Van"])
    truth.follower[:, 2] = np.arctan2(np.sin(truth.follower[:, 2]), np.cos(truth.follower[:, 2]))
    truth.leader[:, 2] = np.arctan2(np.sin(truth.leader[:, 2]), np.cos(truth.leader[:, 2]))
    np.savez(root / "sequence.npz", **{k: getattr(truth, k) for k in SequenceTruth.__dataclass_fields__})
    meta = {"name": name or cfg.path, "seed": int(seed), "config": _jsonable(asdict(cfg)),
            "occlusion_spans": truth.occlusion_spans, "ego_error": ego.error_summary(),
            "imu_errors": {"gyro_bias_deg_h": float(np.rad2deg(ego.errors.gyro_bias) * 3600),
                           "gyro_scale_ppm": float(ego.errors.gyro_scale * 1e6),
                           "accel_bias_mg": (ego.errors.accel_bias / 9.80665 * 1e3).tolist()}}
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    (root / "ImageSets" / "val.txt").write_text("".join(f"{f}\n" for f in ids))
    (root / "sequence.json").write_text(json.dumps(meta, indent=2) + "\n")
    return load_sequence(root)


@dataclass
class _Frames:
    """What the ray caster saw of the leader in each frame, and every Car and Van box."""

    leader_box: np.ndarray          # (T, 7) in the follower's frame
    occluded_fraction: np.ndarray   # (T,) share of the rays toward the leader that something nearer blocks
    leader_points: np.ndarray       # (T,) int64, points on the leader
    boxes: dict[str, np.ndarray]    # "Car" / "Van": (N, 8) rows of (frame, box)


def _write_frames(root: Path, ids: Sequence[str], actors: list[Actor], static: Any, follower: np.ndarray,
                  sensor: Any, seed: int) -> _Frames:
    """Cast and write frame ``i`` of the drive as ``training/{velodyne,label_2,calib}/ids[i]``."""
    for d in ("velodyne", "label_2", "calib"):
        (root / "training" / d).mkdir(parents=True, exist_ok=True)
    calib = kitti_calib()
    calib_text = calib.to_text()
    T = len(ids)
    leader_box, occ, npts = np.full((T, 7), np.nan), np.full(T, np.nan), np.zeros(T, dtype=np.int64)
    rows: dict[str, list[np.ndarray]] = {"Car": [], "Van": []}
    for i in range(T):  # frames are sequential in time; each is one vectorized cast
        scene, index = frame_scene(actors, static, follower[i], i, sensor.mount_height, sensor.max_range)
        scan = cast(scene, sensor, np.random.default_rng([seed, 1000 + i]))
        li = index["leader"]
        leader_box[i] = scene.objects[li].box
        occ[i] = scan.occluded_fraction[li]
        npts[i] = int((scan.hit == li).sum())
        for o in scene.objects:
            if o.cls in rows:
                rows[o.cls].append(np.concatenate([[i], o.box]))
        labels, _ = label_objects_indexed(scene, scan, calib, IMAGE_SIZE)
        write_points(root / "training" / "velodyne" / f"{ids[i]}.bin", scan.points)
        write_label(root / "training" / "label_2" / f"{ids[i]}.txt", labels)
        (root / "training" / "calib" / f"{ids[i]}.txt").write_text(calib_text)
    return _Frames(leader_box, occ, npts, {k: np.array(v).reshape(-1, 8) for k, v in rows.items()})


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def load_sequence(root: str | Path) -> SequenceRoot:
    """Read a sequence written by :func:`build_sequence`."""
    root = Path(root)
    meta_path = root / "sequence.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{meta_path}: not a pose-study sequence (no sequence.json)")
    meta = json.loads(meta_path.read_text())
    with np.load(root / "sequence.npz") as z:
        truth = SequenceTruth(**{k: z[k] for k in SequenceTruth.__dataclass_fields__})
    ids = (root / "ImageSets" / "val.txt").read_text().split()
    return SequenceRoot(root, meta["name"], ids, truth, meta)


SEQUENCE_VERSION = 2
"""Bumped whenever the simulation of a sequence changes, so stale caches are never reused
(2: each cloud listed top beam first, as KITTI's files; 1 listed it bottom beam first)."""


def config_key(cfg: SequenceConfig, seed: int) -> str:
    """A short stable digest of (config, seed, version): the cache folder name of a sequence."""
    text = json.dumps({"cfg": _jsonable(asdict(cfg)), "seed": int(seed), "version": SEQUENCE_VERSION},
                      sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def ensure_sequence(cfg: SequenceConfig, seed: int, cache_dir: str | Path, name: str | None = None) -> SequenceRoot:
    """The sequence for (cfg, seed) from ``cache_dir``, simulated once (into a temporary folder
    renamed into place, so an interrupted run never leaves half a sequence)."""
    name = name or cfg.path
    root = Path(cache_dir) / f"{name}_n{cfg.num_frames}_s{seed}_{config_key(cfg, seed)}"
    if (root / "sequence.json").is_file():
        return load_sequence(root)
    tmp = root.parent / f".{root.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    try:
        build_sequence(cfg, seed, tmp, name)
        try:
            os.rename(tmp, root)
        except OSError:
            if not (root / "sequence.json").is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return load_sequence(root)


# --------------------------------------------------------------------------- training set

def _training_frame(index: int, seed: int, sensor_name: str, leader_size: Sequence[float],
                    beam_order: str = "top_first"):
    """One independent training frame: scene, scan and labels (deterministic in (seed, index))."""
    rng = np.random.default_rng([int(seed), int(index)])
    sensor = get_sensor(sensor_name)
    mount = sensor.mount_height
    kappa = 0.0 if rng.random() < 0.4 else float(rng.uniform(-1, 1)) / float(rng.uniform(15.0, 60.0))
    path = integrate_path("train", np.full(int(150 / 0.01) + 1, kappa), 0.01)
    s_f = 20.0
    gap = float(rng.uniform(3.0, 22.0))
    follower = path.pose(np.array(s_f))
    lead = path_point(path, s_f + gap, float(rng.normal(0, 0.3)), float(rng.normal(0, np.deg2rad(3))))
    actors = [Actor(S.car(at_origin_box(leader_size, mount), rng, cls="Car"), lead[None], "leader")]
    if rng.random() < 0.35:     # something crossing between them, somewhere on its way
        sc = s_f + float(rng.uniform(0.3, 0.7)) * gap
        kind = rng.choice(["Van", "Car", "Pedestrian"])
        size = {"Van": VAN_SIZE, "Car": (3.9, 1.63, 1.53), "Pedestrian": (0.84, 0.66, 1.76)}[str(kind)]
        if gap - 2.5 > size[1]:
            pose = path_point(path, sc, float(rng.uniform(-6, 6)), np.pi / 2 * rng.choice([-1, 1]))
            build = S.pedestrian if kind == "Pedestrian" else (lambda b, r, k=str(kind): S.car(b, r, cls=k))
            actors.append(Actor(build(at_origin_box(size, mount), rng), pose[None], "occluder"))
    if rng.random() < 0.5:
        pose = path_point(path, s_f + float(rng.uniform(-5, 40)), 3.5, np.pi)
        actors.append(Actor(S.car(at_origin_box((3.9, 1.63, 1.5), mount), rng), pose[None], "oncoming"))
    static = static_clutter(path, rng, (5.0, 140.0), mount, float(rng.uniform(0.5, 1.5)))
    scene, _ = frame_scene(actors, static, follower, 0, mount, sensor.max_range)
    scan = cast(scene, sensor, rng, beam_order)
    labels, _ = label_objects_indexed(scene, scan, kitti_calib(), IMAGE_SIZE)
    return scene, scan, labels


def generate_training_set(out_dir: str | Path, num_frames: int = 300, seed: int = 0, sensor: str = "ugv32",
                          val_fraction: float = 0.25, leader_size: Sequence[float] = LEADER_SIZE,
                          workers: int | None = None, progress: bool = True,
                          beam_order: str = "top_first") -> dict[str, Any]:
    """Write a KITTI root of ``num_frames`` independent leader-follower frames (the layout of
    :func:`bench.synth.generate`: training/{velodyne,label_2,calib}, ImageSets/{train,val,trainval}.txt,
    plus ``ugv_leader_meta.json``). Frame i depends on (seed, i) only. ``workers`` is accepted for
    the data layer's call signature; frames are simulated in this process (~30 ms each).
    ``beam_order``: the order of each cloud's points (:func:`bench.synth.raycast.cast`)."""
    root = Path(out_dir)
    for d in ("velodyne", "label_2", "calib"):
        (root / "training" / d).mkdir(parents=True, exist_ok=True)
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    calib_text = kitti_calib().to_text()
    counts: dict[str, int] = {}
    points = 0
    for i in progress_bar(range(num_frames), desc="ugv_leader", unit="frame", disable=not progress):
        _, scan, labels = _training_frame(i, seed, sensor, leader_size, beam_order)
        fid = f"{i:06d}"
        write_points(root / "training" / "velodyne" / f"{fid}.bin", scan.points)
        write_label(root / "training" / "label_2" / f"{fid}.txt", labels)
        (root / "training" / "calib" / f"{fid}.txt").write_text(calib_text)
        points += len(scan.points)
        for n in labels.name:
            counts[str(n)] = counts.get(str(n), 0) + 1
    train, val = split_frames(num_frames, val_fraction, seed)
    for split, ids in (("train", train), ("val", val), ("trainval", list(range(num_frames)))):
        (root / "ImageSets" / f"{split}.txt").write_text("".join(f"{i:06d}\n" for i in ids))
    summary = {"frames": num_frames, "sensor": sensor, "seed": int(seed), "beam_order": beam_order,
               "leader_size": list(leader_size),
               "points_per_frame": points / max(num_frames, 1), "labels": counts}
    (root / "ugv_leader_meta.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
