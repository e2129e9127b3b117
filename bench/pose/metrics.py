"""The pose study's metrics, each a pure function of arrays (documented definitions).

Errors (per frame t with an estimate and a ground truth): ``|dx|``, ``|dy|`` (in the frame the
poses are given in: the follower's frame for local, the world for global), position
``sqrt(dx^2 + dy^2)`` and heading ``|wrap(yaw_est - yaw_true)|`` in degrees; summarised by mean,
P95 and P99. Frames without an estimate are left out and counted; when no frame has one the
errors are ``None`` with ``"defined": false`` and the reason.

Jitter (frame-to-frame deviation): the part of the estimate's step between consecutive frames
that the true motion does not explain,

    j_pos(t) = || (p_est(t) - p_est(t-1)) - (p_true(t) - p_true(t-1)) ||
    j_yaw(t) = | wrap((yaw_est(t) - yaw_est(t-1)) - (yaw_true(t) - yaw_true(t-1))) |

over pairs of consecutive frames that both have an estimate; P95 and P99 (and the mean).
A constant bias has zero jitter; noise of sigma per frame gives about ``sigma * sqrt(2)``.

Calibration: each vehicle-class detection is *correct* when it matches a ground-truth vehicle
(greedy by score, BEV IoU >= ``iou_threshold``, each truth matched once). Scores are binned in
``n_bins`` equal-width bins on [0, 1]; ``ECE = sum_b (n_b / N) |accuracy_b - confidence_b|``.

Gating, for each tau: AP of the vehicle class over the sequence frames keeping detections with
score >= tau (the devkit metric of :mod:`bench.eval.kitti_ap`); the % of frames in which the leader
is visible but its confidence (the best score of a detection matching the true leader at BEV IoU
>= ``iou_threshold``; 0 if none) is below tau; the false-positive rate: the share of kept
vehicle detections matching no ground-truth vehicle, FP / (TP + FP) (``None`` when none is kept).

Re-locking after occlusion: an occlusion event is a maximal run of frames in which the leader is
occluded (ground truth); it ends at frame ``b``, the first visible frame. The track has re-locked
at the first frame ``k >= b`` from which, for ``hold`` consecutive frames, a detection was
accepted and the filtered position error is <= ``pos_tol_m`` and the heading error <=
``yaw_tol_deg``. Time to re-lock ``(k - b) * dt``; success when ``k - b <= max_frames``;
mean and max over the successful events; success rate over all events (0 % when none re-locks).

Latency: per stage (LiDAR I/O, detector, pose decode, controller) and end to end, the mean,
median and P90 in ms and the FPS ``1000 / mean``; the end-to-end frame rate is frames over the
wall time of the whole loop.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch

from bench.geometry.iou import bev_iou
from bench.pose.ego import wrap


def summary(values: np.ndarray) -> dict[str, float | int | None]:
    """Mean, P95, P99 and count of a 1-D array (``None`` statistics when it is empty)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean": None, "p95": None, "p99": None, "n": 0}
    return {"mean": float(v.mean()), "p95": float(np.percentile(v, 95)),
            "p99": float(np.percentile(v, 99)), "n": int(v.size)}


