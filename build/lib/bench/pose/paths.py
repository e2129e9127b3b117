"""Planar drive paths parameterised by arc length, and the kinematics of a vehicle on them.

A path is a curvature profile ``kappa(s)`` (1/m) integrated from the origin heading +x:

    psi(s) = int_0^s kappa,   x(s) = int_0^s cos psi,   y(s) = int_0^s sin psi

in the *world* frame (x east-like, y north-like, z up; yaw from +x towards +y, as the LiDAR
frame of :mod:`bench.geometry.boxes`). A vehicle on the path is its arc length ``s(t)``; its
pose is ``(x(s), y(s), psi(s))``, its yaw rate ``kappa * v`` and its lateral (centripetal)
acceleration ``kappa * v**2``. Tables are sampled every ``ds`` metres and read by linear
interpolation, which is exact to ~``ds**2 * kappa`` (1e-6 m at the defaults).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PATH_KINDS = ("straight", "curved")


@dataclass(frozen=True)
class Path2D:
    """A sampled path: ``s``, ``x``, ``y``, ``psi`` (unwrapped) and ``kappa``, each (S,) float64."""

    name: str
    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    kappa: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose(self, s: np.ndarray) -> np.ndarray:
        """(..., 3) world ``(x, y, yaw)`` at arc lengths ``s`` (...,); yaw unwrapped."""
        s = np.asarray(s, dtype=np.float64)
        if np.any(s < 0) or np.any(s > self.length + 1e-9):
            raise ValueError(f"path {self.name!r}: arc length outside [0, {self.length:.1f}] m "
                             f"(got {s.min():.2f}..{s.max():.2f}); make the path longer")
        return np.stack([np.interp(s, self.s, self.x), np.interp(s, self.s, self.y),
                         np.interp(s, self.s, self.psi)], axis=-1)

    def curvature(self, s: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(s, dtype=np.float64), self.s, self.kappa)


def integrate_path(name: str, kappa: np.ndarray, ds: float) -> Path2D:
    """Integrate a curvature table (S,) sampled every ``ds`` metres (trapezoidal rule)."""
    s = np.arange(len(kappa)) * ds
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    # Midpoint headings integrate position to second order.
    mid = 0.5 * (psi[1:] + psi[:-1])
    x = np.concatenate([[0.0], np.cumsum(np.cos(mid) * ds)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(mid) * ds)])
    return Path2D(name, s, x, y, psi, kappa)


def make_path(kind: str, length: float, radius: float = 25.0, turn_start: float = 15.0,
              turn_angle_deg: float = 90.0, ease: float = 5.0, ds: float = 0.01) -> Path2D:
    """``straight``: kappa = 0. ``curved``: straight for ``turn_start`` m, then a left turn of
    ``turn_angle_deg`` on ``radius`` m with clothoid-like easing over ``ease`` m at both ends
    (so yaw rate and lateral acceleration are continuous, as a real vehicle drives), then
    straight again. ``length`` is the total arc length in metres."""
    if kind not in PATH_KINDS:
        raise ValueError(f"unknown path kind {kind!r}; choose one of {PATH_KINDS}")
    s = np.arange(0.0, length + ds, ds)
    kappa = np.zeros_like(s)
    if kind == "curved":
        k0 = 1.0 / radius
        arc = np.deg2rad(turn_angle_deg) * radius - ease   # full-curvature arc keeps the angle
        a, b, c, d = turn_start, turn_start + ease, turn_start + ease + arc, turn_start + 2 * ease + arc
        kappa = np.interp(s, [a, b, c, d], [0.0, k0, k0, 0.0], left=0.0, right=0.0)
    return integrate_path(kind, kappa, ds)


@dataclass(frozen=True)
class SpeedProfile:
    """Arc length along the path ``s(t) = s0 + v0 t + (dv T / 2 pi) sin(2 pi t / T)``: speed
    ``v0 + dv cos(2 pi t / T)``, smooth and always positive when ``dv < v0``."""

    s0: float = 0.0
    v0: float = 2.0
    dv: float = 0.3
    period: float = 8.0

    def s(self, t: np.ndarray) -> np.ndarray:
        w = 2 * np.pi / self.period
        return self.s0 + self.v0 * t + self.dv / w * np.sin(w * t)

    def v(self, t: np.ndarray) -> np.ndarray:
        return self.v0 + self.dv * np.cos(2 * np.pi / self.period * t)

    def a(self, t: np.ndarray) -> np.ndarray:
        w = 2 * np.pi / self.period
        return -self.dv * w * np.sin(w * t)


def kinematics(path: Path2D, s: np.ndarray, v: np.ndarray, a: np.ndarray) -> dict[str, np.ndarray]:
    """Ground-truth kinematics of a vehicle at arc lengths ``s`` with speed ``v`` and along-track
    acceleration ``a`` (each (T,)): world pose (T, 3), yaw rate (T,), body-frame specific force
    (T, 2) (forward, left; gravity excluded on flat ground) and world velocity (T, 2)."""
    pose = path.pose(s)
    kappa = path.curvature(s)
    yaw_rate = kappa * v
    accel_body = np.stack([a, kappa * v * v], axis=-1)
    vel = np.stack([v * np.cos(pose[:, 2]), v * np.sin(pose[:, 2])], axis=-1)
    return {"pose": pose, "yaw_rate": yaw_rate, "accel_body": accel_body, "velocity": vel}
