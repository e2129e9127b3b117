"""The synthetic frames' camera: a fixed KITTI-like calibration and an optional image render.

The calibration is KITTI's (drive 2011_09_26): P2 with fx = fy = 721.5377 px,
(cx, cy) = (609.5593, 172.854), P2[0, 3] = 44.857 (the colour camera's baseline offset),
R0_rect within 1 deg of identity and Tr_velo_to_cam the LiDAR -> camera axis permutation with
the camera ~0.27 m behind and ~0.08 m below the LiDAR. Images are 1242 x 375 px.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch

from bench.geometry.calib import Calib

IMAGE_SIZE = (1242, 375)
"""(width, height) of the synthetic camera, pixels."""

_P2 = [7.215377e02, 0.0, 6.095593e02, 4.485728e01,
       0.0, 7.215377e02, 1.728540e02, 2.163791e-01,
       0.0, 0.0, 1.0, 2.745884e-03]
_R0 = [9.999239e-01, 9.837760e-03, -7.445048e-03,
       -9.869795e-03, 9.999421e-01, -4.278459e-03,
       7.402527e-03, 4.351614e-03, 9.999631e-01]
_TR = [7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03,
       1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02,
       9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01]


def kitti_calib() -> Calib:
    """The fixed KITTI-like calibration of every synthetic frame (float64)."""
    return Calib(P2=torch.tensor(_P2, dtype=torch.float64).reshape(3, 4),
                 R0_rect=torch.tensor(_R0, dtype=torch.float64).reshape(3, 3),
                 Tr_velo_to_cam=torch.tensor(_TR, dtype=torch.float64).reshape(3, 4))


def render_image(points: np.ndarray, calib: Calib, image_size: tuple[int, int] = IMAGE_SIZE) -> np.ndarray:
    """A simple (H, W, 3) uint8 BGR picture of the scan: LiDAR points splatted as 3x3 px dots
    coloured by depth (hue) and brightened by reflectance, nearest point on top.

    Args:
        points: (N, 4) LiDAR-frame x, y, z, reflectance.
    """
    w, h = image_size
    img = np.zeros((h, w, 3), dtype=np.uint8)
    if len(points) == 0:
        return img
    uv, depth = calib.lidar_to_image(torch.from_numpy(points[:, :3].astype(np.float64)))
    uv, depth = uv.numpy(), depth.numpy()
    ok = (depth > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    uv, depth, refl = uv[ok], depth[ok], points[ok, 3]
    order = np.argsort(-depth)                      # far first, near painted over them
    u = uv[order, 0].astype(np.int64)
    v = uv[order, 1].astype(np.int64)
    hue = np.clip(depth[order] / 60.0, 0, 1) * 120
    val = 120 + 135 * np.clip(refl[order], 0, 1)
    hsv = np.stack([hue, np.full_like(hue, 255), val], axis=1).astype(np.uint8)[None]
    bgr = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0]
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            img[np.clip(v + dv, 0, h - 1), np.clip(u + du, 0, w - 1)] = bgr
    return img
