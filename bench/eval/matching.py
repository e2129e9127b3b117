"""The devkit's per-frame matching (``cleanData`` + ``computeStatistics``), for all frames and
all score thresholds at once.

The devkit runs ``computeStatistics`` once per frame to collect the scores of true positives
(``compute_fp = false``: each ground truth, in file order, takes the unassigned candidate with
the highest score) and then again per frame *and per score threshold* (``compute_fp = true``:
detections under the threshold are dropped and each ground truth takes the unassigned valid
candidate with the largest overlap, an ignored candidate only when no valid one is left).

Both passes only couple a ground truth and a detection through a "candidate" edge (overlap above
the class's minimum overlap). So we split each (class, difficulty, metric) into the connected
components of that bipartite graph: a detection outside every component is a false positive
whenever its score passes the threshold (unless it is ignored or inside a DontCare region); a
component's counts depend on the threshold only through *how many* of its detections pass it.
We simulate the greedy loop for every component at every such level, vectorized over components
(the Python loop runs over the ground-truth slot, at most the largest component's size), and
turn the per-level counts into "breaks": (score, frame, d_tp, d_fp, d_similarity) steps, whose
cumulative sums over scores >= t give the totals at any threshold t exactly as the devkit's
frame-by-frame loop gives them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from bench.data.kitti import MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT, NEIGHBOUR_CLASSES
from bench.eval.frames import FlatObjects

_BUCKET_EDGES = (1, 2, 4, 8, 16, 32, 64, 1 << 30)  # components grouped by ground-truth count


@dataclass
class ClassStats:
    """Everything the AP of one (class, difficulty, metric) needs, per frame.

    n_gt:    (F,) valid ground truth per frame (the recall denominator).
    tp_score, tp_frame: (T,) scores and frames of the first pass's true positives (threshold source).
    break_score, break_frame, d_tp, d_fp, d_sim: (K,) steps, sorted by descending score: the totals
             at threshold t are the sums of the steps with ``break_score >= t``.
    """

    n_gt: np.ndarray
    tp_score: np.ndarray
    tp_frame: np.ndarray
    break_score: np.ndarray
    break_frame: np.ndarray
    d_tp: np.ndarray
    d_fp: np.ndarray
    d_sim: np.ndarray


def gt_status(gt: FlatObjects, cls: str, difficulty: int) -> np.ndarray:
    """``cleanData``'s ignored_gt: 0 valid, 1 ignored (neighbour class or out of difficulty), -1 not this class."""
    cls_l = cls.lower()
    neighbours = [n.lower() for n in NEIGHBOUR_CLASSES.get(cls, ())]
    own = gt.name == cls_l
    neighbour = np.isin(gt.name, neighbours) if neighbours else np.zeros(len(gt), bool)
    height = gt.bbox[:, 3] - gt.bbox[:, 1]
    out_of_level = ((gt.occluded > MAX_OCCLUSION[difficulty]) | (gt.truncated > MAX_TRUNCATION[difficulty])
                    | (height < MIN_HEIGHT[difficulty]))
    status = np.full(len(gt), -1, dtype=np.int64)
    status[neighbour | (own & out_of_level)] = 1
    status[own & ~out_of_level] = 0
    return status


def det_status(det: FlatObjects, cls: str, difficulty: int) -> np.ndarray:
    """``cleanData``'s ignored_det: 1 if under the level's minimum height (any class; the devkit
    truncates the height to an integer, which changes nothing for integer limits), else 0 for
    this class and -1 for others."""
    height = np.abs(det.bbox[:, 1] - det.bbox[:, 3])
    status = np.where(det.name == cls.lower(), 0, -1).astype(np.int64)
    status[np.trunc(height) < MIN_HEIGHT[difficulty]] = 1
    return status