def _valid(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.isfinite(est).all(axis=1) & np.isfinite(truth).all(axis=1)


def pose_errors(est: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> dict[str, Any]:
    """Errors of poses ``est`` against ``truth`` (T, 3) ``(x, y, yaw)`` over frames in ``mask``."""
    ok = _valid(est, truth) & (np.ones(len(est), bool) if mask is None else np.asarray(mask, bool))
    n_total = int(len(est) if mask is None else np.asarray(mask, bool).sum())
    d = est[ok] - truth[ok]
    out: dict[str, Any] = {"frames": n_total, "frames_with_estimate": int(ok.sum())}
    if not ok.any():
        out.update({"defined": False, "reason": "no frame has an estimate (leader never tracked)",
                    "x_m": summary([]), "y_m": summary([]), "position_m": summary([]),
                    "heading_deg": summary([])})
        return out
    out.update({"defined": True, "x_m": summary(np.abs(d[:, 0])), "y_m": summary(np.abs(d[:, 1])),
                "position_m": summary(np.hypot(d[:, 0], d[:, 1])),
                "heading_deg": summary(np.rad2deg(np.abs(wrap(d[:, 2]))))})
    return out


def jitter(est: np.ndarray, truth: np.ndarray) -> dict[str, Any]:
    """Frame-to-frame deviation (module docstring) of ``est`` against ``truth`` (T, 3)."""
    ok = _valid(est, truth)
    pair = ok[1:] & ok[:-1]
    de, dt = np.diff(est, axis=0)[pair], np.diff(truth, axis=0)[pair]
    if not pair.any():
        return {"defined": False, "reason": "no two consecutive frames with an estimate",
                "position_m": summary([]), "heading_deg": summary([])}
    dev = de - dt
    return {"defined": True, "position_m": summary(np.hypot(dev[:, 0], dev[:, 1])),
            "heading_deg": summary(np.rad2deg(np.abs(wrap(dev[:, 2]))))}


def match_detections(boxes: torch.Tensor, scores: torch.Tensor, gt: torch.Tensor,
                     iou_threshold: float = 0.5) -> np.ndarray:
    """Greedy matching by descending score: (K,) bool, True where detection k takes a truth
    (BEV IoU >= threshold, each truth once). boxes (K, 7), scores (K,), gt (M, 7), LiDAR frame."""
    k = boxes.shape[0]
    correct = np.zeros(k, dtype=bool)
    if k == 0 or gt.shape[0] == 0:
        return correct
    iou = bev_iou(boxes.double(), gt.double()).cpu().numpy()
    taken = np.zeros(gt.shape[0], dtype=bool)
    for i in np.argsort(-scores.detach().cpu().numpy(), kind="stable"):  # K is a handful per frame
        cand = np.where(taken, -1.0, iou[i])
        j = int(np.argmax(cand))
        if cand[j] >= iou_threshold:
            correct[i], taken[j] = True, True
    return correct


def ece(scores: np.ndarray, correct: np.ndarray, n_bins: int = 10) -> dict[str, Any]:
    """Expected calibration error and the reliability table (bins on [0, 1])."""
    s = np.clip(np.asarray(scores, np.float64), 0.0, 1.0)
    c = np.asarray(correct, bool)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    idx = np.clip(np.digitize(s, edges[1:-1], right=False), 0, n_bins - 1)
    counts = np.bincount(idx, minlength=n_bins)
    conf = np.bincount(idx, weights=s, minlength=n_bins)
    acc = np.bincount(idx, weights=c.astype(np.float64), minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        conf_m, acc_m = conf / counts, acc / counts
    bins = [{"lo": float(edges[b]), "hi": float(edges[b + 1]), "count": int(counts[b]),
             "confidence": float(conf_m[b]) if counts[b] else None,
             "accuracy": float(acc_m[b]) if counts[b] else None} for b in range(n_bins)]
    if s.size == 0:
        return {"ece": None, "defined": False, "reason": "no vehicle detections", "n": 0, "bins": bins}
    nz = counts > 0
    value = float(np.sum(counts[nz] / s.size * np.abs(acc_m[nz] - conf_m[nz])))
    return {"ece": value, "defined": True, "n": int(s.size), "bins": bins}


def event_spans(flags: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of True in (T,) bool as half-open ``(start, end)`` frame ranges."""
    f = np.concatenate([[False], np.asarray(flags, bool), [False]]).astype(np.int8)
    d = np.diff(f)
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def relock(occluded: np.ndarray, locked: np.ndarray, est: np.ndarray, truth: np.ndarray,
           dt: float = 0.1, pos_tol_m: float = 0.5, yaw_tol_deg: float = 10.0, hold: int = 3,
           max_frames: int = 20) -> dict[str, Any]:
    """Re-lock statistics (module docstring). occluded, locked: (T,) bool; est, truth: (T, 3)."""
    T = len(occluded)
    good = np.asarray(locked, bool) & _valid(est, truth)
    d = est - truth
    with np.errstate(invalid="ignore"):
        good &= (np.hypot(d[:, 0], d[:, 1]) <= pos_tol_m) & (np.rad2deg(np.abs(wrap(d[:, 2]))) <= yaw_tol_deg)
    # held[k]: good for frames k .. k+hold-1 (all inside the sequence).
    win = np.lib.stride_tricks.sliding_window_view(np.concatenate([good, np.zeros(hold - 1, bool)]), hold)
    held = win.all(axis=1)
    events = []
    for start, end in event_spans(occluded):  # a few events per sequence
        if end >= T:
            events.append({"start": start, "end": end, "relocked": False, "time_s": None,
                           "reason": "sequence ends occluded"})
            continue
        after = np.flatnonzero(held[end:])
        k = int(after[0]) if after.size else None
        ok = k is not None and k <= max_frames
        events.append({"start": start, "end": end, "relocked": ok,
                       "time_s": float(k * dt) if ok else None})
    times = [e["time_s"] for e in events if e["relocked"]]
    return {"events": len(events), "success_rate": (len(times) / len(events)) if events else None,
            "mean_s": float(np.mean(times)) if times else None,
            "max_s": float(np.max(times)) if times else None,
            "criteria": {"pos_tol_m": pos_tol_m, "yaw_tol_deg": yaw_tol_deg, "hold_frames": hold,
                         "max_s": max_frames * dt},
            "per_event": events}


def leader_confidence(frame_scores: Sequence[np.ndarray], frame_match_leader: Sequence[np.ndarray]) -> np.ndarray:
    """(T,) best score of a detection matching the true leader in each frame (0 where none)."""
    out = np.zeros(len(frame_scores))
    for t, (s, m) in enumerate(zip(frame_scores, frame_match_leader)):
        if np.any(m):
            out[t] = float(np.max(np.asarray(s)[np.asarray(m, bool)]))
    return out


def gating_rows(taus: Sequence[float], scores: np.ndarray, correct: np.ndarray,
                leader_conf: np.ndarray, visible: np.ndarray,
                ap_at: Mapping[float, float | None] | None = None) -> list[dict[str, Any]]:
    """Gating table rows: tau, AP (given per tau by the caller, from the devkit metric), % of
    visible frames with leader confidence below tau, FP rate among kept vehicle detections."""
    rows = []
    vis = np.asarray(visible, bool)
    for tau in taus:
        kept = np.asarray(scores) >= tau
        n_kept = int(kept.sum())
        fp = int((kept & ~np.asarray(correct, bool)).sum())
        rows.append({"tau": float(tau), "ap": None if ap_at is None else ap_at.get(tau),
                     "pct_frames_below_tau": float(100.0 * np.mean(leader_conf[vis] < tau)) if vis.any() else None,
                     "fp_rate": fp / n_kept if n_kept else None, "kept_detections": n_kept})
    return rows


def latency(stage_ms: Mapping[str, np.ndarray], wall_s: float, frames: int) -> dict[str, Any]:
    """Latency summary per stage (ms arrays of equal length) plus the end-to-end total."""
    out: dict[str, Any] = {}
    total = None
    for name, v in stage_ms.items():
        v = np.asarray(v, np.float64)
        total = v.copy() if total is None else total + v
        out[name] = _lat(v)
    if total is not None:
        out["end_to_end"] = _lat(total)
    out["frame_rate_fps"] = frames / wall_s if wall_s > 0 else None
    return out


def _lat(v: np.ndarray) -> dict[str, float | None]:
    if v.size == 0:
        return {"mean_ms": None, "median_ms": None, "p90_ms": None, "fps": None}
    mean = float(v.mean())
    return {"mean_ms": mean, "median_ms": float(np.median(v)), "p90_ms": float(np.percentile(v, 90)),
            "fps": 1000.0 / mean if mean > 0 else None}
