"""GT-database sampling ("copy-paste" augmentation of SECOND and PointPillars).

Built once per dataset root from one split (the train split): for every labelled object with a
3D box (all classes but DontCare) the LiDAR points inside its box are saved, relative to the box
centre. At train time :class:`GTSampler` pastes objects of the evaluated classes into a frame, at
the BEV position they were recorded: ``sample_counts[c]`` candidates of each class (OpenPCDet's
``LIMIT_WHOLE_SCENE: False``) or, with ``limit_whole_scene``, as many as bring the frame up to
``sample_counts[c]`` boxes of that class. Candidates that would collide with a box already there
(exact rotated BEV overlap against every existing 3D box, neighbour classes such as Van
included, and against each other) or would cover a DontCare region of the image are skipped.
With a road plane for the target frame (``use_road_plane``, OpenPCDet's ``USE_ROAD_PLANE``),
each pasted box and its points are moved along z so that its bottom sits on that plane
(:func:`bench.data.road_plane.put_boxes_on_plane`); without one a box keeps the height of the
frame it came from. The frame's own points inside the pasted boxes are removed.

On disk (``root/gt_database/<split>_<velodyne_dir>/``, written to a temp folder then renamed):

* ``points.npy``: (P, C) float32, every object's points, x, y, z relative to its box centre;
* ``index.npz``: per object (K rows) ``name``, ``frame_id``, ``box`` (K, 7) LiDAR box,
  ``difficulty``, ``num_points``, ``offset`` (first row in ``points.npy``).
"""
from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path
from typing import Mapping, NamedTuple, Sequence

import numpy as np
import torch
from torch import Tensor

from bench.data import kitti
from bench.data.default import file_lock
from bench.data.road_plane import put_boxes_on_plane
from bench.geometry.boxes import points_in_boxes
from bench.geometry.calib import Calib, boxes_to_image
from bench.geometry.iou import bev_iou, image_iou

DB_FOLDER = "gt_database"


def database_dir(root: str | os.PathLike, split: str = "train", velodyne_dir: str = "velodyne",
                 db_root: str | os.PathLike | None = None) -> Path:
    """Where the database of ``split`` read from ``velodyne_dir`` lives: under
    ``db_root`` (default ``root/gt_database``)."""
    base = Path(db_root) if db_root is not None else Path(root) / DB_FOLDER
    return base / f"{split}_{velodyne_dir}"


def _frame_objects(root: Path, split: str, frame_id: str, velodyne_dir: str, num_features: int):
    """One frame's finite points (N, C) and its objects with 3D boxes, as numpy arrays."""
    paths = kitti.frame_paths(root, split, frame_id, velodyne_dir)
    pts = kitti.read_points(paths["points"], num_features)
    pts = pts[np.isfinite(pts).all(axis=1)]
    objs = kitti.read_label(paths["label"])
    objs = kitti.select(objs, objs.name != "DontCare")
    boxes = kitti.lidar_boxes(objs, kitti.read_calib(paths["calib"]))
    return pts, objs, boxes


def build_gt_database(root: str | os.PathLike, split: str = "train", velodyne_dir: str = "velodyne",
                      num_features: int = kitti.POINT_FEATURES, rebuild: bool = False,
                      db_root: str | os.PathLike | None = None) -> Path:
    """Build (once) the GT database of ``split``; returns its folder (see :func:`database_dir`).

    An existing database is reused unless ``rebuild``; parallel runs build it once (a file
    lock). The loop is over frames only; the points of all boxes of a frame are gathered at once
    (``points_in_boxes``).

    Raises:
        PermissionError: naming the folder, when the dataset root is read-only (pass ``db_root``).
    """
    root = Path(root)
    out = database_dir(root, split, velodyne_dir, db_root)
    if (out / "index.npz").is_file() and not rebuild:
        return out
    lock_path = out.parent / f".{out.name}.lock"
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        lock_path.touch()
    except PermissionError as err:
        raise PermissionError(f"cannot write the GT database to {out.parent} ({err.strerror}); "
                              f"set gt_sampling.db_root to a writable folder") from None
    with file_lock(lock_path):
        if rebuild or not (out / "index.npz").is_file():   # another process may have built it meanwhile
            _build(root, split, velodyne_dir, num_features, out)
    return out


