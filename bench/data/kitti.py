"""KITTI object-detection files: point clouds, labels, calibration and split lists.

A dataset root is laid out as KITTI's devkit expects::

    root/ImageSets/{train,val,test}.txt      one frame id per line
    root/training/{velodyne|velodyne_reduced, label_2, calib, image_2}/NNNNNN.{bin,txt,png}
    root/training/planes/NNNNNN.txt          road planes (optional; bench.data.road_plane)
    root/testing/{velodyne|velodyne_reduced, calib, image_2}/NNNNNN.{bin,txt,png}

The ``train`` and ``val`` splits read ``training/``; ``test`` reads ``testing/`` (no labels).

Label lines have 15 fields (ground truth) or 16 (predictions, with a score)::

    type truncated occluded alpha left top right bottom h w l x y z rotation_y [score]

in the rectified camera frame (see :mod:`bench.geometry.calib`). Every object is kept, DontCare
regions and the neighbour classes (Van, Person_sitting, Truck, Tram, Misc) included, because the
evaluation needs them; :func:`kitti_to_lidar` selects the evaluated classes.

Every parse error names the file and, where there is one, the line.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from bench.data.types import KittiObjects
from bench.geometry.calib import (
    Calib,
    CalibError,
    boxes_camera_to_lidar,
    boxes_lidar_to_camera,
    boxes_to_image,
    observation_angle,
    read_calib,
)
from bench.io_atomic import atomic_write_bytes, atomic_write_text
from models.types import Detections

__all__ = [
    "KittiFormatError", "CalibError", "read_points", "read_label", "read_calib", "write_label",
    "parse_label_text", "format_label_text", "difficulty_levels", "detections_to_kitti",
    "kitti_to_lidar", "lidar_boxes", "read_split", "split_folder", "frame_paths", "read_image_size", "fov_mask",
    "select", "empty_objects", "write_points",
    "DIFFICULTY_NAMES", "MIN_HEIGHT", "MAX_OCCLUSION", "MAX_TRUNCATION", "NEIGHBOUR_CLASSES",
]

POINT_FEATURES = 4
"""float32 values per point in a KITTI ``.bin``: x, y, z, reflectance."""

LABEL_FIELDS = 15
"""Fields of a ground-truth label line; prediction lines add a score (16)."""

LABEL_FIELD_NAMES = ("type", "truncated", "occluded", "alpha", "left", "top", "right", "bottom", "h", "w", "l",
                     "x", "y", "z", "rotation_y", "score")
"""The name of each field of a label line, for error messages (the 16th is a prediction's score)."""

# The devkit's difficulty definitions (cumulative: easy objects also count for moderate and hard).
DIFFICULTY_NAMES = ("easy", "moderate", "hard")
MIN_HEIGHT = (40.0, 25.0, 25.0)      # 2D box height in pixels, bottom - top
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.30, 0.50)

NEIGHBOUR_CLASSES = {"Car": ("Van",), "Pedestrian": ("Person_sitting",), "Cyclist": ()}
"""Classes the devkit treats as "don't care" (not false positives) when evaluating a class."""


class KittiFormatError(ValueError):
    """A KITTI file that cannot be read; the message names the file (and line)."""


# --------------------------------------------------------------------------- point clouds

def read_points(path: str | os.PathLike, num_features: int = POINT_FEATURES) -> np.ndarray:
    """Read a KITTI velodyne ``.bin``: little-endian float32 records of ``num_features`` values.

    Returns:
        (N, num_features) float32 array in the LiDAR frame (x, y, z, reflectance). Non-finite
        values are returned as stored; the dataset drops and counts them.
    Raises:
        KittiFormatError: the file size is not a multiple of ``4 * num_features`` bytes.
    """
    path = Path(path)
    record = 4 * num_features
    size = path.stat().st_size
    if size % record:
        raise KittiFormatError(f"{path}: size {size} bytes is not a multiple of {record} "
                               f"({num_features} float32 values per point)")
    return np.fromfile(path, dtype="<f4").reshape(-1, num_features)


def write_points(path: str | os.PathLike, points: np.ndarray) -> None:
    """Write (N, C) points as a KITTI ``.bin`` (float32), atomically."""
    atomic_write_bytes(path, np.ascontiguousarray(points, dtype="<f4").tobytes())


