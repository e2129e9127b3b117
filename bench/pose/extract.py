"""Leader pose extraction from a detector's output, one frame at a time.

Per frame (LiDAR frame of the follower = its body frame, x forward, y left):

1. reject a detector output with non-finite boxes or scores (``ValueError`` naming the frame);
2. keep the vehicle-class detections whose confidence is at least ``tau`` (``tau_track``, if set,
   once a track exists: a hysteresis, below);
3. compose their centres with the follower's ego pose (IMU/GNSS) into the world frame;
4. associate: the candidate nearest (Mahalanobis) the filter's predicted leader position inside
   its gate (:meth:`LeaderFilter.position_gate`); before the first lock, the candidate nearest the prior
   position ``prior_local_xy`` ahead of the follower, within ``acquire_radius_m``;
5. resolve the box heading's front/back ambiguity: of ``yaw`` and ``yaw + pi`` take the one
   nearer the track's motion heading (before the first lock: the follower's own heading, since
   the leader drives ahead in the same direction); the filter turns a track round if it
   then moves backwards along its heading (:meth:`LeaderFilter._resolve_direction`);
6. update the CTRV/CV filter with the global pose; report the filtered global pose and the same
   pose expressed in the follower's frame through its estimated ego pose.

Why a lower ``tau_track`` for an existing track: a box inside the track's gate is already
likely to be the leader, so it needs less confidence than one that starts a track. With one
threshold for both, a detector whose scores on a far leader sit around ``tau`` (PointPillars on
the pose study's sequences at 17-19 m: median 0.45-0.51, its 0.4-0.5 bin 98 % correct) drops
in-gate leader boxes frame after frame, loses the track, and the widened gate of a lost track
takes a parked car scoring above ``tau`` instead (``results/README.md``, "Pose study", and
``results/pose_study/relock_analysis/``, 2026-12-24).
Two thresholds, high to start and low to continue, as multi-object trackers use (e.g.
ByteTrack's second association of low-score boxes).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from bench.pose.ego import wrap
from bench.pose.filter import FilterConfig, LeaderFilter
from models.types import Detections


@dataclass(frozen=True)
class ExtractConfig:
    tau: float = 0.5
    vehicle_class: str = "Car"
    prior_local_xy: tuple[float, float] = (8.0, 0.0)
    acquire_radius_m: float = 6.0
    tau_track: float | None = None   # the gate once a track exists (None: tau); at most tau

    def __post_init__(self) -> None:
        check_tau(self.tau)
        if self.tau_track is not None and check_tau(self.tau_track) > self.tau:
            raise ValueError(f"tau_track={self.tau_track} is above tau={self.tau}: the gate for continuing a "
                             f"track must not be stricter than the one for starting it")

    def gate(self, tracking: bool) -> float:
        """The confidence a detection needs: ``tau_track`` while a track exists, else ``tau``."""
        return self.tau if self.tau_track is None or not tracking else self.tau_track


def check_tau(tau: float) -> float:
    """A confidence gate must lie in [0, 1]; anything else fails at start."""
    if not isinstance(tau, (int, float)) or not np.isfinite(tau) or not 0.0 <= float(tau) <= 1.0:
        raise ValueError(f"confidence gate tau={tau!r} is outside [0, 1]")
    return float(tau)


def validate_detections(det: Detections, frame_index: int) -> None:
    """Raise ``ValueError`` naming the frame when a box or score is NaN or infinite."""
    bad_box = ~np.isfinite(det.boxes.detach().cpu().numpy()).all(axis=1)
    bad_score = ~np.isfinite(det.scores.detach().cpu().numpy())
    bad = np.flatnonzero(bad_box | bad_score)
    if bad.size:
        raise ValueError(f"frame {frame_index}: detector output has {bad.size} non-finite "
                         f"box/score row(s) (rows {bad[:5].tolist()}); rejected")


def local_to_global(local: np.ndarray, ego: np.ndarray) -> np.ndarray:
    """Poses (K, 3) ``(x, y, yaw)`` in the follower's frame -> world, given its pose ``ego`` (3,)."""
    c, s = np.cos(ego[2]), np.sin(ego[2])
    x = ego[0] + c * local[:, 0] - s * local[:, 1]
    y = ego[1] + s * local[:, 0] + c * local[:, 1]
    return np.stack([x, y, wrap(local[:, 2] + ego[2])], axis=1)


