"""KITTI calibration and the exact LiDAR <-> camera <-> image conversions.

A KITTI ``calib/NNNNNN.txt`` holds ``P0..P3`` (3x4 projections of the rectified cameras),
``R0_rect`` (3x3 rectifying rotation), ``Tr_velo_to_cam`` (3x4 LiDAR -> reference camera) and
``Tr_imu_to_velo``. Only P2 (the left colour camera), R0_rect and Tr_velo_to_cam are used:

    rect = R0_rect @ (Tr_velo_to_cam @ [x_lidar; 1])        (rectified camera frame)
    [u*d, v*d, d] = P2 @ [rect; 1]                          (image pixels)

Conversions run in float64 and return the caller's dtype, so a round trip is exact to ~1e-12.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from bench.geometry.boxes import box_corners, limit_period

REQUIRED_KEYS = ("P2", "R0_rect", "Tr_velo_to_cam")


class CalibError(ValueError):
    """A calibration file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class Calib:
    """One frame's calibration (float64 matrices)."""

    P2: Tensor              # (3, 4)
    R0_rect: Tensor         # (3, 3)
    Tr_velo_to_cam: Tensor  # (3, 4)

    @property
    def lidar_to_rect_matrix(self) -> Tensor:
        """(4, 4) homogeneous transform LiDAR -> rectified camera."""
        m = torch.eye(4, dtype=torch.float64)
        m[:3, :4] = self.R0_rect @ self.Tr_velo_to_cam
        return m

    def lidar_to_rect(self, pts: Tensor) -> Tensor:
        """(N, 3) LiDAR points -> (N, 3) rectified-camera points."""
        m = self.lidar_to_rect_matrix.to(pts.device)
        return (pts.double() @ m[:3, :3].T + m[:3, 3]).to(pts.dtype)

    def rect_to_lidar(self, pts: Tensor) -> Tensor:
        """(N, 3) rectified-camera points -> (N, 3) LiDAR points."""
        m = torch.linalg.inv(self.lidar_to_rect_matrix).to(pts.device)
        return (pts.double() @ m[:3, :3].T + m[:3, 3]).to(pts.dtype)

    def rect_to_image(self, pts: Tensor) -> tuple[Tensor, Tensor]:
        """(N, 3) rectified points -> ((N, 2) pixels, (N,) depth along the optical axis)."""
        p = self.P2.to(pts.device)
        hom = pts.double() @ p[:, :3].T + p[:, 3]
        depth = hom[:, 2]
        return (hom[:, :2] / depth[:, None]).to(pts.dtype), depth.to(pts.dtype)

    def lidar_to_image(self, pts: Tensor) -> tuple[Tensor, Tensor]:
        """(N, 3) LiDAR points -> ((N, 2) pixels, (N,) depth)."""
        return self.rect_to_image(self.lidar_to_rect(pts))

    def to_text(self) -> str:
        """The calib file's text in KITTI's layout (P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo)."""
        def row(name: str, m: Tensor) -> str:
            return f"{name}: " + " ".join(f"{v:.12e}" for v in m.flatten().tolist())
        p0 = self.P2.clone()
        p0[:, 3] = 0.0
        lines = [row("P0", p0), row("P1", p0), row("P2", self.P2), row("P3", self.P2),
                 row("R0_rect", self.R0_rect), row("Tr_velo_to_cam", self.Tr_velo_to_cam),
                 row("Tr_imu_to_velo", torch.eye(4, dtype=torch.float64)[:3])]
        return "\n".join(lines) + "\n"


def read_calib(path: str | Path) -> Calib:
    """Parse a KITTI calib file. Raises :class:`CalibError` naming the file, line and key."""
    path = Path(path)
    values: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise CalibError(f"{path}:{lineno}: expected 'KEY: v1 v2 ...', got {line[:60]!r}")
        try:
            values[key.strip()] = np.array(rest.split(), dtype=np.float64)
        except ValueError as err:
            raise CalibError(f"{path}:{lineno}: key {key.strip()!r} has a non-number: {err}") from None
    missing = [k for k in REQUIRED_KEYS if k not in values]
    if missing:
        raise CalibError(f"{path}: missing calibration key(s) {', '.join(missing)}")
    shapes = {"P2": (3, 4), "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4)}
    mats = {}
    for key, shape in shapes.items():
        v = values[key]
        if v.size != shape[0] * shape[1]:
            raise CalibError(f"{path}: key {key!r} has {v.size} values, expected {shape[0] * shape[1]}")
        mats[key] = torch.from_numpy(v.reshape(shape))
    return Calib(**mats)


def boxes_lidar_to_camera(boxes: Tensor, calib: Calib) -> tuple[Tensor, Tensor, Tensor]:
    """LiDAR boxes (M, 7) -> KITTI camera quantities.

    Returns:
        location (M, 3): bottom centre in the rectified camera frame;
        dimensions (M, 3): (h, w, l) as KITTI orders them;
        rotation_y (M,): in [-pi, pi).
    """
    bottom = boxes[:, :3].clone()
    bottom[:, 2] -= boxes[:, 5] / 2
    location = calib.lidar_to_rect(bottom)
    dims = boxes[:, [5, 4, 3]]
    rotation_y = limit_period(-boxes[:, 6] - math.pi / 2)
    return location, dims, rotation_y


def boxes_camera_to_lidar(location: Tensor, dimensions: Tensor, rotation_y: Tensor, calib: Calib) -> Tensor:
    """KITTI camera quantities (bottom-centre location (M, 3), (h, w, l) (M, 3), rotation_y (M,))
    -> LiDAR boxes (M, 7) with yaw in [-pi, pi)."""
    centre = calib.rect_to_lidar(location)
    h, w, l = dimensions[:, 0], dimensions[:, 1], dimensions[:, 2]
    centre = torch.cat([centre[:, :2], (centre[:, 2] + h / 2)[:, None]], dim=1)
    yaw = limit_period(-rotation_y - math.pi / 2)
    return torch.cat([centre, torch.stack([l, w, h, yaw], dim=1)], dim=1)


def observation_angle(location: Tensor, rotation_y: Tensor) -> Tensor:
    """KITTI ``alpha``: rotation_y less the azimuth of the object's ray, ``ry - atan2(x, z)``,
    wrapped to [-pi, pi)."""
    return limit_period(rotation_y - torch.atan2(location[:, 0], location[:, 2]))


def boxes_to_image(boxes: Tensor, calib: Calib, image_size: tuple[int, int] | None = (1242, 375)) -> Tensor:
    """2D image boxes (M, 4) as (left, top, right, bottom) pixels: the hull of the projected
    corners of LiDAR boxes (M, 7), clipped to ``image_size = (width, height)`` when given."""
    if boxes.numel() == 0:
        return boxes.new_zeros((0, 4))
    corners = box_corners(boxes).reshape(-1, 3)
    uv, _ = calib.lidar_to_image(corners)
    uv = uv.reshape(-1, 8, 2)
    lo, hi = uv.min(dim=1).values, uv.max(dim=1).values
    out = torch.cat([lo, hi], dim=1)
    if image_size is not None:
        w, h = image_size
        out[:, [0, 2]] = out[:, [0, 2]].clamp(0, w - 1)
        out[:, [1, 3]] = out[:, [1, 3]].clamp(0, h - 1)
    return out