# --------------------------------------------------------------------------- labels

def empty_objects(with_score: bool = False) -> KittiObjects:
    """A :class:`KittiObjects` with no rows."""
    return KittiObjects(name=np.zeros(0, dtype="<U16"), truncated=np.zeros(0), occluded=np.zeros(0, np.int64),
                        alpha=np.zeros(0), bbox=np.zeros((0, 4)), dimensions=np.zeros((0, 3)),
                        location=np.zeros((0, 3)), rotation_y=np.zeros(0),
                        score=np.zeros(0) if with_score else None)


def parse_label_text(text: str, source: str = "<label>") -> KittiObjects:
    """Parse the text of a KITTI label file (15 or 16 fields a line; all lines alike).

    Args:
        text: the file's content. Blank lines are skipped.
        source: the file name used in error messages.
    Raises:
        KittiFormatError: naming ``source`` and the line, for a wrong field count, a non-number,
            a mix of 15- and 16-field lines, or an occlusion that is not an integer.
    """
    names: list[str] = []
    rows: list[list[float]] = []
    width = None
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) not in (LABEL_FIELDS, LABEL_FIELDS + 1):
            raise KittiFormatError(f"{source}:{lineno}: expected {LABEL_FIELDS} fields (16 with a score), "
                                   f"got {len(fields)}: {line[:80]!r}")
        if width is None:
            width = len(fields)
        elif len(fields) != width:
            raise KittiFormatError(f"{source}:{lineno}: {len(fields)} fields where earlier lines have {width}")
        try:
            values = [float(v) for v in fields[1:]]
        except ValueError:
            k = next(k for k, v in enumerate(fields[1:], start=1) if not _is_float(v))
            raise KittiFormatError(f"{source}:{lineno}: non-number {fields[k]!r} in field {k + 1} "
                                   f"({LABEL_FIELD_NAMES[k]})") from None
        if not all(np.isfinite(values)):
            k = next(k for k, v in enumerate(values, start=1) if not np.isfinite(v))
            raise KittiFormatError(f"{source}:{lineno}: non-finite value {fields[k]!r} in field {k + 1} "
                                   f"({LABEL_FIELD_NAMES[k]})")
        if values[1] != int(values[1]):
            raise KittiFormatError(f"{source}:{lineno}: occluded must be an integer, got {fields[2]!r}")
        # DontCare rows carry -1 -1 -1 by convention; any other object with a negative size is
        # a broken label that would silently change AP and the training targets.
        if min(values[7:10]) < 0 and fields[0].lower() != "dontcare":
            raise KittiFormatError(f"{source}:{lineno}: negative size (h, w, l) = {values[7:10]} for a "
                                   f"{fields[0]} (only DontCare rows may carry -1 sizes)")
        names.append(fields[0])
        rows.append(values)
    if not rows:
        return empty_objects(with_score=width == LABEL_FIELDS + 1)
    a = np.asarray(rows, dtype=np.float64)
    return KittiObjects(
        name=np.asarray(names), truncated=a[:, 0], occluded=a[:, 1].astype(np.int64), alpha=a[:, 2],
        bbox=a[:, 3:7], dimensions=a[:, 7:10], location=a[:, 10:13], rotation_y=a[:, 13],
        score=a[:, 14] if a.shape[1] == LABEL_FIELDS else None)


