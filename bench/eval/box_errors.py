"""Where 3D AP is lost: per-component errors of the detections matched to ground truth.

AP says how many boxes clear an overlap threshold, not why the others miss it. For each
ground-truth object of a class (DontCare and other classes left out) this takes the detection
of the same class and frame with the highest BEV IoU (at least ``min_bev_iou``) and reports, by
distance band, the percentiles of its errors (detection minus ground truth, z-up rows of
:mod:`bench.eval.frames`: x forward, y left, z up; yaw wrapped to (-pi/2, pi/2] so a box turned
by pi counts as the same footprint), and how many matched pairs pass 3D IoU 0.7:

* ``pass_3d``: 3D IoU >= ``iou``;
* ``pass_3d_if_vertical_exact``: 3D IoU >= ``iou`` once the detection's z and height are set to
  the ground truth's (so the footprint alone decides);
* ``pass_3d_if_footprint_exact``: ... once x, y, l, w, yaw are set to the ground truth's (so
  the vertical extent alone decides).

The gap between ``pass_3d`` and each of the other two says how much of the 3D shortfall the
vertical extent and the footprint cause. ``response`` says, for z and the three sizes, whether the
detector follows the ground truth at all or predicts about one value for every object: the slope
of the least-squares line of detection on ground truth (1: a ground-truth difference of 10 cm
moves the detection 10 cm; 0: a constant) and the correlation of the two. Errors narrow in
percentile terms only as far as the slope rises, so a size with a slope near 0 after long
training has not been learned from the points. ``python -m bench.eval.box_errors GT_DIR PRED_DIR``
prints the table; :func:`box_errors` returns it as a dict (the loop stores it in metrics.json).
"""
from __future__ import annotations

import argparse
from typing import Sequence

import numpy as np

from bench.data.types import KittiObjects
from bench.eval.frames import box_overlap, flatten, frame_pairs
from bench.eval.label_files import load_dirs
from bench.io_atomic import atomic_write_json

COMPONENTS = ("x", "y", "z", "l", "w", "h", "yaw")
RESPONSE = ("z", "l", "w", "h")
BANDS = ((0.0, 20.0), (20.0, 40.0), (40.0, float("inf")))
PERCENTILES = (10, 50, 90)