def global_to_local(world: np.ndarray, ego: np.ndarray) -> np.ndarray:
    """Inverse of :func:`local_to_global`: world poses (K, 3) -> the follower's frame."""
    c, s = np.cos(ego[2]), np.sin(ego[2])
    dx, dy = world[:, 0] - ego[0], world[:, 1] - ego[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap(world[:, 2] - ego[2])], axis=1)


def resolve_heading(yaw: np.ndarray, reference: float) -> np.ndarray:
    """Of ``yaw`` and ``yaw + pi`` (K,), the one nearer ``reference``; wrapped to [-pi, pi)."""
    flipped = np.abs(wrap(yaw - reference)) > np.pi / 2
    return wrap(yaw + np.where(flipped, np.pi, 0.0))


@dataclass
class FrameResult:
    """The tracker's output for one frame. Poses are (3,) ``(x, y, yaw)``; NaN when undefined.

    status:      'locked' | 'coasting' | 'lost' | 'none' (see :mod:`bench.pose.filter`).
    measurement: the accepted detection's global pose (NaN if none accepted).
    meas_local:  the same in the follower's frame.
    estimate:    the filtered global pose (NaN before the first lock).
    est_local:   the filtered pose in the follower's frame, through the estimated ego pose.
    score:       confidence of the accepted detection (NaN if none).
    det_index:   its row in the frame's detections (-1 if none).
    """

    status: str
    measurement: np.ndarray
    meas_local: np.ndarray
    estimate: np.ndarray
    est_local: np.ndarray
    score: float
    det_index: int


class LeaderTracker:
    """Extraction + filter over a sequence: call :meth:`step` once per frame, in order."""

    def __init__(self, class_names: Sequence[str], extract: ExtractConfig = ExtractConfig(),
                 filt: FilterConfig = FilterConfig(), dt: float = 0.1) -> None:
        if extract.vehicle_class not in class_names:
            raise ValueError(f"vehicle class {extract.vehicle_class!r} not in the detector's "
                             f"classes {list(class_names)}")
        self.label = list(class_names).index(extract.vehicle_class)
        self.cfg, self.dt = extract, dt
        self.filter = LeaderFilter(filt)

    def step(self, det: Detections, ego: np.ndarray, frame_index: int) -> FrameResult:
        validate_detections(det, frame_index)
        self.filter.predict(self.dt)
        boxes = det.boxes.detach().cpu().double().numpy()
        scores = det.scores.detach().cpu().double().numpy()
        tau = self.cfg.gate(self.filter.initialised)
        keep = np.flatnonzero((det.labels.detach().cpu().numpy() == self.label) & (scores >= tau))
        nan3 = np.full(3, np.nan)
        meas, meas_local, score, index = nan3, nan3, float("nan"), -1
        if keep.size:
            local = boxes[keep][:, [0, 1, 6]]
            world = local_to_global(local, ego)
            chosen = self._associate(world, local)
            if chosen is not None:
                ref = self.filter.motion_heading()
                ref = float(ego[2]) if ref is None else ref
                z = world[chosen].copy()
                z[2] = resolve_heading(z[2:3], ref)[0]
                self.filter.update(z)
                meas, score, index = z, float(scores[keep[chosen]]), int(keep[chosen])
                meas_local = global_to_local(z[None], ego)[0]
        est = self.filter.predicted_pose()
        if est is None:
            est, est_local = nan3, nan3
        else:
            est[2] = wrap(est[2])
            est_local = global_to_local(est[None], ego)[0]
        return FrameResult(self.filter.status, meas, meas_local, est, est_local, score, index)

    def _associate(self, world: np.ndarray, local: np.ndarray) -> int | None:
        if self.filter.initialised:
            inside = self.filter.position_gate(world[:, :2])
            if not inside.any():
                return None
            d = self.filter.mahalanobis2(world[:, :2])
        else:
            d = np.linalg.norm(local[:, :2] - np.asarray(self.cfg.prior_local_xy)[None], axis=1)
            inside = d <= self.cfg.acquire_radius_m
            if not inside.any():
                return None
        d = np.where(inside, d, np.inf)
        return int(np.argmin(d))