def class_stats(gt: FlatObjects, det: FlatObjects, pair_gt: np.ndarray, pair_det: np.ndarray,
                pair_overlap: np.ndarray, dc_overlap: np.ndarray, cls: str, difficulty: int,
                min_overlap: float) -> ClassStats:
    """Statistics of one (class, difficulty, metric).

    Args:
        pair_gt, pair_det, pair_overlap: (P,) same-frame (ground truth, detection) pairs and their
            overlap (pairs with overlap <= every minimum overlap may be left out).
        dc_overlap: (D,) each detection's largest DontCare overlap (criterion 0: over its own area).
        min_overlap: the class's minimum overlap for this metric.
    """
    n_frames = len(gt.start) - 1
    ig_gt, ig_det = gt_status(gt, cls, difficulty), det_status(det, cls, difficulty)
    n_gt = np.bincount(gt.frame[ig_gt == 0], minlength=n_frames)
    dc_hit = dc_overlap > min_overlap
    keep = (pair_overlap > min_overlap) & (ig_gt[pair_gt] != -1) & (ig_det[pair_det] != -1)
    eg, ed, ov = pair_gt[keep], pair_det[keep], pair_overlap[keep]

    tp_parts, break_parts = [], []
    in_edge = np.zeros(len(det), bool)
    in_edge[ed] = True
    # detections that touch no ground truth: a false positive each once the threshold passes
    lone = np.flatnonzero(~in_edge & (ig_det == 0) & ~dc_hit)
    break_parts.append((det.score[lone], det.frame[lone], np.zeros(len(lone)), np.ones(len(lone)),
                        np.zeros(len(lone))))
    if len(eg):
        for comp in _components(eg, ed, ov, len(gt), len(det)):
            tp, br = _simulate(comp, gt, det, ig_gt, ig_det, dc_hit)
            tp_parts.append(tp)
            break_parts.append(br)
    tp_score = np.concatenate([p[0] for p in tp_parts]) if tp_parts else np.zeros(0)
    tp_frame = np.concatenate([p[1] for p in tp_parts]).astype(np.int64) if tp_parts else np.zeros(0, np.int64)
    fields = [np.concatenate([b[k] for b in break_parts]) for k in range(5)]
    order = np.argsort(-fields[0], kind="stable")
    return ClassStats(n_gt=n_gt, tp_score=tp_score, tp_frame=tp_frame, break_score=fields[0][order],
                      break_frame=fields[1][order].astype(np.int64), d_tp=fields[2][order],
                      d_fp=fields[3][order], d_sim=fields[4][order])


@dataclass
class _Bucket:
    """Components padded to G ground-truth and D detection slots (C components)."""

    gt: np.ndarray       # (C, G) global gt row, -1 padding
    det: np.ndarray      # (C, D) global det row, -1 padding
    overlap: np.ndarray  # (C, G, D) overlap of candidate edges, -1 elsewhere
    n_det: np.ndarray    # (C,)