def matched_pairs(gt: Sequence[KittiObjects], pred: Sequence[KittiObjects], cls: str,
                  min_bev_iou: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N_gt, 7) the class's ground-truth rows, (N_gt,) bool matched, (M, 7) the best-BEV-IoU
    detection of each matched one (M = matched.sum())."""
    g, d = flatten(gt, with_score=False), flatten(pred, with_score=True)
    g = g.take(np.flatnonzero(g.name == cls.lower()))
    d = d.take(np.flatnonzero(d.name == cls.lower()))
    gi, di = frame_pairs(g, d)
    iou = box_overlap(d.box[di], g.box[gi], with_height=False, criterion=-1)
    best = np.full(len(g), -1.0)
    np.maximum.at(best, gi, iou)
    # among a ground truth's pairs, the one whose IoU equals its best (first such in file order)
    hit = (iou == best[gi]) & (iou >= min_bev_iou)
    first = np.full(len(g), -1, dtype=np.int64)
    order = np.flatnonzero(hit)[::-1]
    first[gi[order]] = di[order]
    matched = first >= 0
    return g.box, matched, d.box[first[matched]]


def _wrap_half_pi(a: np.ndarray) -> np.ndarray:
    return a - np.pi * np.floor(a / np.pi + 0.5)


def response(det: np.ndarray, gt: np.ndarray) -> dict[str, dict[str, float | None]]:
    """Slope of detection on ground truth and their correlation, for each of :data:`RESPONSE`
    ((M, 7) matched rows each; None where the ground truth does not vary)."""
    out: dict[str, dict[str, float | None]] = {}
    for c in RESPONSE:
        k = COMPONENTS.index(c)
        g, d = gt[:, k] - gt[:, k].mean(), det[:, k] - det[:, k].mean()
        var_g, var_d = float((g * g).sum()), float((d * d).sum())
        cov = float((g * d).sum())
        out[c] = {"slope": cov / var_g if var_g > 0 else None,
                  "corr": cov / np.sqrt(var_g * var_d) if var_g > 0 and var_d > 0 else None}
    return out


def box_errors(gt: Sequence[KittiObjects], pred: Sequence[KittiObjects], cls: str = "Car",
               min_bev_iou: float = 0.5, iou: float = 0.7) -> dict:
    """Error percentiles and 3D pass rates of ``cls`` by distance band (see the module docstring)."""
    all_gt, matched, dbox = matched_pairs(gt, pred, cls, min_bev_iou)
    dist_all = np.hypot(all_gt[:, 0], all_gt[:, 1])
    gbox = all_gt[matched]
    err = dbox - gbox
    err[:, 6] = _wrap_half_pi(err[:, 6])
    vert = dbox.copy()
    vert[:, [2, 5]] = gbox[:, [2, 5]]
    foot = gbox.copy()
    foot[:, [2, 5]] = dbox[:, [2, 5]]
    iou3d = box_overlap(dbox, gbox, True, -1)
    iou_v = box_overlap(vert, gbox, True, -1)
    iou_f = box_overlap(foot, gbox, True, -1)
    dist = np.hypot(gbox[:, 0], gbox[:, 1])
    out = {"class": cls, "min_bev_iou": min_bev_iou, "iou": iou, "bands": []}
    for lo, hi in ((0.0, float("inf")),) + BANDS:
        m = (dist >= lo) & (dist < hi)
        n_gt = int(((dist_all >= lo) & (dist_all < hi)).sum())
        band = {"range_m": [lo, None if hi == float("inf") else hi], "ground_truth": n_gt,
                "matched": int(m.sum())}
        if m.any():
            band["error_percentiles"] = {c: [float(v) for v in np.percentile(err[m, k], PERCENTILES)]
                                         for k, c in enumerate(COMPONENTS)}
            band["pass_3d"] = float((iou3d[m] >= iou).mean())
            band["pass_3d_if_vertical_exact"] = float((iou_v[m] >= iou).mean())
            band["pass_3d_if_footprint_exact"] = float((iou_f[m] >= iou).mean())
            band["response"] = response(dbox[m], gbox[m])
        out["bands"].append(band)
    return out


def format_table(rec: dict) -> str:
    """Markdown: one row per distance band, p10 / p50 / p90 of each error and the pass rates."""
    head = ["range (m)", "GT", "matched"] + [f"{c} p10/p50/p90" for c in COMPONENTS] + \
        [f"3D>={rec['iou']}", "if z,h exact", "if x,y,l,w,yaw exact"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for b in rec["bands"]:
        lo, hi = b["range_m"]
        cells = [f"{lo:g}–{'' if hi is None else f'{hi:g}'}", str(b["ground_truth"]), str(b["matched"])]
        if "error_percentiles" in b:
            cells += ["/".join(f"{v:+.2f}" for v in b["error_percentiles"][c]) for c in COMPONENTS]
            cells += [f"{100 * b[k]:.0f} %" for k in ("pass_3d", "pass_3d_if_vertical_exact", "pass_3d_if_footprint_exact")]
        else:
            cells += ["–"] * (len(COMPONENTS) + 3)
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def format_response(rec: dict) -> str:
    """Markdown: one row per distance band, slope / correlation of detection on ground truth."""
    head = ["range (m)", "matched"] + [f"{c} slope / corr" for c in RESPONSE]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    fmt = lambda v: "–" if v is None else f"{v:.2f}"  # noqa: E731
    for b in rec["bands"]:
        lo, hi = b["range_m"]
        cells = [f"{lo:g}–{'' if hi is None else f'{hi:g}'}", str(b["matched"])]
        r = b.get("response")
        cells += [f"{fmt(r[c]['slope'])} / {fmt(r[c]['corr'])}" if r else "–" for c in RESPONSE]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m bench.eval.box_errors", description=__doc__.split("\n")[0])
    p.add_argument("gt_dir", help="KITTI label_2 folder")
    p.add_argument("pred_dir", help="folder of prediction files (16 fields a line)")
    p.add_argument("--split", default=None, help="split file of frame ids (default: every label in gt_dir)")
    p.add_argument("--cls", default="Car")
    p.add_argument("--min-bev-iou", type=float, default=0.5)
    p.add_argument("--json", default=None, help="also write the record here")
    a = p.parse_args(argv)
    _, gts, preds = load_dirs(a.gt_dir, a.pred_dir, a.split)
    rec = box_errors(gts, preds, a.cls, a.min_bev_iou)
    print(format_table(rec))
    print()
    print(format_response(rec))
    if a.json:
        atomic_write_json(a.json, rec)


if __name__ == "__main__":
    main()