def _build(root: Path, split: str, velodyne_dir: str, num_features: int, out: Path) -> None:
    """Gather every labelled object's points of ``split`` and write the database to ``out``."""
    chunks, names, frames, boxes_all, diffs, counts = [], [], [], [], [], []
    for frame_id in kitti.read_split(root, split):
        pts, objs, boxes = _frame_objects(root, split, frame_id, velodyne_dir, num_features)
        if len(objs) == 0:
            continue
        tp = torch.from_numpy(pts)
        point_idx, box_idx = points_in_boxes(tp, boxes).nonzero(as_tuple=True)
        order = torch.argsort(box_idx, stable=True)
        point_idx, box_idx = point_idx[order], box_idx[order]
        rel = tp[point_idx].clone()
        rel[:, :3] -= boxes[box_idx, :3]
        chunks.append(rel.numpy())
        counts.append(torch.bincount(box_idx, minlength=len(objs)).numpy())
        names.append(objs.name)
        frames.append(np.full(len(objs), frame_id))
        boxes_all.append(boxes.numpy())
        diffs.append(kitti.difficulty_levels(objs))
    num_points = np.concatenate(counts) if counts else np.zeros(0, np.int64)
    index = {
        "name": np.concatenate(names) if names else np.zeros(0, "<U16"),
        "frame_id": np.concatenate(frames) if frames else np.zeros(0, "<U16"),
        "box": np.concatenate(boxes_all).astype(np.float32) if boxes_all else np.zeros((0, 7), np.float32),
        "difficulty": np.concatenate(diffs) if diffs else np.zeros(0, np.int64),
        "num_points": num_points.astype(np.int64),
        "offset": (np.cumsum(num_points) - num_points).astype(np.int64),
    }
    points = np.concatenate(chunks).astype(np.float32) if chunks else np.zeros((0, num_features), np.float32)
    _write_atomically(out, points, index)


def _write_atomically(out: Path, points: np.ndarray, index: dict[str, np.ndarray]) -> None:
    """Write the database into a sibling temp folder, then rename it into place, so a reader
    sees a whole database or none."""
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
        np.save(tmp / "points.npy", points)
        np.savez(tmp / "index.npz", **index)
        if out.exists():          # a rebuild, or another process finished first
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


class Pasted(NamedTuple):
    """A frame after GT sampling (LiDAR frame)."""

    points: Tensor      # (N', C)
    boxes: Tensor       # (M', 7)
    labels: Tensor      # (M',) int64
    difficulty: Tensor  # (M',) int64
    num_pasted: int