def _components(eg, ed, ov, n_gt_rows, n_det_rows):
    """Connected components of the candidate graph, padded in buckets of similar size."""
    n = n_gt_rows + n_det_rows
    graph = coo_matrix((np.ones(len(eg)), (eg, ed + n_gt_rows)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    ug, ud = np.unique(eg), np.unique(ed)
    comp_ids, comp_g = np.unique(label[ug], return_inverse=True)
    comp_d = np.searchsorted(comp_ids, label[ud + n_gt_rows])
    n_comp = len(comp_ids)
    g_count, d_count = np.bincount(comp_g, minlength=n_comp), np.bincount(comp_d, minlength=n_comp)
    # slot of each node inside its component: file order (np.unique sorted rows; stable sort by comp)
    g_order = np.argsort(comp_g, kind="stable")
    g_slot = np.empty(len(ug), np.int64)
    g_slot[g_order] = np.arange(len(ug)) - np.repeat(np.cumsum(g_count) - g_count, g_count)
    d_order = np.argsort(comp_d, kind="stable")
    d_slot = np.empty(len(ud), np.int64)
    d_slot[d_order] = np.arange(len(ud)) - np.repeat(np.cumsum(d_count) - d_count, d_count)
    e_comp = comp_g[np.searchsorted(ug, eg)]
    e_gslot = g_slot[np.searchsorted(ug, eg)]
    e_dslot = d_slot[np.searchsorted(ud, ed)]
    bucket_of = np.searchsorted(_BUCKET_EDGES, g_count)
    for b in np.unique(bucket_of):
        comps = np.flatnonzero(bucket_of == b)
        local = np.full(n_comp, -1)
        local[comps] = np.arange(len(comps))
        G, D = int(g_count[comps].max()), int(d_count[comps].max())
        gt_rows = np.full((len(comps), G), -1, np.int64)
        det_rows = np.full((len(comps), D), -1, np.int64)
        sel_g = local[comp_g] >= 0
        gt_rows[local[comp_g[sel_g]], g_slot[sel_g]] = ug[sel_g]
        sel_d = local[comp_d] >= 0
        det_rows[local[comp_d[sel_d]], d_slot[sel_d]] = ud[sel_d]
        overlap = np.full((len(comps), G, D), -1.0)
        sel_e = local[e_comp] >= 0
        overlap[local[e_comp[sel_e]], e_gslot[sel_e], e_dslot[sel_e]] = ov[sel_e]
        yield _Bucket(gt_rows, det_rows, overlap, d_count[comps])


def _simulate(bk: _Bucket, gt: FlatObjects, det: FlatObjects, ig_gt, ig_det, dc_hit):
    """Both devkit passes for one bucket of components.

    Returns:
        (tp_score, tp_frame) of the threshold pass, and the breaks
        (score, frame, d_tp, d_fp, d_sim) of the precision pass.
    """
    gpad, dpad = bk.gt < 0, bk.det < 0
    g_ig = np.where(gpad, -1, ig_gt[np.maximum(bk.gt, 0)])        # (C, G)
    d_ig = np.where(dpad, -1, ig_det[np.maximum(bk.det, 0)])      # (C, D)
    score = np.where(dpad, -np.inf, det.score[np.maximum(bk.det, 0)])
    frame = det.frame[bk.det[:, 0]]
    edge = bk.overlap > 0  # candidate edges were filtered by min_overlap > 0 already
    tp_s, tp_f = _threshold_pass(edge, score, g_ig, d_ig, frame)
    breaks = _precision_pass(bk, edge, score, g_ig, d_ig, frame, gt, det, dc_hit)
    return (tp_s, tp_f), breaks


def _threshold_pass(edge, score, g_ig, d_ig, frame):
    """The devkit's ``compute_fp = false`` pass: each ground truth in file order takes the
    highest-score unassigned candidate, ignored ones included; the (score, frame) of its TPs."""
    C, G, D = edge.shape
    assigned = np.zeros((C, D), bool)
    rows = np.arange(C)
    tp_s, tp_f = [], []
    for g in range(G):
        cand = edge[:, g, :] & ~assigned
        found = cand.any(1)
        j = np.argmax(np.where(cand, score, -np.inf), axis=1)  # first of equal maxima, like the devkit's '>'
        assigned[rows[found], j[found]] = True
        tp = found & (g_ig[:, g] == 0) & (d_ig[rows, j] == 0)
        tp_s.append(score[rows[tp], j[tp]])
        tp_f.append(frame[tp])
    return np.concatenate(tp_s), np.concatenate(tp_f)


def _precision_pass(bk: _Bucket, edge, score, g_ig, d_ig, frame, gt: FlatObjects, det: FlatObjects, dc_hit):
    """The devkit's ``compute_fp = true`` pass at every level k = 1..n_det of each component (its
    k best-scored detections present), as breaks (score, frame, d_tp, d_fp, d_sim)."""
    G, D = edge.shape[1:]
    rows = np.arange(edge.shape[0])
    rank = np.argsort(np.argsort(-score, axis=1, kind="stable"), axis=1)  # 0 = best score
    inst = np.repeat(rows, bk.n_det)                                   # instance -> component
    level = np.arange(len(inst)) - np.repeat(np.cumsum(bk.n_det) - bk.n_det, bk.n_det) + 1
    present = rank[inst] < level[:, None]                              # (I, D)
    i_edge, i_ov, i_dig = edge[inst], bk.overlap[inst], d_ig[inst]
    i_gig = g_ig[inst]
    alpha_d = det.alpha[np.maximum(bk.det, 0)][inst]
    alpha_g = gt.alpha[np.maximum(bk.gt, 0)][inst]
    irows = np.arange(len(inst))
    assigned = np.zeros((len(inst), D), bool)
    tp = np.zeros(len(inst))
    sim = np.zeros(len(inst))
    for g in range(G):
        cand = i_edge[:, g, :] & present & ~assigned
        valid = cand & (i_dig == 0)
        ignored = cand & (i_dig == 1)
        has_v, has_i = valid.any(1), ignored.any(1)
        j = np.where(has_v, np.argmax(np.where(valid, i_ov[:, g, :], -1.0), axis=1), np.argmax(ignored, axis=1))
        found = has_v | has_i
        assigned[irows[found], j[found]] = True
        hit = has_v & (i_gig[:, g] == 0)
        tp += hit
        sim += np.where(hit, (1.0 + np.cos(alpha_g[:, g] - alpha_d[irows, j])) / 2.0, 0.0)
    fp = (present & (i_dig == 0) & ~assigned & ~dc_hit[np.maximum(bk.det, 0)][inst]).sum(1).astype(np.float64)
    # per-level counts -> steps relative to the previous level (level 0 counts nothing)
    first = level == 1
    d_tp, d_fp, d_sim = (np.where(first, x, x - np.roll(x, 1)) for x in (tp, fp, sim))
    kth = np.argmax(rank[inst] == (level - 1)[:, None], axis=1)         # the detection entering at this level
    return score[inst, kth], frame[inst], d_tp, d_fp, d_sim