def _is_float(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def read_label(path: str | os.PathLike) -> KittiObjects:
    """Read a KITTI ``label_2`` file (ground truth, or predictions with a score column)."""
    path = Path(path)
    return parse_label_text(path.read_text(), source=str(path))


def format_label_text(objs: KittiObjects) -> str:
    """KITTI label text of ``objs``: 15 fields a line, 16 when ``objs.score`` is set.

    Values are written with 6 decimals (``%f``, as the devkit reads them), so a write/read round
    trip is exact to 5e-7.
    """
    lines = []
    for i in range(len(objs)):
        name = str(objs.name[i])
        if not name or any(c.isspace() for c in name):
            raise KittiFormatError(f"object {i}: class name {name!r} is empty or has white space")
        vals = [objs.truncated[i], objs.alpha[i], *objs.bbox[i], *objs.dimensions[i], *objs.location[i],
                objs.rotation_y[i]]
        if not np.all(np.isfinite(vals)) or (objs.score is not None and not np.isfinite(objs.score[i])):
            raise KittiFormatError(f"object {i} ({name}): non-finite value, cannot be written")
        text = (f"{name} {objs.truncated[i]:.6f} {int(objs.occluded[i])} "
                + " ".join(f"{v:.6f}" for v in vals[1:]))
        if objs.score is not None:
            text += f" {objs.score[i]:.6f}"
        lines.append(text)
    return "".join(line + "\n" for line in lines)


def write_label(path: str | os.PathLike, objs: KittiObjects) -> None:
    """Write ``objs`` as a KITTI label file (with a score column for predictions), atomically.

    This is the layout the official devkit reads for results: one ``NNNNNN.txt`` per frame, an
    empty file for a frame without detections.
    """
    atomic_write_text(path, format_label_text(objs))


def difficulty_levels(objs: KittiObjects) -> np.ndarray:
    """The devkit's difficulty of each object: the lowest level that admits it.

    Level ``d`` admits an object whose 2D height (bottom - top) is >= ``MIN_HEIGHT[d]``, occlusion
    <= ``MAX_OCCLUSION[d]`` and truncation <= ``MAX_TRUNCATION[d]``; levels are cumulative.

    Returns:
        (K,) int64: 0 easy, 1 moderate, 2 hard, -1 none (also for DontCare rows).
    """
    height = objs.bbox[:, 3] - objs.bbox[:, 1]
    out = np.full(len(objs), -1, dtype=np.int64)
    for level in reversed(range(3)):   # hardest first so the easiest admitting level wins
        ok = ((height >= MIN_HEIGHT[level]) & (objs.occluded <= MAX_OCCLUSION[level])
              & (objs.truncated <= MAX_TRUNCATION[level]))
        out[ok] = level
    out[objs.name == "DontCare"] = -1
    return out


def select(objs: KittiObjects, mask: np.ndarray) -> KittiObjects:
    """The rows of ``objs`` where ``mask`` (K,) bool (or an index array) selects."""
    return KittiObjects(objs.name[mask], objs.truncated[mask], objs.occluded[mask], objs.alpha[mask],
                        objs.bbox[mask], objs.dimensions[mask], objs.location[mask], objs.rotation_y[mask],
                        None if objs.score is None else objs.score[mask])


# --------------------------------------------------------------------------- conversions

def lidar_boxes(objs: KittiObjects, calib: Calib) -> Tensor:
    """LiDAR boxes (K, 7) float32 of every row of ``objs`` (DontCare rows give meaningless boxes;
    mask them with ``objs.name != 'DontCare'``)."""
    if len(objs) == 0:
        return torch.zeros((0, 7))
    boxes = boxes_camera_to_lidar(torch.from_numpy(objs.location), torch.from_numpy(objs.dimensions),
                                  torch.from_numpy(objs.rotation_y), calib)
    return boxes.float()


def kitti_to_lidar(objs: KittiObjects, calib: Calib, class_names: Sequence[str]) -> tuple[Tensor, Tensor]:
    """Boxes of the classes in ``class_names`` in the LiDAR frame.

    Returns:
        boxes (M, 7) float32 LiDAR boxes (x, y, z centre, l, w, h, yaw), in file order;
        labels (M,) int64 index into ``class_names``.
    Other rows (DontCare, neighbour classes, classes not asked for) are left out; use
    ``np.isin(objs.name, class_names)`` for the mask of the rows kept.
    """
    keep = np.isin(objs.name, list(class_names))
    sel = select(objs, keep)
    lookup = {n: i for i, n in enumerate(class_names)}
    labels = torch.tensor([lookup[n] for n in sel.name], dtype=torch.int64)
    return lidar_boxes(sel, calib), labels


def detections_to_kitti(det: Detections, class_names: Sequence[str], calib: Calib,
                        image_size: tuple[int, int] | None = (1242, 375)) -> KittiObjects:
    """A frame's detections as KITTI prediction rows (16 fields, with score).

    Args:
        det: LiDAR boxes (K, 7), scores (K,), labels (K,) indexing ``class_names``.
        calib: the frame's calibration.
        image_size: (width, height) of image_2 to clip the projected 2D boxes to; None: no clip.
    Returns:
        :class:`KittiObjects` with the 2D box the projected 3D corners span, alpha from the
        camera ray, truncated = occluded = -1 (unknown, as OpenPCDet writes them; the devkit does
        not read them for detections).

    Boxes whose centre is behind the image plane (depth <= 0) have no meaningful 2D box; their
    bbox is the clipped hull of the corners that project, so callers wanting camera-FOV results
    should filter by location[:, 2] > 0.
    """
    boxes = det.boxes.detach().cpu().double()
    k = boxes.shape[0]
    if k == 0:
        return empty_objects(with_score=True)
    location, dims, ry = boxes_lidar_to_camera(boxes, calib)
    alpha = observation_angle(location, ry)
    bbox = boxes_to_image(boxes, calib, image_size)
    names = np.asarray(class_names)[det.labels.detach().cpu().numpy()]
    return KittiObjects(name=names, truncated=np.full(k, -1.0), occluded=np.full(k, -1, dtype=np.int64),
                        alpha=alpha.numpy(), bbox=bbox.numpy(), dimensions=dims.numpy(),
                        location=location.numpy(), rotation_y=ry.numpy(),
                        score=det.scores.detach().cpu().double().numpy())


# --------------------------------------------------------------------------- images

DEFAULT_IMAGE_SIZE = (1242, 375)
"""(width, height) of most KITTI image_2 frames; used when a frame has no image."""

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def read_image_size(path: str | os.PathLike, default: tuple[int, int] | None = DEFAULT_IMAGE_SIZE) -> tuple[int, int]:
    """(width, height) of a PNG from its header (24 bytes read, no decoding).

    KITTI's images are not all 1242 x 375 (e.g. 1224 x 370), and the 2D boxes written for the
    devkit are clipped to the real size. A missing file gives ``default`` (None: raise).

    Raises:
        KittiFormatError: the file exists but is not a PNG.
    """
    path = Path(path)
    if not path.is_file():
        if default is None:
            raise FileNotFoundError(f"image {path} not found")
        return default
    with open(path, "rb") as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != _PNG_MAGIC or head[12:16] != b"IHDR":
        raise KittiFormatError(f"{path}: not a PNG image (bad header)")
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def fov_mask(points: Tensor, calib: Calib, image_size: tuple[int, int]) -> Tensor:
    """(N,) bool: points (N, 3+) in front of the camera whose projection falls inside the image
    (OpenPCDet's ``FOV_POINTS_ONLY``; KITTI labels exist only in the camera's view)."""
    uv, depth = calib.lidar_to_image(points[:, :3])
    w, h = image_size
    return (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)


# --------------------------------------------------------------------------- splits and paths

def split_folder(split: str) -> str:
    """The folder a split's frames live in: ``testing`` for 'test', ``training`` otherwise."""
    return "testing" if split == "test" else "training"


def read_split(root: str | os.PathLike, split: str) -> list[str]:
    """Frame ids listed in ``root/ImageSets/<split>.txt`` (blank lines skipped).

    Raises:
        FileNotFoundError: naming the split file when it is absent.
        KittiFormatError: naming the file and line of an entry that is not a single token.
    """
    path = Path(root) / "ImageSets" / f"{split}.txt"
    if not path.is_file():
        raise FileNotFoundError(f"split file {path} not found (a KITTI root has ImageSets/{split}.txt)")
    ids = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 1:
            raise KittiFormatError(f"{path}:{lineno}: expected one frame id, got {line[:60]!r}")
        ids.append(tokens[0])
    return ids


def frame_paths(root: str | os.PathLike, split: str, frame_id: str,
                velodyne_dir: str = "velodyne") -> dict[str, Path]:
    """Paths of one frame's files: keys 'points', 'label' (absent for the test split), 'calib',
    'image', 'plane' (the road plane, which many roots lack; see :mod:`bench.data.road_plane`)."""
    base = Path(root) / split_folder(split)
    paths = {"points": base / velodyne_dir / f"{frame_id}.bin", "calib": base / "calib" / f"{frame_id}.txt",
             "image": base / "image_2" / f"{frame_id}.png", "plane": base / "planes" / f"{frame_id}.txt"}
    if split != "test":
        paths["label"] = base / "label_2" / f"{frame_id}.txt"
    return paths
