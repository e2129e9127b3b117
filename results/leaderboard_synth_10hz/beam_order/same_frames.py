"""Are two roots the same frames in another point order? Every 37th frame: the clouds as sets of
rows (sorted), and the label files byte for byte.

    python results/leaderboard_synth_10hz/beam_order/same_frames.py OLD_ROOT NEW_ROOT
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np


def main() -> None:
    old, new = Path(sys.argv[1]) / "training", Path(sys.argv[2]) / "training"
    frames = range(0, 800, 37)
    differ = []
    for i in frames:
        a = np.fromfile(old / "velodyne" / f"{i:06d}.bin", np.float32).reshape(-1, 4)
        b = np.fromfile(new / "velodyne" / f"{i:06d}.bin", np.float32).reshape(-1, 4)
        same_points = np.array_equal(a[np.lexsort(a.T[::-1])], b[np.lexsort(b.T[::-1])])
        same_order = len(a) == len(b) and np.array_equal(a, b)
        same_labels = (old / "label_2" / f"{i:06d}.txt").read_bytes() == (new / "label_2" / f"{i:06d}.txt").read_bytes()
        if not (same_points and same_labels) or same_order:
            differ.append((i, same_points, same_labels, same_order))
    print(f"{len(frames)} frames compared; point sets and labels equal, order different in all but "
          f"{len(differ)}: {differ}")


if __name__ == "__main__":
    main()
