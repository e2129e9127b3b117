"""The training/evaluation dataset over a KITTI-format root.

``KittiDataset(root, split, ...)[i]`` is a :class:`bench.data.types.Sample`: the frame's points
(N, 4) float32 and its boxes of the evaluated classes (M, 7) in the LiDAR frame, labels indexing
``class_names`` and devkit difficulties, after (when training) GT sampling and global
flip / rotation / scaling and (``shuffle_points``) a random permutation of the points, then
cropped to ``point_cloud_range``.

Why shuffle here: the voxelizer keeps the *first* points of a crowded pillar (as spconv's
``PointToVoxel``), so a per-frame shuffle makes that a uniform random subset at train time - as
OpenPCDet's ``shuffle_points`` does. Drawn from the sample's own generator, it depends on
(seed, epoch, frame) alone, never on how frames are batched or split over DDP ranks.

Cropping: points are kept when ``min <= p < max`` on x, y and z (half-open, so a voxelizer never
sees a point on the far edge); boxes are kept when their BEV centre lies in the x-y range.

Bad input:

* a split file naming a frame whose point cloud, calib or label file is missing raises at
  construction, naming the split file, the line and the missing file; so does a frame without a
  road plane when GT sampling sets boxes on road planes (``gt_sampling.use_road_plane``);
* a malformed ``.bin``, label or calib raises when read (naming the file and line);
* non-finite points (NaN / inf in any column) are dropped and counted; a cloud left empty (or
  empty on disk) is still a valid sample with 0 points, and is counted. :attr:`KittiDataset.skipped`
  reports both counts. The counters are per frame (reading a frame twice does not count twice)
  and live in shared memory, so they are right with DataLoader worker processes too.

Randomness: with ``seed=None`` (default) each sample's generator is seeded from torch's RNG,
which a DataLoader seeds per worker from its base seed (``torch.manual_seed`` or the loader's
``generator``), so a run is reproducible and every epoch draws afresh. With an integer ``seed``,
sample i of epoch e always gets the same augmentation (``set_epoch(e)``), whatever the workers.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from hydra.utils import instantiate
from torch import Tensor
from torch.utils.data import Dataset

from bench.data import kitti
from bench.data.augment import GlobalAugment
from bench.data.default import ensure_dataset
from bench.data.gt_database import GTSampler
from bench.data.painting import PAINTED_FEATURES, check_ground_truth_painted, ensure_painted
from bench.data.road_plane import PLANES_DIR, read_plane
from bench.data.types import CLASS_NAMES, Batch, KittiObjects, Sample
from bench.geometry.calib import Calib


class KittiDataset(Dataset):
    """Frames of one split of a KITTI-format root.

    Args:
        root: the dataset root (ImageSets/, training/, testing/).
        split: 'train', 'val', 'test' (reads testing/, no labels) or any ImageSets/<split>.txt.
        class_names: the evaluated classes; labels index this list.
        point_cloud_range: (x_min, y_min, z_min, x_max, y_max, z_max) metres, LiDAR frame.
        velodyne_dir: 'velodyne' or 'velodyne_reduced' (the camera-FOV crop).
        augment: a :class:`GlobalAugment` (or a mapping of its arguments), applied when given.
        gt_sampling: a :class:`GTSampler`, a factory (a Hydra ``_partial_``) called as
            ``f(root=..., class_names=..., velodyne_dir=...)``, or a mapping of its arguments.
        num_features: float32 values per point in the .bin files.
        seed: see the module docstring.
        fov_only: keep only points that project into the frame's image (OpenPCDet's KITTI
            ``FOV_POINTS_ONLY``: labels exist only in the camera's view, so points outside it
            would teach unlabelled objects as background). Applied before augmentation.
        shuffle_points: permute each sample's points at random (training; see the module doc).
        point_labels: serve each point's class (segmentation training): the clouds must be
            painted with the ground truth (``num_features`` 8: x, y, z, r + one-hot, e.g.
            ``velodyne_painted_gt``); a sample's ``points`` are then the first 4 columns and its
            ``point_labels`` the one-hot's argmax. The one-hot columns travel through GT sampling
            (the database is cut from the painted clouds), augmentation, shuffling and cropping
            with their points, so every point keeps its own label.
    """

    def __init__(self, root: str | os.PathLike, split: str, class_names: Sequence[str] = CLASS_NAMES,
                 point_cloud_range: Sequence[float] = (0, -39.68, -3, 69.12, 39.68, 1),
                 velodyne_dir: str = "velodyne", augment: GlobalAugment | Mapping[str, Any] | None = None,
                 gt_sampling: GTSampler | Callable[..., GTSampler] | Mapping[str, Any] | None = None,
                 num_features: int = kitti.POINT_FEATURES, seed: int | None = None,
                 fov_only: bool = False, shuffle_points: bool = False, point_labels: bool = False) -> None:
        if point_labels and num_features != PAINTED_FEATURES:
            raise ValueError(f"point_labels=True reads each point's class from painted clouds "
                             f"({PAINTED_FEATURES} columns), but num_features={num_features} ({root}, "
                             f"velodyne_dir={velodyne_dir}); use a ground-truth painted dataset "
                             f"(dataset=synth_painted_gt, synth_tiny_painted_gt)")
        self.point_labels = bool(point_labels)
        self.root = Path(root)
        self.split = split
        self.class_names = list(class_names)
        self.point_cloud_range = tuple(float(v) for v in point_cloud_range)
        if len(self.point_cloud_range) != 6:
            raise ValueError(f"point_cloud_range must have 6 values, got {list(point_cloud_range)}")
        self.velodyne_dir = velodyne_dir
        self.num_features = num_features
        self.fov_only = bool(fov_only)
        self.has_labels = split != "test"
        self.frame_ids = self._checked_frame_ids()
        self.augment = GlobalAugment(**augment) if isinstance(augment, Mapping) else augment
        self.gt_sampling = self._make_sampler(gt_sampling)
        self.road_planes = self._check_road_planes()
        self.shuffle_points = bool(shuffle_points)
        self.seed = seed
        self.epoch = 0
        n = len(self.frame_ids)
        # Per-frame counters in shared memory: idempotent across epochs, visible across workers.
        self._nonfinite = torch.zeros(n, dtype=torch.int64).share_memory_()
        self._empty = torch.zeros(n, dtype=torch.bool).share_memory_()

    # ------------------------------------------------------------------ construction helpers

    def _checked_frame_ids(self) -> list[str]:
        split_file = self.root / "ImageSets" / f"{self.split}.txt"
        ids = kitti.read_split(self.root, self.split)
        base = self.root / kitti.split_folder(self.split)
        folders = {"points": (self.velodyne_dir, ".bin"), "calib": ("calib", ".txt")}
        if self.has_labels:
            folders["label"] = ("label_2", ".txt")
        # One listdir per folder instead of a stat per file: fast for the 7,481 KITTI frames.
        present = {k: set(os.listdir(base / d)) if (base / d).is_dir() else set() for k, (d, _) in folders.items()}
        linenos = [i for i, line in enumerate(split_file.read_text().splitlines(), start=1) if line.strip()]
        for frame_id, lineno in zip(ids, linenos):
            for key, (d, ext) in folders.items():
                if frame_id + ext not in present[key]:
                    raise FileNotFoundError(f"{split_file}:{lineno}: frame {frame_id!r} has no "
                                            f"{base / d / (frame_id + ext)}")
        return ids

    def _check_road_planes(self) -> bool:
        """Whether GT sampling sets pasted boxes on each frame's road plane; when it does, every
        frame of the split must have its planes file (one listdir)."""
        want = getattr(self.gt_sampling, "use_road_plane", False)
        folder = self.root / kitti.split_folder(self.split) / PLANES_DIR
        if not want or not self.has_labels or (want == "auto" and not folder.is_dir()):
            return False
        if not folder.is_dir():
            raise FileNotFoundError(f"gt_sampling.use_road_plane=true but {folder} does not exist; a simulated root "
                                    f"made before the simulator wrote road planes must be regenerated (delete it), "
                                    f"or set gt_sampling.use_road_plane=auto|false")
        present = set(os.listdir(folder))
        split_file = self.root / "ImageSets" / f"{self.split}.txt"
        missing = [f for f in self.frame_ids if f + ".txt" not in present]
        if missing:
            raise FileNotFoundError(f"{split_file}: {len(missing)} of {len(self.frame_ids)} frames have no road plane "
                                    f"in {folder}, e.g. {folder / (missing[0] + '.txt')}; "
                                    f"set gt_sampling.use_road_plane=false to paste without planes")
        return True

    def road_plane(self, i: int) -> np.ndarray:
        """Frame i's road plane (4,) in the rectified camera frame (see :mod:`bench.data.road_plane`)."""
        return read_plane(self.paths(i)["plane"])

    def _make_sampler(self, gt_sampling: Any) -> GTSampler | None:
        if gt_sampling is None or isinstance(gt_sampling, GTSampler):
            return gt_sampling
        kwargs = dict(root=self.root, class_names=self.class_names, velodyne_dir=self.velodyne_dir,
                      num_features=self.num_features)
        if isinstance(gt_sampling, Mapping):
            return GTSampler(**{**kwargs, **gt_sampling})
        return gt_sampling(**kwargs)

    # ------------------------------------------------------------------ public API

    def __len__(self) -> int:
        return len(self.frame_ids)

    def set_epoch(self, epoch: int) -> None:
        """The epoch the next samples belong to (used only with an integer ``seed``)."""
        self.epoch = int(epoch)

    @property
    def skipped(self) -> dict[str, int]:
        """Counted skips so far: ``nonfinite_points`` (points dropped), ``frames_with_nonfinite``,
        ``empty_frames`` (frames with 0 points after dropping)."""
        return {"nonfinite_points": int(self._nonfinite.sum()),
                "frames_with_nonfinite": int((self._nonfinite > 0).sum()),
                "empty_frames": int(self._empty.sum())}

    def paths(self, i: int) -> dict[str, Path]:
        return kitti.frame_paths(self.root, self.split, self.frame_ids[i], self.velodyne_dir)

    def ground_truth(self, i: int) -> KittiObjects:
        """Frame i's full label file (DontCare and neighbour classes included); empty for 'test'."""
        if not self.has_labels:
            return kitti.empty_objects()
        return kitti.read_label(self.paths(i)["label"])

    def calib(self, i: int) -> Calib:
        return kitti.read_calib(self.paths(i)["calib"])

    def image_size(self, i: int) -> tuple[int, int]:
        """(width, height) of frame i's image_2 PNG, or KITTI's usual 1242 x 375 without one."""
        return kitti.read_image_size(self.paths(i)["image"])

    def points(self, i: int) -> Tensor:
        """Frame i's finite points (N, C) float32, uncropped; counts what it drops."""
        raw = kitti.read_points(self.paths(i)["points"], self.num_features)
        dropped = 0
        if not np.isfinite(raw).all():   # one flat pass; the per-row check only for bad clouds
            finite = np.isfinite(raw).all(axis=1)
            dropped = int(len(raw) - finite.sum())
            raw = raw[finite]
        self._nonfinite[i] = dropped
        self._empty[i] = len(raw) == 0
        return torch.from_numpy(np.ascontiguousarray(raw))

    def rng(self, i: int) -> np.random.Generator:
        """Sample i's generator (see the module docstring)."""
        if self.seed is None:
            return np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item()))
        return np.random.default_rng([self.seed, self.epoch, i])

    def __getitem__(self, i: int) -> Sample:
        if not 0 <= i < len(self.frame_ids):
            raise IndexError(f"frame index {i} out of range for {len(self.frame_ids)} frames")
        points = self.points(i)
        calib = self.calib(i)
        if self.fov_only:
            points = points[kitti.fov_mask(points, calib, self.image_size(i))]
        objs = self.ground_truth(i)
        boxes, labels = kitti.kitti_to_lidar(objs, calib, self.class_names)
        difficulty = torch.from_numpy(kitti.difficulty_levels(objs)[np.isin(objs.name, self.class_names)])
        if self.augment is not None or self.gt_sampling is not None or self.shuffle_points:
            points, boxes, labels, difficulty = self._augment(i, objs, calib, points, boxes, labels, difficulty)
        points, (boxes, labels, difficulty) = self.crop(points, boxes, labels, difficulty)
        point_labels = None
        if self.point_labels:
            point_labels = points[:, kitti.POINT_FEATURES:].argmax(1)
            points = points[:, : kitti.POINT_FEATURES]
        return Sample(self.frame_ids[i], points.contiguous(), boxes.float().contiguous(), labels, difficulty,
                      point_labels)

    def _augment(self, i: int, objs: KittiObjects, calib: Calib, points: Tensor, boxes: Tensor, labels: Tensor,
                 difficulty: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """GT sampling (against every 3D box of the frame and its DontCare regions), the global
        transforms, then the point shuffle; one generator per sample drives all three."""
        rng = self.rng(i)
        if self.gt_sampling is not None and self.has_labels:
            real = objs.name != "DontCare"
            obstacles = kitti.lidar_boxes(kitti.select(objs, real), calib)
            dontcare = torch.from_numpy(objs.bbox[~real])
            plane = self.road_plane(i) if self.road_planes else None
            pasted = self.gt_sampling(points, boxes, labels, difficulty, obstacles, rng, calib, dontcare, plane)
            points, boxes, labels, difficulty = pasted.points, pasted.boxes, pasted.labels, pasted.difficulty
        if self.augment is not None:
            points, boxes = self.augment(points, boxes, rng)
        if self.shuffle_points:
            points = points[torch.from_numpy(rng.permutation(len(points)))]
        return points, boxes, labels, difficulty

    def crop(self, points: Tensor, boxes: Tensor, *per_box: Tensor) -> tuple[Tensor, tuple[Tensor, ...]]:
        """Points inside ``point_cloud_range`` (half-open) and boxes whose BEV centre is inside;
        ``per_box`` tensors (M, ...) are filtered with the boxes."""
        r = self.point_cloud_range
        # Column-wise comparisons and index_select: ~3x faster than a (N, 3) mask on 120k points.
        keep_p = _in_range(points, r, 3).nonzero().squeeze(1)
        keep_b = _in_range(boxes, r, 2)
        return points.index_select(0, keep_p), (boxes[keep_b], *(t[keep_b] for t in per_box))


def _in_range(rows: Tensor, r: tuple[float, ...], dims: int) -> Tensor:
    """(N,) bool: ``r[d] <= rows[:, d] < r[d + 3]`` for the first ``dims`` columns."""
    keep = (rows[:, 0] >= r[0]) & (rows[:, 0] < r[3])
    for d in range(1, dims):
        keep &= (rows[:, d] >= r[d]) & (rows[:, d] < r[d + 3])
    return keep


def collate(samples: Sequence[Sample]) -> Batch:
    """Batch samples, keeping each frame's variable-sized cloud and boxes as list entries."""
    return Batch(frame_ids=[s.frame_id for s in samples], points=[s.points for s in samples],
                 boxes=[s.boxes for s in samples], labels=[s.labels for s in samples],
                 difficulty=[s.difficulty for s in samples],
                 point_labels=[s.point_labels for s in samples if s.point_labels is not None])


def dataset_from_config(dataset_cfg: Any, split: str | None = None, training: bool = False,
                  seed: int | None = None, point_labels: bool = False) -> KittiDataset:
    """The dataset a config describes (generating the default synthetic data when needed).

    Args:
        dataset_cfg: the ``dataset`` node (see configs/dataset/*.yaml).
        split: the split to read; default ``train_split`` when training, else ``val_split``.
        training: apply ``dataset.augment`` and ``dataset.gt_sampling`` (Hydra ``_target_``
            nodes; null disables either) and ``dataset.shuffle_points`` (default true).
        point_labels: samples carry per-point classes (:class:`KittiDataset`); the dataset must
            be painted with ground-truth semantics, not with predictions (``paint.checkpoint``).
    """
    if point_labels:
        check_ground_truth_painted(dataset_cfg)
    # A ``paint`` block (configs/dataset/*painted*.yaml) reads clouds that carry semantic classes.
    root = ensure_painted(dataset_cfg) if dataset_cfg.get("paint") else ensure_dataset(dataset_cfg)
    split = split or (dataset_cfg.get("train_split", "train") if training else dataset_cfg.get("val_split", "val"))
    augment = gt_sampling = None
    if training:
        if dataset_cfg.get("augment") is not None:
            augment = instantiate(dataset_cfg.augment)
        if dataset_cfg.get("gt_sampling") is not None:
            gt_sampling = instantiate(dataset_cfg.gt_sampling)
    return KittiDataset(root, split, list(dataset_cfg.class_names), list(dataset_cfg.point_cloud_range),
                        velodyne_dir=dataset_cfg.get("velodyne_dir", "velodyne"), augment=augment,
                        gt_sampling=gt_sampling, num_features=dataset_cfg.get("num_features", kitti.POINT_FEATURES),
                        seed=seed, fov_only=dataset_cfg.get("fov_only", False),
                        shuffle_points=training and bool(dataset_cfg.get("shuffle_points", True)),
                        point_labels=point_labels)
