"""Run one detector over one leader-follower sequence and measure it (pose_metrics content).

``run_sequence(predict, class_names, seq, cfg)`` reads each frame's cloud from disk (LiDAR I/O),
runs ``predict`` (the detector), extracts and filters the leader's pose (pose decode), computes
the follower's command (controller), timing each stage, and returns the metrics of
:mod:`bench.pose.metrics` plus the per-frame trace for tables and plots.

``predict`` is any callable ``(points (N, 4) float32 tensor) -> FramePredictions`` (a
``Detector.predict`` on a batch of one, or a stand-in in tests).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import torch

from bench.data.kitti import detections_to_kitti, read_label, read_points, select
from bench.eval.kitti_ap import evaluate
from bench.loop.evaluate import boxes_in_image
from bench.pose import metrics as M
from bench.pose.controller import FollowController
from bench.pose.extract import ExtractConfig, LeaderTracker, check_tau
from bench.pose.filter import FilterConfig
from bench.pose.sequences import SequenceRoot
from bench.synth.camera import IMAGE_SIZE, kitti_calib
from models.types import Detections, FramePredictions

GATING_TAUS = (0.3, 0.5, 0.7, 0.8)


@dataclass(frozen=True)
class StudyConfig:
    extract: ExtractConfig = field(default_factory=ExtractConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    controller: FollowController = field(default_factory=FollowController)
    gating_taus: tuple[float, ...] = GATING_TAUS
    match_iou: float = 0.5
    ece_bins: int = 10
    relock_pos_tol_m: float = 0.5
    relock_yaw_tol_deg: float = 10.0
    relock_hold: int = 3
    relock_max_s: float = 2.0
    ap: bool = True

    def __post_init__(self) -> None:
        for tau in self.gating_taus:
            check_tau(tau)


@dataclass
class Trace:
    """Per-frame arrays of one run (T frames)."""

    est_local: np.ndarray    # (T, 3) filtered leader pose, follower frame
    est_global: np.ndarray   # (T, 3) filtered leader pose, world
    meas_local: np.ndarray   # (T, 3) accepted raw detection, follower frame (NaN if none)
    meas_global: np.ndarray  # (T, 3)
    status: list[str]
    score: np.ndarray        # (T,) accepted detection's score
    leader_conf: np.ndarray  # (T,) best score of a detection on the true leader (0: none)
    stage_ms: dict[str, np.ndarray]

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {k: getattr(self, k) for k in ("est_local", "est_global", "meas_local", "meas_global",
                                             "score", "leader_conf")}
        out["locked"] = np.array([s == "locked" for s in self.status])
        out.update({f"ms_{k}": v for k, v in self.stage_ms.items()})
        return out


def _vehicle_dets(det: Detections, label: int) -> tuple[torch.Tensor, torch.Tensor]:
    keep = det.labels == label
    return det.boxes[keep].detach().cpu().double(), det.scores[keep].detach().cpu().double()


def _ap_per_tau(gt: list, preds: list[Detections], class_names: Sequence[str], taus: Sequence[float],
                vehicle: str) -> tuple[dict[float, dict[str, float | None]], str | None]:
    """Devkit AP (R40, moderate; BEV and 3D) of the vehicle class keeping scores >= tau."""
    calib = kitti_calib()
    out = {}
    for tau in taus:
        pred = []
        for d in preds:
            k = d.scores >= tau
            objs = detections_to_kitti(Detections(d.boxes[k], d.scores[k], d.labels[k]), class_names,
                                       calib, IMAGE_SIZE)
            # labels cover the camera's view only: detections outside it are dropped, as the loop does
            pred.append(select(objs, boxes_in_image(objs, IMAGE_SIZE)) if len(objs) else objs)
        res = evaluate(gt, pred, classes=(vehicle,), bootstrap=0)
        cls = res[vehicle]
        out[tau] = {"bev": cls["bev"]["R40"]["moderate"], "3d": cls["3d"]["R40"]["moderate"]}
    return out, None


def run_sequence(predict: Callable[[torch.Tensor], FramePredictions], class_names: Sequence[str],
                 seq: SequenceRoot, cfg: StudyConfig = StudyConfig(), dt: float = 0.1) -> tuple[dict[str, Any], Trace]:
    """Drive the pipeline over ``seq``; returns (metrics dict, per-frame trace)."""
    tr = seq.truth
    T = len(seq.frame_ids)
    tracker = LeaderTracker(class_names, cfg.extract, cfg.filter, dt)
    label = tracker.label
    nan3 = np.full((T, 3), np.nan)
    est_l, est_g, meas_l, meas_g = nan3.copy(), nan3.copy(), nan3.copy(), nan3.copy()
    status: list[str] = []
    score = np.full(T, np.nan)
    stage = {k: np.zeros(T) for k in ("lidar_io", "detector", "pose_decode", "controller")}
    all_dets: list[Detections] = []
    cal_scores, cal_correct, leader_conf = [], [], np.zeros(T)
    t_start = time.perf_counter()
    for i in range(T):  # frames are causal: each step depends on the previous
        t0 = time.perf_counter()
        pts = torch.from_numpy(read_points(seq.velodyne(i)))
        t1 = time.perf_counter()
        pred = predict(pts)
        t2 = time.perf_counter()
        det = pred.detections
        res = tracker.step(det, tr.ego[i], i)
        t3 = time.perf_counter()
        v = tracker.filter.x[3] if tracker.filter.initialised else float("nan")
        cfg.controller(res.est_local, v)
        t4 = time.perf_counter()
        for k, (a, b) in zip(stage, ((t0, t1), (t1, t2), (t2, t3), (t3, t4))):
            stage[k][i] = (b - a) * 1e3
        est_l[i], est_g[i], meas_l[i], meas_g[i] = res.est_local, res.estimate, res.meas_local, res.measurement
        status.append(res.status)
        score[i] = res.score
        det_cpu = Detections(det.boxes.detach().cpu(), det.scores.detach().cpu(), det.labels.detach().cpu())
        all_dets.append(det_cpu)
        boxes, scores = _vehicle_dets(det_cpu, label)
        correct = M.match_detections(boxes, scores, torch.from_numpy(tr.cars_in(i)), cfg.match_iou)
        vans = tr.vans_in(i)
        ignored = ~correct & M.match_detections(boxes, scores, torch.from_numpy(vans), cfg.match_iou) \
            if len(vans) else np.zeros(len(correct), bool)
        cal_scores.append(scores.numpy()[~ignored])
        cal_correct.append(correct[~ignored])
        on_leader = M.match_detections(boxes, scores, torch.from_numpy(tr.leader_box[i:i + 1]), cfg.match_iou)
        if on_leader.any():
            leader_conf[i] = float(scores.numpy()[on_leader].max())
    wall = time.perf_counter() - t_start
    trace = Trace(est_l, est_g, meas_l, meas_g, status, score, leader_conf, stage)
    return _metrics(seq, trace, all_dets, np.concatenate(cal_scores), np.concatenate(cal_correct),
                    class_names, cfg, dt, wall), trace


def _metrics(seq: SequenceRoot, trace: Trace, dets: list[Detections], cal_scores: np.ndarray,
             cal_correct: np.ndarray, class_names: Sequence[str], cfg: StudyConfig, dt: float,
             wall: float) -> dict[str, Any]:
    tr = seq.truth
    T = len(dets)
    locked = np.array([s == "locked" for s in trace.status])
    visible = ~tr.occluded
    out: dict[str, Any] = {
        "sequence": {"name": seq.name, "frames": T, "seed": seq.meta.get("seed"),
                     "occlusion_spans": [list(s) for s in tr.occlusion_spans],
                     "ego_error": seq.meta.get("ego_error"), "root": str(seq.root)},
        "tau": cfg.extract.tau,
        "tau_track": cfg.extract.gate(tracking=True),
        "tracking": {"locked_frames": int(locked.sum()), "visible_frames": int(visible.sum()),
                     "detected_frames": int(np.isfinite(trace.meas_local[:, 0]).sum()),
                     "lock_rate_visible": float(locked[visible].mean()) if visible.any() else None,
                     # the best score any box on the true leader got: says why a tau never locks
                     "max_leader_confidence": float(trace.leader_conf.max()) if T else None,
                     "median_leader_confidence_visible": float(np.median(trace.leader_conf[visible]))
                     if visible.any() else None},
        "error": {
            "local": M.pose_errors(trace.est_local, tr.leader_local),
            "global": M.pose_errors(trace.est_global, tr.leader),
            "raw_local": M.pose_errors(trace.meas_local, tr.leader_local),
        },
        "jitter": {"local": M.jitter(trace.est_local, tr.leader_local),
                   "raw_local": M.jitter(trace.meas_local, tr.leader_local)},
        "calibration": M.ece(cal_scores, cal_correct, cfg.ece_bins),
        "relock": M.relock(tr.occluded, locked, trace.est_local, tr.leader_local, dt, cfg.relock_pos_tol_m,
                           cfg.relock_yaw_tol_deg, cfg.relock_hold, int(round(cfg.relock_max_s / dt))),
        "latency": M.latency(trace.stage_ms, wall, T),
    }
    if tr.occlusion_spans == []:
        out["relock"]["note"] = "no occlusion event in this sequence"
    elif out["relock"]["success_rate"] == 0:
        out["relock"]["note"] = "the leader was never re-locked after an occlusion"
    ap_at, reason = ({t: {"bev": None, "3d": None} for t in cfg.gating_taus}, "disabled (ap=false)")
    if cfg.ap:
        gt = [read_label(seq.label(i)) for i in range(T)]
        ap_at, reason = _ap_per_tau(gt, dets, class_names, cfg.gating_taus, cfg.extract.vehicle_class)
    rows = M.gating_rows(cfg.gating_taus, cal_scores, cal_correct, trace.leader_conf, visible)
    for r in rows:
        a = ap_at[r["tau"]]
        r.pop("ap")
        r["ap_bev_r40_moderate"], r["ap_3d_r40_moderate"] = a["bev"], a["3d"]
    out["gating"] = {"rows": rows, "ap_note": reason}
    return out
