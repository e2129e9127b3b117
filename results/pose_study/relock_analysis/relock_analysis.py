"""Why a tracker does or does not re-lock after the occlusion: per run, from the pose study's traces.

    python results/pose_study/relock_analysis/relock_analysis.py RESULTS_DIR DATA_DIR [tau]   # repo root

Reads ``RESULTS_DIR/runs/pose_<model>_s<seed>/<path>_trace.npz`` and the cached sequences under
``DATA_DIR/pose_sequences/``. Prints, per model, seed and path: the median of the detector's best
score on the leader (``leader_conf``, whatever the tracker did) in visible frames with the leader
12-15 m and 17-19 m ahead; after the occlusion, how many of the first 20 visible frames score the
leader at ``tau`` (default 0.5) or more; and which object each frame the tracker accepted in those
20 frames was nearest to (``L`` the leader, ``carK`` another car, ``FP`` nothing within 1.5 m),
with the filtered estimate's position error.
"""
from __future__ import annotations

import glob
import sys
from pathlib import Path

import numpy as np

from bench.pose.sequences import load_sequence


def nearest(truth, frame: int, xy: np.ndarray) -> str:
    cars = truth.cars_in(frame)
    d = np.hypot(cars[:, 0] - xy[0], cars[:, 1] - xy[1])
    j = int(np.argmin(d))
    if d[j] > 1.5:
        return "FP"
    return "L" if np.allclose(cars[j, :2], truth.leader_box[frame, :2]) else f"car{j}"


def main(results_dir: str, data_dir: str, tau: float = 0.5) -> None:
    seqs = {Path(p).name.split("_")[0]: load_sequence(p) for p in glob.glob(f"{data_dir}/pose_sequences/*")}
    for trace in sorted(glob.glob(f"{results_dir}/runs/pose_*_s*/*_trace.npz")):
        run, path = Path(trace).parent.name, Path(trace).name.split("_")[0]
        z, truth = np.load(trace), seqs[path].truth
        gap = np.hypot(truth.leader_local[:, 0], truth.leader_local[:, 1])
        visible = ~truth.occluded
        conf = z["leader_conf"]
        med = {r: float(np.nanmedian(conf[visible & (gap >= r[0]) & (gap <= r[1])])) for r in ((12, 15), (17, 19))}
        after = int(np.flatnonzero(truth.occluded)[-1]) + 1
        window = range(after, after + 20)
        err = np.hypot(*(z["est_local"][:, :2] - truth.leader_local[:, :2]).T)
        accepted = [f"{i}:{nearest(truth, i, z['meas_local'][i, :2])}({z['score'][i]:.2f},{err[i]:.1f}m)"
                    for i in window if z["locked"][i]]
        print(f"{run} {path}: leader score median 12-15 m {med[(12, 15)]:.2f}, 17-19 m {med[(17, 19)]:.2f}; "
              f"frames {after}-{after + 19}: leader >= {tau} in {int((conf[list(window)] >= tau).sum())}; "
              f"accepted: {' '.join(accepted) or 'none'}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], *(float(a) for a in sys.argv[3:4]))