class GTSampler:
    """Pastes database objects into training frames.

    Args:
        root: the dataset root (the database is built there on first use).
        class_names: the evaluated classes; labels index them.
        sample_counts: per class, the number of boxes of that class to reach in a frame.
        min_points: per class, objects with fewer points are never sampled (OpenPCDet: 5).
        ignore_difficulty: difficulties never sampled (OpenPCDet drops -1).
        db_split: the split the database is built from.
        velodyne_dir, num_features: as for the dataset.
        db_root: where databases are kept (default ``root/gt_database``; set it for a read-only root).
        dontcare_max_overlap: a pasted box whose image box overlaps a DontCare region by more
            than this fraction of its own area is rejected (0: any overlap rejects).
        limit_whole_scene: draw only as many candidates as bring a class up to its count
            (OpenPCDet's base ``kitti_dataset.yaml``); False draws the full count every frame
            (its ``pointpillar.yaml``).
        use_road_plane: True: set pasted boxes on the target frame's road plane, which every
            frame must have (``training/planes/``); "auto": when the root has a planes folder;
            False: never. The dataset reads the planes and checks they exist.
    """

    def __init__(self, root: str | os.PathLike, class_names: Sequence[str], sample_counts: Mapping[str, int],
                 min_points: Mapping[str, int] | None = None, ignore_difficulty: Sequence[int] = (-1,),
                 db_split: str = "train", velodyne_dir: str = "velodyne",
                 num_features: int = kitti.POINT_FEATURES, dontcare_max_overlap: float = 0.0,
                 db_root: str | os.PathLike | None = None, limit_whole_scene: bool = True,
                 use_road_plane: bool | str = "auto") -> None:
        unknown = set(sample_counts) - set(class_names)
        if unknown:
            raise ValueError(f"GTSampler: sample_counts names classes {sorted(unknown)} not in {list(class_names)}")
        if use_road_plane not in (True, False, "auto"):
            raise ValueError(f"GTSampler: use_road_plane must be true, false or 'auto', got {use_road_plane!r}")
        self.class_names = list(class_names)
        self.sample_counts = {c: int(sample_counts.get(c, 0)) for c in self.class_names}
        self.limit_whole_scene = bool(limit_whole_scene)
        self.use_road_plane = use_road_plane
        self.dontcare_max_overlap = float(dontcare_max_overlap)
        self.db_dir = build_gt_database(root, db_split, velodyne_dir, num_features, db_root=db_root)
        index = np.load(self.db_dir / "index.npz")
        self.index = {k: index[k] for k in index.files}
        self.points = np.load(self.db_dir / "points.npy", mmap_mode="r")
        mins = min_points or {}
        ok = ~np.isin(self.index["difficulty"], list(ignore_difficulty))
        self.pools: dict[str, np.ndarray] = {}
        for c in self.class_names:
            need = int(mins.get(c, 0))
            self.pools[c] = np.flatnonzero(ok & (self.index["name"] == c) & (self.index["num_points"] >= need))

    def __repr__(self) -> str:
        sizes = {c: len(p) for c, p in self.pools.items()}
        return (f"GTSampler(db={self.db_dir}, sample_counts={self.sample_counts}, "
                f"limit_whole_scene={self.limit_whole_scene}, use_road_plane={self.use_road_plane}, "
                f"pool_sizes={sizes})")

    def __call__(self, points: Tensor, boxes: Tensor, labels: Tensor, difficulty: Tensor, obstacles: Tensor,
                 rng: np.random.Generator, calib: Calib | None = None,
                 dontcare: Tensor | None = None, road_plane: np.ndarray | None = None) -> Pasted:
        """Paste objects into one frame.

        Args:
            points: (N, C) frame points; boxes (M, 7), labels (M,), difficulty (M,): its targets.
            obstacles: (K, 7) every 3D box of the frame (targets and neighbour classes alike),
                which pasted boxes must not overlap in BEV.
            rng: the sample's generator.
            calib, dontcare: the frame's calibration and DontCare image regions (D, 4); when
                both are given, pasted boxes in front of the camera must not cover a region.
            road_plane: (4,) the frame's road plane (rectified camera frame, see
                :mod:`bench.data.road_plane`); with ``calib``, pasted boxes are set on it.
        Raises:
            ValueError: a road plane without a calibration to place it in.
        """
        if road_plane is not None and calib is None:
            raise ValueError("GTSampler: a road plane needs the frame's calib to set boxes on it")
        taken = obstacles.float()
        new_idx: list[np.ndarray] = []
        new_boxes: list[Tensor] = []
        for ci, c in enumerate(self.class_names):
            want = self.sample_counts[c] - (int((labels == ci).sum()) if self.limit_whole_scene else 0)
            pool = self.pools[c]
            if want <= 0 or len(pool) == 0:
                continue
            cand = rng.choice(pool, size=min(want, len(pool)), replace=False)
            cand_boxes = torch.from_numpy(self.index["box"][cand])
            if road_plane is not None:      # before the DontCare test, which projects the final box
                cand_boxes = put_boxes_on_plane(cand_boxes, road_plane, calib)[0]
            keep = self._free(cand_boxes, taken, calib, dontcare)
            new_idx.append(cand[keep.numpy()])
            new_boxes.append(cand_boxes[keep])
            taken = torch.cat([taken, cand_boxes[keep]])
        chosen = np.concatenate(new_idx) if new_idx else np.zeros(0, np.int64)
        if len(chosen) == 0:
            return Pasted(points, boxes, labels, difficulty, 0)
        return self._paste(points, boxes, labels, difficulty, chosen, torch.cat(new_boxes))

    def _free(self, cand: Tensor, taken: Tensor, calib: Calib | None, dontcare: Tensor | None) -> Tensor:
        """(K,) bool: candidates overlapping neither ``taken`` nor an earlier candidate (nor a
        DontCare region). Rejecting against every earlier candidate, kept or not, keeps this
        vectorized; it is slightly more conservative than a greedy pass."""
        free = torch.ones(len(cand), dtype=torch.bool)
        if len(taken):
            free &= bev_iou(cand, taken).amax(dim=1) <= 0
        if len(cand) > 1:
            mutual = torch.triu(bev_iou(cand, cand) > 0, diagonal=1)   # (i, j): j > i overlaps i
            free &= ~mutual.any(dim=0)
        if calib is not None and dontcare is not None and len(dontcare):
            depth = calib.lidar_to_rect(cand[:, :3].double())[:, 2]
            img = boxes_to_image(cand.double(), calib, image_size=None)
            cover = image_iou(img, dontcare.double(), criterion=0).amax(dim=1)
            free &= ~((depth > 0) & (cover > self.dontcare_max_overlap))
        return free

    def _paste(self, points: Tensor, boxes: Tensor, labels: Tensor, difficulty: Tensor, chosen: np.ndarray,
               new_boxes: Tensor) -> Pasted:
        """Put the database objects ``chosen`` (K,) into the frame as ``new_boxes`` (K, 7): their
        points follow their boxes (stored relative to the recorded centre)."""
        inside = points_in_boxes(points, new_boxes).any(dim=1)
        counts = self.index["num_points"][chosen]
        starts = self.index["offset"][chosen]
        # All chosen objects' rows in one gather: row r of object k is starts[k] + r.
        rows = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        obj_pts = torch.from_numpy(np.asarray(self.points[rows]))
        obj_pts = obj_pts.to(points.dtype).clone()
        obj_pts[:, :3] += torch.repeat_interleave(new_boxes[:, :3], torch.from_numpy(counts), dim=0).to(points.dtype)
        lookup = {n: i for i, n in enumerate(self.class_names)}
        new_labels = torch.tensor([lookup[n] for n in self.index["name"][chosen]], dtype=torch.int64)
        new_diff = torch.from_numpy(self.index["difficulty"][chosen]).to(torch.int64)
        return Pasted(torch.cat([points[~inside], obj_pts]), torch.cat([boxes, new_boxes.to(boxes.dtype)]),
                      torch.cat([labels, new_labels]), torch.cat([difficulty, new_diff]), len(chosen))
