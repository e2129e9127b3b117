"""Bootstrap over frames: resample weights and percentile intervals.

A resample draws F frames with replacement; we represent it by how often each frame is drawn
(an integer weight, multinomial(F, 1/F) for each frame), so a resampled metric is a weighted
recount of per-frame statistics (see :func:`bench.eval.curves.curves`): the AP of weight vector
w equals the devkit's AP on the frame list in which frame f appears w[f] times.
"""
from __future__ import annotations

import numpy as np

CONFIDENCE = 0.95


def resample_weights(num_frames: int, resamples: int, seed: int = 0) -> np.ndarray | None:
    """(resamples, num_frames) float64 draw counts, seeded (numpy PCG64); None if either is 0."""
    if resamples <= 0 or num_frames <= 0:
        return None
    rng = np.random.default_rng(seed)
    return rng.multinomial(num_frames, np.full(num_frames, 1.0 / num_frames), size=resamples).astype(np.float64)


def percentile_interval(values: np.ndarray, confidence: float = CONFIDENCE) -> list[float]:
    """[low, high] percentiles of bootstrap ``values`` (B,) enclosing ``confidence`` of them."""
    lo, hi = np.percentile(values, [100 * (1 - confidence) / 2, 100 * (1 + confidence) / 2])
    return [float(lo), float(hi)]
