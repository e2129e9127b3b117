"""KITTI average precision, computed as the official devkit (``evaluate_object_3d_offline.cpp``) does.

Entry point: :func:`evaluate` (label sets in memory) and :func:`bench.eval.label_files.evaluate_dirs`
(KITTI label folders). What is computed, per class (Car, Pedestrian, Cyclist) and difficulty:

* ground truth: easy / moderate / hard keep objects with 2D height >= 40 / 25 / 25 px,
  occlusion <= 0 / 1 / 2, truncation <= 0.15 / 0.30 / 0.50; other objects of the class, and the
  neighbour classes (Van for Car, Person_sitting for Pedestrian), are *ignored*: a detection
  matched to one is neither a true nor a false positive, and they are not misses;
* detections under the level's minimum height (40 / 25 / 25 px) are ignored, whatever their
  class; unmatched detections inside a DontCare region (overlap over the detection's own area
  above the minimum overlap, with the metric's overlap) are not false positives;
* minimum overlaps 0.7 / 0.5 / 0.5 (Car / Pedestrian / Cyclist) for every metric, or with
  ``relaxed=True`` additionally 0.5 / 0.25 / 0.25 for BEV and 3D (reported under "relaxed");
* score thresholds from the matched detections' scores (``getThresholds``, 41 recall positions),
  precision max-interpolated, AP at 11 points (R11: recall 0, 0.1, .., 1) and at 40 (R40:
  recall 1/40 .. 1); metrics 2D ``bbox``, ``aos`` (orientation similarity on the bbox matching),
  ``bev`` and ``3d``. How the matching is vectorized: :mod:`bench.eval.matching`; curves and
  thresholds: :mod:`bench.eval.curves`.

Result (JSON-ready; values in percent, rounded to 4 decimals)::

    {"Car": {"bbox": {"R11": {"easy": 90.1, "moderate": .., "hard": ..}, "R40": {..}},
             "aos": {..}, "bev": {..}, "3d": {..}},
     "Pedestrian": {..}, "Cyclist": {..},
     "intervals": {"Car": {"bbox": {"R11": {"easy": [lo, hi], ..}, ..}, ..}, ..},   # bootstrap > 0
     "relaxed": {"Car": {"bev": {..}, "3d": {..}}, .., "intervals": {..}},          # relaxed=True
     "meta": {"frames": F, "bootstrap": B, "seed": S, "confidence": 0.95, "ignored_predictions": {..}}}

``null`` marks a class with no valid ground truth at that difficulty (the devkit prints 0 there,
or nothing when the class is never detected), and ``aos`` is ``null`` everywhere when a
prediction has alpha = -10 (the devkit's "no orientation" marker). A class that is never
predicted gets AP 0 (the devkit skips it).

Intervals (``intervals``): a percentile bootstrap over frames. Each of ``bootstrap`` resamples
draws F frames with replacement (seeded); its AP is exactly the devkit's AP on the resampled
frame list - duplicated frames contribute their matches twice, the score thresholds are
recomputed from the resample's matched scores and its ground-truth count - evaluated as an
integer reweighting of the per-frame statistics, so no matching is redone. The interval is the
2.5th and 97.5th percentile of the resampled APs.
"""
from __future__ import annotations

import warnings
from typing import Sequence

import numpy as np

from bench.data.kitti import select
from bench.data.types import CLASS_NAMES, KittiObjects
from bench.eval.bootstrap import CONFIDENCE, percentile_interval, resample_weights
from bench.eval.curves import average_precision, curves
from bench.eval.frames import METRICS, FlatObjects, flatten, frame_pairs, pair_overlap
from bench.eval.matching import class_stats

DIFFICULTIES = ("easy", "moderate", "hard")
MIN_OVERLAP = {"bbox": {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5},
               "bev": {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5},
               "3d": {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}}
RELAXED_OVERLAP = {"bev": {"Car": 0.5, "Pedestrian": 0.25, "Cyclist": 0.25},
                   "3d": {"Car": 0.5, "Pedestrian": 0.25, "Cyclist": 0.25}}
KITTI_NAMES = ("car", "van", "truck", "pedestrian", "person_sitting", "cyclist", "tram", "misc", "dontcare")
"""Class names a KITTI label may carry; other prediction names are dropped with a warning."""


