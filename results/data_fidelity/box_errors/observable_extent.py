"""How much of each Car's size its own points show: the extent of the points inside each labelled
box against the label's l, w, h (slope and correlation, as bench.eval.box_errors' ``response``).

A detector can follow a size from the points only as far as the points show it. For every Car of
the split with at least ``--min-points`` points in its box (enlarged by 5 cm sideways and 10 cm
above, its lowest 15 cm left out so road returns do not count), this measures the points' extent
along the car's length and width axes and the height of its highest point above the box bottom.

    python results/data_fidelity/box_errors/observable_extent.py data/synth_hdl64_10hz_n800_s0 val \
        results/data_fidelity/box_errors/observable_extent_val.json
"""
from __future__ import annotations

import sys

import numpy as np

from bench.data.dataset import KittiDataset
from bench.eval.box_errors import response
from bench.io_atomic import atomic_write_json


def extents(ds: KittiDataset, min_points: int) -> tuple[np.ndarray, np.ndarray]:
    """(M, 7) label boxes of the Cars and (M, 7) the same rows with l, w, h replaced by what
    their points show."""
    labels, shown = [], []
    for i in range(len(ds)):
        s = ds[i]
        pts, boxes = s.points.numpy()[:, :3].astype(np.float64), s.boxes.numpy().astype(np.float64)
        for b in boxes[s.labels.numpy() == 0]:            # 0: Car, the dataset's first class
            d = pts - b[:3]
            c, sn = np.cos(b[6]), np.sin(b[6])
            u, v = d[:, 0] * c + d[:, 1] * sn, -d[:, 0] * sn + d[:, 1] * c
            inside = (np.abs(u) < b[3] / 2 + 0.05) & (np.abs(v) < b[4] / 2 + 0.05) & \
                (d[:, 2] > -b[5] / 2 + 0.15) & (d[:, 2] < b[5] / 2 + 0.10)
            if inside.sum() < min_points:
                continue
            row = b.copy()
            row[3], row[4], row[5] = np.ptp(u[inside]), np.ptp(v[inside]), d[inside, 2].max() + b[5] / 2
            labels.append(b)
            shown.append(row)
    return np.array(labels), np.array(shown)


def main(argv: list[str]) -> None:
    root, split, out = argv[0], argv[1], argv[2]
    min_points = int(argv[3]) if len(argv) > 3 else 20
    ds = KittiDataset(root, split, fov_only=True)
    gt, shown = extents(ds, min_points)
    rec = {"root": root, "split": split, "min_points": min_points, "cars": len(gt),
           "response": response(shown, gt),
           "shown_minus_label_p10_p50_p90": {c: [float(x) for x in np.percentile(shown[:, k] - gt[:, k], (10, 50, 90))]
                                             for c, k in (("l", 3), ("w", 4), ("h", 5))}}
    atomic_write_json(out, rec)
    for c in ("l", "w", "h"):
        r = rec["response"][c]
        print(f"{c}: slope {r['slope']:.2f}, corr {r['corr']:.2f}; shown - label p10/p50/p90 "
              + " / ".join(f"{x:+.2f}" for x in rec["shown_minus_label_p10_p50_p90"][c]))


if __name__ == "__main__":
    main(sys.argv[1:])
