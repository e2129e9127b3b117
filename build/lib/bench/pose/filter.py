"""Constant-turn-rate-and-velocity (CTRV) and constant-velocity (CV) filters for the leader's
global pose: smoothing, prediction through detection gaps and re-locking after occlusion.

State ``[x, y, yaw, v, w]`` in the world frame (metres, radians, m/s, rad/s); measurements are
global poses ``(x, y, yaw)`` (the detector's local pose composed with the follower's ego pose).
CTRV motion over ``dt``::

    x += v/w (sin(yaw + w dt) - sin yaw),   y += v/w (cos yaw - cos(yaw + w dt)),   yaw += w dt

(the straight-line limit when ``|w|`` is tiny). The CV model is the same filter with ``w``
pinned at 0 (no process noise on it, initial variance 0), so one code path serves both.

Track status, per frame: ``locked`` (a measurement was accepted this frame), ``coasting`` (no
measurement, the prediction stands in), ``lost`` (more than ``max_coast`` frames without one:
the gate is widened to ``relock_gate_m`` so the leader can be re-acquired when it reappears),
``none`` (never initialised, or dropped after ``drop_after`` frames without one: the extractor
then re-acquires from its prior, and no estimate is reported meanwhile).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.pose.ego import wrap

MODELS = ("ctrv", "cv")


@dataclass(frozen=True)
class FilterConfig:
    model: str = "ctrv"
    accel_sigma: float = 1.0       # m/s^2, process noise on v
    yaw_accel_sigma: float = 0.5   # rad/s^2, process noise on w
    meas_pos_sigma: float = 0.15   # m
    meas_yaw_sigma_deg: float = 5.0
    gate_chi2: float = 13.8        # chi2(2 dof) 99.9 %, on the position innovation
    gate_m: float = 2.0            # and never accept farther than this from the prediction
    relock_gate_m: float = 6.0     # widened gate once the track is lost
    relock_sigma_m: float = 1.0    # extra isotropic position uncertainty once lost
    max_coast: int = 5             # frames without a measurement before the track counts as lost
    flip_speed: float = 0.3        # m/s of backward motion that proves the heading is reversed
    drop_after: int = 30           # frames without a measurement after which the track is dropped

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"filter.model={self.model!r}; choose one of {MODELS}")


class LeaderFilter:
    """The CTRV/CV EKF. Call :meth:`predict` once a frame, then :meth:`update` with the accepted
    measurement if there is one."""

    def __init__(self, cfg: FilterConfig = FilterConfig()) -> None:
        self.cfg = cfg
        self.x: np.ndarray | None = None   # (5,)
        self.P: np.ndarray | None = None   # (5, 5)
        self.missed = 0
        self.last_meas: np.ndarray | None = None

    @property
    def initialised(self) -> bool:
        return self.x is not None

    @property
    def status(self) -> str:
        if self.x is None:
            return "none"
        if self.missed == 0:
            return "locked"
        return "lost" if self.missed > self.cfg.max_coast else "coasting"

    def gate_radius(self) -> float:
        return self.cfg.relock_gate_m if self.status == "lost" else self.cfg.gate_m

    def init(self, z: np.ndarray) -> None:
        self.x = np.array([z[0], z[1], z[2], 0.0, 0.0])
        w_var = 0.0 if self.cfg.model == "cv" else 0.3 ** 2
        self.P = np.diag([self.cfg.meas_pos_sigma ** 2] * 2 + [np.deg2rad(self.cfg.meas_yaw_sigma_deg) ** 2,
                                                              3.0 ** 2, w_var])
        self.missed = 0
        self.last_meas = np.asarray(z, dtype=np.float64)

    def predict(self, dt: float) -> None:
        if self.x is None:
            return
        if self.missed >= self.cfg.drop_after:
            # A prediction this stale says nothing: drop the track and re-acquire from the prior.
            self.x, self.P, self.missed = None, None, 0
            return
        x, y, yaw, v, w = self.x
        if abs(w) > 1e-6:
            s0, c0 = np.sin(yaw), np.cos(yaw)
            s1, c1 = np.sin(yaw + w * dt), np.cos(yaw + w * dt)
            nx, ny = x + v / w * (s1 - s0), y + v / w * (c0 - c1)
            F = np.eye(5)
            F[0, 2], F[1, 2] = v / w * (c1 - c0), v / w * (s1 - s0)
            F[0, 3], F[1, 3] = (s1 - s0) / w, (c0 - c1) / w
            F[0, 4] = v * (c1 * dt) / w - v / w ** 2 * (s1 - s0)
            F[1, 4] = v * (s1 * dt) / w - v / w ** 2 * (c0 - c1)
        else:
            c0, s0 = np.cos(yaw), np.sin(yaw)
            # second order in w keeps the motion consistent with the Jacobian's w column
            nx = x + v * c0 * dt - 0.5 * v * s0 * w * dt * dt
            ny = y + v * s0 * dt + 0.5 * v * c0 * w * dt * dt
            F = np.eye(5)
            F[0, 2], F[1, 2] = -v * s0 * dt, v * c0 * dt
            F[0, 3], F[1, 3] = c0 * dt, s0 * dt
            F[0, 4], F[1, 4] = -0.5 * v * s0 * dt * dt, 0.5 * v * c0 * dt * dt
        F[2, 4] = dt
        self.x = np.array([nx, ny, yaw + w * dt, v, w])
        qa, qw = self.cfg.accel_sigma ** 2, self.cfg.yaw_accel_sigma ** 2
        if self.cfg.model == "cv":
            qw = 0.0
            F[2, 4] = F[0, 4] = F[1, 4] = 0.0
        # Accelerations enter as white noise: v gets qa dt, w gets qw dt, yaw the integral.
        G = np.zeros((5, 2))
        G[0, 0], G[1, 0] = 0.5 * dt * dt * np.cos(yaw), 0.5 * dt * dt * np.sin(yaw)
        G[3, 0] = dt
        G[2, 1], G[4, 1] = 0.5 * dt * dt, dt
        Q = G @ np.diag([qa, qw]) @ G.T
        self.P = F @ self.P @ F.T + Q
        self.missed += 1

    def predicted_pose(self) -> np.ndarray | None:
        return None if self.x is None else self.x[:3].copy()

    def mahalanobis2(self, z_xy: np.ndarray) -> np.ndarray:
        """(K,) squared Mahalanobis distance of candidate positions (K, 2) from the predicted
        position, under the predicted covariance plus the measurement noise (plus an isotropic
        ``relock_sigma_m`` once lost: after a long gap the motion model is least trusted).
        Lateral offsets weigh more than along-track ones when the uncertainty is along the
        track, which is what keeps a re-lock off a parked car beside the leader's path."""
        d = z_xy - self.x[None, :2]
        S = self.P[:2, :2] + np.eye(2) * self.cfg.meas_pos_sigma ** 2
        if self.status == "lost":
            S = S + np.eye(2) * self.cfg.relock_sigma_m ** 2
        return np.einsum("ki,ij,kj->k", d, np.linalg.inv(S), d)

    def position_gate(self, z_xy: np.ndarray) -> np.ndarray:
        """Which candidate positions (K, 2) fall inside the gate: squared Mahalanobis distance
        under ``gate_chi2`` and distance under :meth:`gate_radius`. (K,) bool."""
        if self.x is None:
            return np.ones(len(z_xy), dtype=bool)
        near = np.linalg.norm(z_xy - self.x[None, :2], axis=1) <= self.gate_radius()
        return near & (self.mahalanobis2(z_xy) <= self.cfg.gate_chi2)

    def update(self, z: np.ndarray) -> None:
        """Accept a global pose measurement ``(x, y, yaw)``; the first one initialises."""
        z = np.asarray(z, dtype=np.float64)
        if self.x is None:
            self.init(z)
            return
        if self.status == "lost":
            # Re-lock: after a long gap the velocity estimate is stale; restart position and
            # heading at the measurement but keep speed and turn rate as the prior.
            keep = self.x[3:].copy()
            self.init(z)
            self.x[3:] = keep
            return
        H = np.zeros((3, 5))
        H[0, 0] = H[1, 1] = H[2, 2] = 1.0
        R = np.diag([self.cfg.meas_pos_sigma ** 2] * 2 + [np.deg2rad(self.cfg.meas_yaw_sigma_deg) ** 2])
        y = z - self.x[:3]
        y[2] = wrap(y[2])
        S = H @ self.P @ H.T + R
        K = np.linalg.solve(S, H @ self.P).T
        self.x = self.x + K @ y
        if self.cfg.model == "cv":
            self.x[4] = 0.0
        IKH = np.eye(5) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ R @ K.T
        self.missed = 0
        self.last_meas = z
        self._resolve_direction()

    def _resolve_direction(self) -> None:
        """A box's heading is ambiguous by pi; motion is not. If the track moves backwards
        along its heading (v < -flip_speed), the heading was the box's back: turn it round.
        (yaw + pi with -v and the same w describes the same motion.)"""
        if self.x[3] < -self.cfg.flip_speed:
            self.x[2] = wrap(self.x[2] + np.pi)
            self.x[3] = -self.x[3]
            J = np.diag([1.0, 1.0, 1.0, -1.0, 1.0])
            self.P = J @ self.P @ J

    def motion_heading(self) -> float | None:
        """Heading of the estimated motion (the filter's yaw once it has seen the leader move),
        the reference that resolves a box's front/back ambiguity; None before initialisation."""
        return None if self.x is None else float(self.x[2])