def evaluate(gt: Sequence[KittiObjects], pred: Sequence[KittiObjects],
             classes: Sequence[str] = CLASS_NAMES, relaxed: bool = False,
             bootstrap: int = 200, seed: int = 0) -> dict:
    """KITTI AP of predictions against ground truth, frame by frame (``gt[i]`` pairs ``pred[i]``).

    Args:
        gt: per frame the ground-truth label (camera frame, as read from ``label_2``).
        pred: per frame the predictions; ``score`` must be set (or the frame empty).
        classes: evaluated classes, a subset of Car, Pedestrian, Cyclist.
        relaxed: also report BEV / 3D at the relaxed overlaps (0.5 / 0.25 / 0.25).
        bootstrap: resamples for the 95% intervals (0: none).
        seed: the resampling seed.
    Returns:
        the result dict described in the module docstring.
    Raises:
        ValueError: mismatched frame counts, unknown classes, or a prediction with a non-finite
            or negative size or score (naming frame and row).
    """
    if len(gt) != len(pred):
        raise ValueError(f"evaluate: {len(gt)} ground-truth frames but {len(pred)} prediction frames")
    for c in classes:
        if c not in MIN_OVERLAP["bbox"]:
            raise ValueError(f"evaluate: class {c!r} has no KITTI minimum overlap; use a subset of {CLASS_NAMES}")
    pred, dropped = _checked_predictions(pred)
    g, d = flatten(gt, with_score=False), flatten(pred, with_score=True)
    with_aos = not np.any(d.alpha == -10)
    weights = resample_weights(len(gt), bootstrap, seed)

    overlaps = {"bbox": MIN_OVERLAP["bbox"], "bev": MIN_OVERLAP["bev"], "3d": MIN_OVERLAP["3d"]}
    result: dict = {}
    intervals: dict = {}
    prepared = _Prepared(g, d)
    n_gt: dict[str, dict[str, int]] = {}
    _fill(result, intervals, prepared, classes, overlaps, with_aos, weights, n_gt)
    small = _warn_small_ground_truth(n_gt)
    if relaxed:
        rel, rel_int = {}, {}
        _fill(rel, rel_int, prepared, classes, RELAXED_OVERLAP, False, weights)
        result["relaxed"] = rel
        if weights is not None:
            rel["intervals"] = rel_int
    if weights is not None:
        result["intervals"] = intervals
    result["meta"] = {"frames": len(gt), "bootstrap": int(bootstrap) if weights is not None else 0,
                      "seed": seed, "confidence": CONFIDENCE, "ignored_predictions": dropped,
                      "aos": with_aos, "ground_truth": n_gt, "small_ground_truth": small}
    return result


MIN_GROUND_TRUTH = 41
"""Valid ground-truth objects below which AP cannot reach 100: the devkit takes one score
threshold per object, so with N <= 40 objects a perfect detector scores (N - 1) / 40 R40
(measured with :func:`evaluate`: 1 object 0.0, 2 -> 2.5, 20 -> 47.5, 40 -> 97.5, 41 -> 100)."""


def _warn_small_ground_truth(n_gt: dict[str, dict[str, int]]) -> dict[str, dict[str, int]]:
    """Warn once about (class, difficulty) cells with too few objects for AP to mean much."""
    small = {c: {d: n for d, n in per.items() if 0 < n < MIN_GROUND_TRUTH} for c, per in n_gt.items()}
    small = {c: per for c, per in small.items() if per}
    if small:
        cells = "; ".join(f"{c} {', '.join(f'{d} {n}' for d, n in per.items())}" for c, per in small.items())
        warnings.warn(f"AP on too little ground truth ({cells} objects): the devkit takes one threshold per object, "
                      f"so below {MIN_GROUND_TRUTH} objects even a perfect detector scores (N - 1) / 40 AP_R40 "
                      f"(2 objects: 2.5); evaluate more frames before reading these figures", stacklevel=3)
    return small


