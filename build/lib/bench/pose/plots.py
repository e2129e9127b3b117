"""Plots of one pose-study run: estimated vs true trajectory, error over time with the occlusion
spans shaded, and the reliability diagram of the vehicle-class confidence. PNGs, written
atomically (matplotlib's Agg backend, no display needed)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from bench.io_atomic import atomic_path  # noqa: E402
from bench.pose.ego import wrap  # noqa: E402


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def trajectory(path: Path, follower: np.ndarray, leader: np.ndarray, est: np.ndarray, meas: np.ndarray,
               title: str) -> Path:
    """World-frame tracks (T, 3): follower, true leader, filtered and raw estimates."""
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(follower[:, 0], follower[:, 1], color="0.6", lw=1.5, label="follower (truth)")
    ax.plot(leader[:, 0], leader[:, 1], "k-", lw=2, label="leader (truth)")
    ax.plot(meas[:, 0], meas[:, 1], ".", color="tab:orange", ms=3, label="raw detections")
    ax.plot(est[:, 0], est[:, 1], "-", color="tab:blue", lw=1.2, label="filtered estimate")
    ax.set_aspect("equal")
    ax.set_xlabel("x world (m)")
    ax.set_ylabel("y world (m)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def error_over_time(path: Path, t: np.ndarray, est_local: np.ndarray, truth_local: np.ndarray,
                    meas_local: np.ndarray, spans: list[tuple[int, int]], title: str) -> Path:
    """Position and heading error per frame (follower frame), occlusion spans shaded."""
    fig, (a, b) = plt.subplots(2, 1, figsize=(7, 4.5), sharex=True)
    for ax in (a, b):
        for s, e in spans:
            ax.axvspan(t[s], t[min(e, len(t) - 1)], color="tab:red", alpha=0.15, lw=0)
    for arr, style, lab in ((meas_local, ".", "raw"), (est_local, "-", "filtered")):
        d = arr - truth_local
        a.plot(t, np.hypot(d[:, 0], d[:, 1]), style, ms=3, lw=1, label=lab)
        b.plot(t, np.rad2deg(np.abs(wrap(d[:, 2]))), style, ms=3, lw=1, label=lab)
    a.set_ylabel("position error (m)")
    b.set_ylabel("heading error (deg)")
    b.set_xlabel("time (s); shaded: leader occluded")
    a.set_title(title)
    a.legend(fontsize=8)
    return _save(fig, path)


def reliability(path: Path, calibration: dict[str, Any], title: str) -> Path:
    """Accuracy against confidence per bin, with the diagonal and the ECE in the title."""
    bins = calibration.get("bins", [])
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
    centres = [0.5 * (b["lo"] + b["hi"]) for b in bins if b["count"]]
    acc = [b["accuracy"] for b in bins if b["count"]]
    width = bins[0]["hi"] - bins[0]["lo"] if bins else 0.1
    ax.bar(centres, acc, width=width * 0.9, alpha=0.7, label="accuracy per bin")
    ece = calibration.get("ece")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("confidence")
    ax.set_ylabel("accuracy (matches a vehicle)")
    ax.set_title(f"{title}\nECE = {ece:.3f}" if ece is not None else f"{title}\nECE undefined")
    ax.legend(fontsize=8, loc="upper left")
    return _save(fig, path)
