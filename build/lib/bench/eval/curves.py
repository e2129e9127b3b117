"""Score thresholds, precision / orientation-similarity curves and AP, as the devkit computes them,
batched over frame weightings (a weighting of all ones is the plain evaluation; bootstrap
resamples are integer weightings).

* ``getThresholds``: the true-positive scores of the first pass, sorted descending, are walked
  with a recall counter that steps by 1 / (N_SAMPLE_PTS - 1) = 1/40; score i is taken when its
  recall (i + 1) / n_gt is at least as close to the counter as the next one's, or when it is the
  last. Because that test is monotone in i, the m-th threshold is the first index at or after the
  previous one + 1 where it holds; we find it from ``cur * n_gt - 1.5`` and check the neighbours
  with the devkit's own floating-point expression, so the choice is bit-for-bit the devkit's.
* precision[m] = TP / (TP + FP) and aos[m] = similarity / (TP + FP) at threshold m (zero past the
  last threshold), then max-interpolated: value[m] = max(value[m:]).
* AP R11 = mean of the curve at sample points 0, 4, ..., 40 (recall 0, 0.1, ..., 1), as
  ``evaluate_object_3d_offline`` prints it; AP R40 = mean at points 1..40 (recall 1/40 .. 1, no
  recall 0), as the 2019 devkit and OpenPCDet's ``get_mAP_R40``.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix

from bench.eval.matching import ClassStats

N_SAMPLE_PTS = 41
_B_CHUNK = 256  # weightings per chunk: bounds the (levels, B) buffers


def recall_steps() -> np.ndarray:
    """The devkit's ``current_recall`` before each push: 0, then repeated ``+= 1/40`` in double."""
    out = np.zeros(N_SAMPLE_PTS + 1)
    step = 1.0 / (N_SAMPLE_PTS - 1.0)
    for m in range(1, len(out)):
        out[m] = out[m - 1] + step
    return out


_CUR = recall_steps()


def thresholds(scores: np.ndarray, counts: np.ndarray, n_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched ``getThresholds``.

    Args:
        scores: (T,) true-positive scores sorted descending.
        counts: (B, T) how often each score occurs in each weighting (1 for the plain evaluation).
        n_gt: (B,) valid ground truth of each weighting.
    Returns:
        (B, 41) thresholds and (B, 41) bool which of them exist.
    """
    B, T = counts.shape
    thr = np.zeros((B, N_SAMPLE_PTS))
    ok = np.zeros((B, N_SAMPLE_PTS), bool)
    if T == 0:
        return thr, ok
    cum = np.cumsum(counts, axis=1)                 # expanded end positions
    n_exp = cum[:, -1]
    n = np.where(n_gt > 0, n_gt, 1).astype(np.float64)
    start = np.zeros(B, np.int64)
    offsets = np.arange(B)[:, None] * (n_exp.max() + 1)
    flat_cum = (cum + offsets).ravel()
    for m in range(N_SAMPLE_PTS):
        active = (start < n_exp) & (n_gt > 0)
        if not active.any():
            break
        cur = _CUR[m]
        base = np.floor(cur * n - 1.5).astype(np.int64)
        cand = base[:, None] + np.arange(-1, 3)[None, :]            # (B, 4) window around the crossing
        cand = np.clip(cand, 0, np.maximum(n_exp - 1, 0)[:, None])
        last = cand == (n_exp - 1)[:, None]
        left = (cand + 1) / n[:, None]
        right = np.where(last, left, (cand + 2) / n[:, None])
        push = last | ~((right - cur) < (cur - left))
        first = np.where(push.any(1), cand[np.arange(B), np.argmax(push, axis=1)], n_exp - 1)
        idx = np.minimum(np.maximum(start, first), n_exp - 1)
        src = np.searchsorted(flat_cum, (idx + offsets[:, 0]), side="right") - np.arange(B) * T
        src = np.clip(src, 0, T - 1)
        thr[active, m] = scores[src[active]]
        ok[active, m] = True
        start = np.where(active, idx + 1, start)
    return thr, ok


def curves(stats: ClassStats, weights: np.ndarray | None, with_aos: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Max-interpolated precision (and AOS) curves.

    Args:
        weights: (B, F) frame weights, or None for the plain evaluation (B = 1).
    Returns:
        (B, 41) precision and (B, 41) orientation similarity (None unless ``with_aos``).
    """
    n_frames = len(stats.n_gt)
    if weights is None:
        weights = np.ones((1, n_frames))
    order = np.argsort(-stats.tp_score, kind="stable")
    scores, frames = stats.tp_score[order], stats.tp_frame[order]
    prec_parts, aos_parts = [], []
    for lo in range(0, len(weights), _B_CHUNK):
        w = weights[lo:lo + _B_CHUNK]
        thr, ok = thresholds(scores, w[:, frames], w @ stats.n_gt)
        steps = [stats.d_tp, stats.d_fp] + ([stats.d_sim] if with_aos else [])
        tp, fp, *sim = _sums_at(stats, steps, w, thr, ok)
        denom = tp + fp
        safe = np.where(denom > 0, denom, 1.0)
        prec_parts.append(_max_interpolate(np.where(ok & (denom > 0), tp / safe, 0.0)))
        if with_aos:
            aos_parts.append(_max_interpolate(np.where(ok & (denom > 0), sim[0] / safe, 0.0)))
    return np.concatenate(prec_parts), (np.concatenate(aos_parts) if with_aos else None)


def _sums_at(stats: ClassStats, steps: list[np.ndarray], w: np.ndarray, thr: np.ndarray,
             ok: np.ndarray) -> list[np.ndarray]:
    """For each step array (K,), the weighted sums of the steps with ``break_score >= thr[b, m]``.

    All weightings' thresholds are pooled into one ascending list; each break falls into the
    bin of thresholds it counts toward, per-(frame, bin) sums form a sparse matrix, and one
    sparse product with the weights plus a suffix sum over bins gives every total: the cost is
    one pass over the breaks per weighting inside the sparse product, not a Python loop.
    """
    levels = np.unique(thr[ok]) if ok.any() else np.zeros(0)
    n_bins = len(levels) + 1
    # a break at score s counts for every threshold <= s: levels[:bin]
    bins = np.searchsorted(levels, stats.break_score, side="right")
    pos = np.searchsorted(levels, thr)                  # index of each threshold in levels
    out = []
    for d in steps:
        agg = coo_matrix((d, (bins, stats.break_frame)), shape=(n_bins, len(stats.n_gt))).tocsr()
        per_bin = np.asarray(agg @ w.T)                   # (n_bins, B)
        suffix = np.cumsum(per_bin[::-1], axis=0)[::-1]   # suffix[q] = sum over bins >= q
        val = np.take_along_axis(suffix.T, np.minimum(pos + 1, n_bins - 1), axis=1)
        out.append(np.where(ok & (pos + 1 < n_bins), val, 0.0) if n_bins > 1 else np.zeros_like(thr))
    return out


def _max_interpolate(curve: np.ndarray) -> np.ndarray:
    """value[m] = max(value[m:]) along the last axis."""
    return np.maximum.accumulate(curve[:, ::-1], axis=1)[:, ::-1]


def average_precision(curve: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, 41) curves -> (R11, R40) APs in percent, each (B,)."""
    return curve[:, 0::4].sum(1) / 11 * 100, curve[:, 1:].sum(1) / 40 * 100