class _Prepared:
    """Flattened label sets plus their same-frame overlaps, computed once per metric."""

    def __init__(self, gt: FlatObjects, det: FlatObjects):
        self.gt, self.det = gt, det
        is_dc = gt.name == "dontcare"
        self.care = np.flatnonzero(~is_dc)
        self.dc = np.flatnonzero(is_dc)
        self._cache: dict = {}

    def pairs(self, metric: str):
        """Same-frame (gt, det) pairs with a positive overlap, and each detection's DontCare overlap."""
        if metric not in self._cache:
            gt_sub = self.gt.take(self.care)
            pi, pj = frame_pairs(gt_sub, self.det)
            ov = pair_overlap(self.det, gt_sub, pj, pi, metric)
            pos = ov > 0
            dc_ov = np.zeros(len(self.det))
            if len(self.dc):
                dc_sub = self.gt.take(self.dc)
                di, dj = frame_pairs(dc_sub, self.det)
                o = pair_overlap(self.det, dc_sub, dj, di, metric, criterion=0)
                np.maximum.at(dc_ov, dj, o)
            self._cache[metric] = (self.care[pi[pos]], pj[pos], ov[pos], dc_ov)
        return self._cache[metric]


def _fill(result: dict, intervals: dict, prep: _Prepared, classes, overlaps: dict, with_aos: bool,
          weights: np.ndarray | None, n_gt: dict | None = None) -> None:
    """Compute every (class, metric, difficulty) AP into ``result`` (and ``intervals``); ``n_gt``
    receives the valid ground truth of each (class, difficulty), as the 3D metric counts it."""
    for cls in classes:
        res_c, int_c = result.setdefault(cls, {}), intervals.setdefault(cls, {})
        for metric in overlaps:
            pg, pd, ov, dc_ov = prep.pairs(metric)
            names = [metric] + (["aos"] if metric == "bbox" else [])
            for n in names:
                res_c[n] = {"R11": {}, "R40": {}}
                int_c[n] = {"R11": {}, "R40": {}}
            for lvl, diff in enumerate(DIFFICULTIES):
                st = class_stats(prep.gt, prep.det, pg, pd, ov, dc_ov, cls, lvl, overlaps[metric][cls])
                has_gt = st.n_gt.sum() > 0
                if n_gt is not None and metric == "3d":
                    n_gt.setdefault(cls, {})[diff] = int(st.n_gt.sum())
                aos_here = with_aos and metric == "bbox"
                prec, aos = curves(st, None, aos_here)
                boot = curves(st, weights, aos_here) if weights is not None and has_gt else (None, None)
                for n, cur, bcur in ((metric, prec, boot[0]), ("aos", aos, boot[1])):
                    if n not in names:
                        continue
                    r11, r40 = average_precision(cur) if cur is not None else (None, None)
                    b11, b40 = average_precision(bcur) if bcur is not None else (None, None)
                    for key, val, bv in (("R11", r11, b11), ("R40", r40, b40)):
                        ok = has_gt and val is not None
                        res_c[n][key][diff] = round(float(val[0]), 4) if ok else None
                        if weights is not None:
                            int_c[n][key][diff] = ([round(v, 4) for v in percentile_interval(bv)]
                                                   if ok and bv is not None else None)


def _checked_predictions(pred: Sequence[KittiObjects]) -> tuple[list[KittiObjects], dict]:
    """Validate predictions (finite, non-negative sizes, a score) and drop unknown class names,
    warning once with their counts."""
    out, dropped = [], {}
    for i, p in enumerate(pred):
        if len(p) == 0:
            out.append(p)
            continue
        if p.score is None:
            raise ValueError(f"predictions of frame {i}: no score column")
        table = np.column_stack([p.dimensions, p.location, p.bbox, np.asarray(p.score, float),
                                 np.asarray(p.rotation_y, float), np.asarray(p.alpha, float)])
        bad = np.flatnonzero(~np.isfinite(table).all(1))
        if len(bad):
            raise ValueError(f"predictions of frame {i}, row {int(bad[0])}: non-finite value in "
                             f"{table[bad[0]].tolist()}")
        names = np.char.lower(np.asarray(p.name).astype(str))
        neg = np.flatnonzero((p.dimensions < 0).any(1) & (names != "dontcare"))
        if len(neg):
            raise ValueError(f"predictions of frame {i}, row {int(neg[0])}: negative size "
                             f"{p.dimensions[neg[0]].tolist()}")
        known = np.isin(names, KITTI_NAMES)
        if not known.all():
            for n in np.asarray(p.name)[~known]:
                dropped[str(n)] = dropped.get(str(n), 0) + 1
            p = select(p, known)
        out.append(p)
    if dropped:
        warnings.warn(f"ignored {sum(dropped.values())} predictions with unknown class names: {dropped}",
                      stacklevel=3)
    return out, dropped


