"""KITTI road planes (``training/planes/NNNNNN.txt``) and setting boxes on them.

A planes file holds one plane ``a x + b y + c z + d = 0`` of the road under the car, in the
rectified camera frame (x right, y down, z forward), as the files AVOD computed for KITTI and
OpenPCDet reads with ``USE_ROAD_PLANE`` (``pcdet/datasets/kitti/kitti_dataset.py``
``get_road_plane``)::

    # Matrix
    WIDTH 4
    HEIGHT 1
    -7.051729e-03 -9.997791e-01 -1.980151e-02 1.680367e+00

The first three lines are a header (some tools write ``# Plane`` / ``Width 4`` / ``Height 1``);
the fourth holds ``a b c d``. As OpenPCDet does, the reader flips the sign so the normal points
up (b < 0: camera y points down) and scales the normal to unit length.

:func:`put_boxes_on_plane` is OpenPCDet's ``database_sampler.py`` ``put_boxes_on_road_planes``:
each LiDAR box is moved along z so that its bottom sits on the plane below its centre, and the
shift is returned so the box's points can follow.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from torch import Tensor

from bench.geometry.calib import Calib
from bench.io_atomic import atomic_write_text

PLANES_DIR = "planes"
"""Folder of the planes files beside ``velodyne/`` and ``label_2/``."""

HEADER = "# Matrix\nWIDTH 4\nHEIGHT 1\n"
"""The header of KITTI's (AVOD's) planes files."""


class PlaneFormatError(ValueError):
    """A planes file that cannot be used; the message names the file and line."""


def parse_plane_text(text: str, source: str = "<plane>") -> np.ndarray:
    """The plane of a planes file's text.

    Returns:
        (4,) float64 ``(a, b, c, d)`` with a unit normal pointing up (b < 0).
    Raises:
        PlaneFormatError: naming ``source`` and line 4 when the file has fewer than 4 lines, the
            4th line does not hold exactly 4 finite numbers, or the normal is zero or has no
            vertical (camera y) part, so no height can be read off it.
    """
    lines = text.splitlines()
    if len(lines) < 4:
        raise PlaneFormatError(f"{source}: {len(lines)} lines; a planes file has a 3-line header "
                               f"and 'a b c d' on line 4")
    fields = lines[3].split()
    try:
        plane = np.array([float(v) for v in fields], dtype=np.float64)
    except ValueError:
        raise PlaneFormatError(f"{source}:4: expected 4 numbers 'a b c d', got {lines[3][:80]!r}") from None
    if plane.shape != (4,) or not np.isfinite(plane).all():
        raise PlaneFormatError(f"{source}:4: expected 4 finite numbers 'a b c d', got {lines[3][:80]!r}")
    norm = float(np.linalg.norm(plane[:3]))
    if norm == 0.0 or abs(plane[1]) < 1e-6 * norm:
        raise PlaneFormatError(f"{source}:4: plane {plane.tolist()} has no vertical (camera y) normal part")
    if plane[1] > 0:                       # normal up: camera y points down
        plane = -plane
    return plane / norm


def read_plane(path: str | os.PathLike) -> np.ndarray:
    """The (4,) plane of a planes file (see :func:`parse_plane_text`).

    Raises:
        FileNotFoundError: naming the file when it is absent.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"road plane {path} not found")
    return parse_plane_text(path.read_text(), source=str(path))


def format_plane_text(plane: np.ndarray) -> str:
    """KITTI planes-file text of a (4,) plane (``%e``, 7 significant digits, as KITTI's files)."""
    plane = np.asarray(plane, dtype=np.float64)
    if plane.shape != (4,) or not np.isfinite(plane).all():
        raise PlaneFormatError(f"a plane is 4 finite numbers, got {plane.tolist()}")
    return HEADER + " ".join(f"{v:e}" for v in plane) + "\n"


def write_plane(path: str | os.PathLike, plane: np.ndarray) -> None:
    """Write a (4,) plane as a KITTI planes file, atomically."""
    atomic_write_text(path, format_plane_text(plane))


def lidar_plane_to_rect(plane_lidar: np.ndarray, calib: Calib) -> np.ndarray:
    """A plane ``n . p + d = 0`` in the LiDAR frame (4,) -> the same plane in the rectified
    camera frame (4,), unit normal pointing up (b < 0)."""
    m = calib.lidar_to_rect_matrix.numpy()                 # p_rect = A p_lidar + t
    a_inv = np.linalg.inv(m[:3, :3])
    n_l, d_l = np.asarray(plane_lidar[:3], np.float64), float(plane_lidar[3])
    n_r = a_inv.T @ n_l                                    # n_l . A^-1 (p_rect - t) + d_l = 0
    d_r = d_l - n_l @ (a_inv @ m[:3, 3])
    plane = np.append(n_r, d_r)
    if plane[1] > 0:
        plane = -plane
    return plane / np.linalg.norm(plane[:3])


def plane_height_lidar(centres: Tensor, plane: Tensor | np.ndarray, calib: Calib) -> Tensor:
    """LiDAR z of the road plane under each of (K, 3) LiDAR points -> (K,).

    As OpenPCDet: the point is taken to the camera frame, its camera y replaced by the plane's
    ``y = (-d - a x - c z) / b`` at the same camera x and z, and the result taken back.
    """
    a, b, c, d = (float(v) for v in plane)
    cam = calib.lidar_to_rect(centres[:, :3].double())
    cam[:, 1] = (-d - a * cam[:, 0] - c * cam[:, 2]) / b
    return calib.rect_to_lidar(cam)[:, 2].to(centres.dtype)


def put_boxes_on_plane(boxes: Tensor, plane: Tensor | np.ndarray, calib: Calib) -> tuple[Tensor, Tensor]:
    """Move LiDAR boxes (K, 7) along z so each bottom sits on ``plane`` (rectified camera frame).

    Returns:
        the moved boxes (K, 7) (a copy) and the shift (K,) added to each box's z (and to be added
        to its points' z): OpenPCDet's ``-mv_height``.
    """
    if len(boxes) == 0:
        return boxes.clone(), boxes.new_zeros(0)
    ground = plane_height_lidar(boxes[:, :3], plane, calib)
    shift = ground - (boxes[:, 2] - boxes[:, 5] / 2)
    moved = boxes.clone()
    moved[:, 2] += shift
    return moved, shift


def plane_from_ground(height: float, slope_x: float, slope_y: float) -> np.ndarray:
    """The LiDAR-frame plane (4,) of a ground ``z = -height + slope_x x + slope_y y``:
    ``-slope_x x - slope_y y + z + height = 0``."""
    return np.array([-slope_x, -slope_y, 1.0, height], dtype=np.float64)

