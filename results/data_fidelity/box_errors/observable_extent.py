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
import torch

from bench.data.dataset import KittiDataset
from bench.eval.box_errors import response
from bench.geometry.boxes import points_in_boxes, rotate_z
from bench.io_atomic import atomic_write_json


def _per_box(values: torch.Tensor, index: torch.Tensor, m: int, reduce: str) -> torch.Tensor:
    fill = float("-inf") if reduce == "amax" else float("inf")
    return torch.full((m,), fill, dtype=values.dtype).scatter_reduce(0, index, values, reduce)


def extents(ds: KittiDataset, min_points: int) -> tuple[np.ndarray, np.ndarray]:
    """(M, 7) label boxes of the Cars and (M, 7) the same rows with l, w, h replaced by what
    their points show."""
    labels, shown = [], []
    for i in range(len(ds)):
        s = ds[i]
        boxes = s.boxes[s.labels == 0].double()                 # 0: Car, the dataset's first class
        pts = s.points[:, :3].double()
        # the box 5 cm wider each side, 10 cm higher, its lowest 15 cm left out (road returns)
        grown = boxes.clone()
        grown[:, 3:5] += 0.1
        grown[:, 5] -= 0.05
        grown[:, 2] += 0.125
        pi, bi = points_in_boxes(pts, grown).nonzero(as_tuple=True)
        local = rotate_z((pts[pi] - boxes[bi, :3])[:, None], -boxes[bi, 6])[:, 0]   # (P, 3) in each box's frame
        m = len(boxes)
        count = torch.bincount(bi, minlength=m)
        out = boxes.clone()
        for k, col in ((3, 0), (4, 1)):
            out[:, k] = _per_box(local[:, col], bi, m, "amax") - _per_box(local[:, col], bi, m, "amin")
        out[:, 5] = _per_box(local[:, 2], bi, m, "amax") + boxes[:, 5] / 2
        keep = count >= min_points
        labels.append(boxes[keep].numpy())
        shown.append(out[keep].numpy())
    return np.concatenate(labels), np.concatenate(shown)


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