def format_table(result: dict) -> str:
    """The familiar devkit / OpenPCDet text table (AP R11 and R40, easy / moderate / hard)."""
    lines = []

    def row(label, entry):
        vals = ["   n/a " if entry.get(d) is None else f"{entry[d]:7.4f}" for d in DIFFICULTIES]
        return f"{label:5s} AP:{vals[0]}, {vals[1]}, {vals[2]}"

    for key, thr_of in (("R11", "R11"), ("R40", "R40")):
        for cls, res in result.items():
            if cls in ("intervals", "relaxed", "meta"):
                continue
            thr = ", ".join(f"{MIN_OVERLAP[m][cls]:.2f}" for m in ("bbox", "bev", "3d"))
            lines.append(f"{cls} AP_{thr_of}@{thr}:")
            for metric, label in (("bbox", "bbox"), ("bev", "bev"), ("3d", "3d"), ("aos", "aos")):
                if metric in res:
                    lines.append(row(label, res[metric][key]))
            rel = result.get("relaxed", {}).get(cls)
            if rel:
                thr_r = ", ".join([f"{MIN_OVERLAP['bbox'][cls]:.2f}"] + [f"{RELAXED_OVERLAP[m][cls]:.2f}" for m in ("bev", "3d")])
                lines.append(f"{cls} AP_{thr_of}@{thr_r}:")
                for metric in ("bev", "3d"):
                    lines.append(row(metric, rel[metric][key]))
    return "\n".join(lines)


def format_intervals(result: dict) -> str:
    """The bootstrap 95% intervals of ``result`` as text, one line per class, metric and key."""
    ints = result.get("intervals")
    if not ints:
        return ""
    lines = [f"bootstrap {100 * result['meta']['confidence']:.0f}% intervals over frames "
             f"({result['meta']['bootstrap']} resamples, seed {result['meta']['seed']}):"]
    for cls, per_metric in ints.items():
        for metric, per_key in per_metric.items():
            for key, per_diff in per_key.items():
                cells = ["n/a" if per_diff.get(d) is None else f"[{per_diff[d][0]:.2f}, {per_diff[d][1]:.2f}]"
                         for d in DIFFICULTIES]
                lines.append(f"{cls:10s} {metric:4s} {key}: " + "  ".join(cells))
    return "\n".join(lines)


def pr_curves(gt: Sequence[KittiObjects], pred: Sequence[KittiObjects], classes: Sequence[str] = CLASS_NAMES,
              metrics: Sequence[str] = ("bbox", "bev", "3d"), relaxed: bool = False) -> dict:
    """The devkit's max-interpolated precision at its 41 recall positions (0, 1/40, .., 1) - the
    curves whose means are AP R11 / AP R40 - for plots.

    Returns:
        {class: {metric: {difficulty: {"recall": [41], "precision": [41]}}}} as fractions; a
        (class, difficulty) without valid ground truth is left out.
    """
    pred, _ = _checked_predictions(pred)
    prep = _Prepared(flatten(gt, with_score=False), flatten(pred, with_score=True))
    table = {**MIN_OVERLAP, **(RELAXED_OVERLAP if relaxed else {})}
    recall = np.linspace(0.0, 1.0, 41).tolist()
    out: dict = {}
    for cls in classes:
        for metric in metrics:
            pg, pd_, ov, dc_ov = prep.pairs(metric)
            for lvl, diff in enumerate(DIFFICULTIES):
                st = class_stats(prep.gt, prep.det, pg, pd_, ov, dc_ov, cls, lvl, table[metric][cls])
                if st.n_gt.sum() == 0:
                    continue
                prec, _ = curves(st, None, False)
                out.setdefault(cls, {}).setdefault(metric, {})[diff] = {"recall": recall,
                                                                        "precision": prec[0].tolist()}
    return out


__all__ = ["evaluate", "pr_curves", "format_table", "format_intervals", "MIN_OVERLAP", "RELAXED_OVERLAP", "DIFFICULTIES", "METRICS"]
