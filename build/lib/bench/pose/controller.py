"""A minimal follower controller, so the latency budget includes the step that consumes the pose.

Pure pursuit on the leader's position in the follower's frame plus a gap-keeping speed law:

    curvature = 2 y / (x^2 + y^2)            (arc through the leader's position)
    speed     = clip(v_leader + k_gap (d - d_ref), 0, v_max)

where ``d`` is the distance to the leader and ``v_leader`` the filter's speed estimate.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Command:
    speed: float      # m/s
    curvature: float  # 1/m, positive turns left


@dataclass(frozen=True)
class FollowController:
    gap_ref_m: float = 8.0
    k_gap: float = 0.5
    v_max: float = 5.0

    def __call__(self, leader_local: np.ndarray, leader_speed: float) -> Command:
        """``leader_local`` (3,) the leader's pose in the follower's frame; NaN: stop."""
        x, y = float(leader_local[0]), float(leader_local[1])
        if not (np.isfinite(x) and np.isfinite(y)) or x * x + y * y < 1e-6:
            return Command(0.0, 0.0)
        d2 = x * x + y * y
        v = np.clip((leader_speed if np.isfinite(leader_speed) else 0.0)
                    + self.k_gap * (np.sqrt(d2) - self.gap_ref_m), 0.0, self.v_max)
        return Command(float(v), 2.0 * y / d2)
