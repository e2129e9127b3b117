"""Evaluate a detector's val-split predictions: KITTI AP (with bootstrap intervals), RoI recall,
KITTI-format prediction files; or a segmentation network's: per-class IoU and mIoU
(:func:`evaluate_segmenter`, :mod:`bench.eval.segmentation`).

Uses the shared pieces only: :func:`bench.data.kitti.detections_to_kitti` /
:func:`bench.data.kitti.write_label` for the files, :func:`bench.eval.kitti_ap.evaluate` for AP
and :func:`bench.eval.recall.roi_recall` / ``write_recall`` for recall.

Camera field of view: KITTI labels (and so the devkit's ground truth) cover only what the front
camera sees, while a LiDAR detector sees all around its range. As in the reference toolkits'
KITTI evaluation, detections whose centre lies behind the camera (depth <= 0) or whose projected
2D box falls outside the image are dropped before AP (``fov_only``; counted in the result).
"""
from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd
import torch
from omegaconf import DictConfig

from bench import distributed as D
from bench.data.kitti import detections_to_kitti, select, write_label
from bench.deploy.profile import runtime_block
from bench.deploy.runtimes import RuntimeDetector
from bench.eval import kitti_ap
from bench.eval.kitti_ap import evaluate, pr_curves
from bench.eval.recall import proposal_recall, roi_recall, write_recall
from bench.eval.segmentation import confusion_matrix, iou_block
from bench.loop import checkpoint as ckpt
from bench.loop import engine, plots
from bench.loop.memory import PeakMemory
from bench.loop.signals import Interrupted, StopRequest
from bench.loop.timing import measure_speed
from models.inference import DEFAULT_BF16_STAGES, InferenceDetector

log = logging.getLogger(__name__)


def boxes_in_image(objs: Any, image_size: Sequence[int]) -> np.ndarray:
    """(K,) bool: rows of a prediction KittiObjects whose centre is in front of the camera
    (depth > 0) and whose 2D box, clipped to the image (width, height), has area."""
    if len(objs) == 0:
        return np.zeros(0, dtype=bool)
    w, h = image_size
    b = objs.bbox
    inside = (b[:, 2] > b[:, 0] + 1e-3) & (b[:, 3] > b[:, 1] + 1e-3) & (b[:, 0] < w) & (b[:, 1] < h) \
        & (b[:, 2] > 0) & (b[:, 3] > 0)
    return (objs.location[:, 2] > 0) & inside


def to_kitti_predictions(frames: Sequence[tuple[str, Any, torch.Tensor]], dataset: Any, class_names: Sequence[str],
                         image_size: Sequence[int], fov_only: bool) -> tuple[list[Any], list[Any], int]:
    """Ground truth and predictions (KittiObjects) of each frame, in ``frames`` order.

    Returns: (gt list, prediction list, detections dropped as outside the camera FOV).
    """
    index = {fid: i for i, fid in enumerate(dataset.frame_ids)}
    gts, preds, dropped = [], [], 0
    for fid, pred, _ in frames:
        i = index[fid]
        gts.append(dataset.ground_truth(i))
        objs = detections_to_kitti(pred.detections, class_names, dataset.calib(i), tuple(image_size))
        if fov_only and len(objs):
            keep = boxes_in_image(objs, image_size)
            dropped += int((~keep).sum())
            objs = select(objs, keep)
        preds.append(objs)
    return gts, preds, dropped


def write_predictions(out_dir: Path, frame_ids: Sequence[str], preds: Sequence[Any]) -> Path:
    """KITTI label_2 files with a score column, one per frame, into ``out_dir`` (replaced whole:
    written to a temporary sibling, then renamed, so it never mixes two runs' files)."""
    tmp = out_dir.parent / f".{out_dir.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for fid, objs in zip(frame_ids, preds):
        write_label(tmp / f"{fid}.txt", objs)
    old = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}"
    if out_dir.exists():
        os.replace(out_dir, old)
    os.replace(tmp, out_dir)
    shutil.rmtree(old, ignore_errors=True)
    return out_dir


def recall_tables(frames: Sequence[tuple[str, Any, torch.Tensor]], ks: Sequence[int],
                  ious: Sequence[float]) -> pd.DataFrame:
    """RoI recall of the ground truth (boxes of the evaluated classes in range) before NMS (the
    top-K candidates) and after it (the final detections); for a two-stage detector (every frame
    carries ``proposals``, see :func:`bench.loop.engine.predict_frames`) also among its first K
    RoIs (stage ``rois``, :func:`bench.eval.recall.proposal_recall`). A ``stage`` column tells them apart."""
    gt = [f[2] for f in frames]
    tables = [roi_recall(gt, [f[1].candidates for f in frames], ks=list(ks), ious=tuple(ious), stage="pre_nms"),
              roi_recall(gt, [f[1].detections for f in frames], ks=list(ks), ious=tuple(ious), stage="post_nms")]
    if frames and all(f[1].proposals is not None for f in frames):
        tables.append(proposal_recall(gt, [f[1].proposals for f in frames], ks=list(ks), ious=tuple(ious)))
    return pd.concat(tables, ignore_index=True)


def recall_block(df: pd.DataFrame, ks: Sequence[int], ious: Sequence[float]) -> dict[str, Any]:
    """The ``recall`` block of metrics.json from the recall table."""
    block: dict[str, Any] = {"ks": [int(k) for k in ks], "ious": [float(i) for i in ious]}
    for stage, sdf in df.groupby("stage"):
        block[str(stage)] = {}
        for metric, mdf in sdf.groupby("metric"):
            block[str(stage)][str(metric)] = {
                f"{float(iou):g}": [float(v) for v in idf.sort_values("k")["recall"]] for iou, idf in mdf.groupby("iou")}
    return block


def evaluate_frames(frames: Sequence[tuple[str, Any, torch.Tensor]], dataset: Any, class_names: Sequence[str],
                    out_dir: Path, *, image_size: Sequence[int] = (1242, 375), fov_only: bool = True,
                    bootstrap: int = 200, seed: int = 0, relaxed: bool = False,
                    recall_ks: Sequence[int] = (10, 20, 50, 100, 200, 300, 500),
                    recall_ious: Sequence[float] = (0.5, 0.7)) -> dict[str, Any]:
    """AP, recall and files of predicted ``frames`` (from :func:`bench.loop.engine.predict_dataset`).

    Writes ``out_dir/predictions/``, ``out_dir/recall.csv`` and ``out_dir/recall.png``.
    Returns: {"ap", "recall", "val_frames", "fov_dropped_detections", "pr_curves"} (pr_curves feed
    the plots and are not serialised).
    """
    if not frames:
        raise ValueError("no val frames to evaluate (is the val split empty?)")
    gts, preds, dropped = to_kitti_predictions(frames, dataset, class_names, image_size, fov_only)
    write_predictions(out_dir / "predictions", [f[0] for f in frames], preds)
    ap = evaluate(gts, preds, classes=tuple(class_names), relaxed=relaxed, bootstrap=bootstrap, seed=seed)
    df = recall_tables(frames, recall_ks, recall_ious)
    write_recall(df, out_dir)
    try:
        pr = pr_curves(gts, preds, class_names, metrics=("3d", "bev"))
    except Exception as e:  # noqa: BLE001 - a plot must never cost a run its metrics
        log.warning("precision-recall curves unavailable (%s: %s); AP is unaffected", type(e).__name__, e)
        pr = {}
    return {"ap": ap, "recall": recall_block(df, recall_ks, recall_ious), "val_frames": len(frames),
            "fov_dropped_detections": dropped, "pr_curves": pr}


def score_frames(frames: Sequence[tuple[str, Any, Any]], dataset: Any, class_names: Sequence[str], *,
                 image_size: Sequence[int], fov_only: bool, bootstrap: int, seed: int, relaxed: bool,
                 recall_ks: Sequence[int], recall_ious: Sequence[float]) -> dict[str, Any]:
    """AP and RoI recall of predicted val ``frames`` as :func:`evaluate_frames`
    computes them, without writing predictions, tables or plots (a point mid-training)."""
    if not frames:
        raise ValueError("no val frames to evaluate (is the val split empty?)")
    gts, preds, _ = to_kitti_predictions(frames, dataset, class_names, image_size, fov_only)
    ap = kitti_ap.evaluate(gts, preds, classes=tuple(class_names), relaxed=relaxed, bootstrap=bootstrap, seed=seed)
    return {"ap": ap, "recall": recall_block(recall_tables(frames, recall_ks, recall_ious), recall_ks, recall_ious)}


def _predictor(model: torch.nn.Module, precision: str, bf16_stages: Sequence[str]) -> torch.nn.Module:
    """What the val split is predicted with: the model itself in fp32, models.inference's fast
    path under bf16 autocast for ``eval.precision=bf16`` (AP of the deployed low-precision form)."""
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"eval.precision={precision!r}: valid choices are fp32, bf16")
    if precision == "fp32":
        return model
    return InferenceDetector(model, precision=precision, bf16_stages=bf16_stages)


def _speed_runner(model: torch.nn.Module, predictor: torch.nn.Module, fast_path: bool) -> torch.nn.Module:
    """The deployed form of ``model`` that speed is measured on: the bf16 ``predictor`` itself
    (already the fast path), else models.inference's fp32 fast path (BN folded, channels-last)
    when asked and available, else the model itself."""
    if not fast_path:
        return model
    if predictor is not model:
        return predictor
    try:
        return InferenceDetector(model, precision="fp32")
    except Exception as e:  # noqa: BLE001 - timing the plain model is still a valid measurement
        log.warning("inference fast path unavailable for %s (%s: %s); timing the plain model",
                    type(model).__name__, type(e).__name__, e)
        return model


def _predict_val(cfg: DictConfig, predictor: torch.nn.Module, val_ds: Any, device: str, stop: StopRequest | None,
                 ctx: D.DistContext) -> list[tuple[str, Any, torch.Tensor]]:
    """The first ``eval.max_frames`` val frames predicted (engine.predict_dataset's tuples); under
    torchrun each rank predicts its share and every rank gets them all, once each, in dataset order."""
    e = cfg.eval
    loader = engine.make_loader(val_ds, e.batch_size, shuffle=False, num_workers=e.num_workers, seed=cfg.seed,
                                epoch=0, rank=ctx.rank, world_size=ctx.world_size,
                                limit=e.max_frames if ctx.distributed else None)
    frames = engine.predict_dataset(predictor, loader, device, progress=cfg.train.progress and ctx.is_main,
                                    max_frames=None if ctx.distributed else e.max_frames, stop=stop)
    if ctx.distributed:  # each frame once (the shards' padding repeats some), in dataset order
        order = {fid: i for i, fid in enumerate(val_ds.frame_ids)}
        frames = D.gather_by_key(frames, key=lambda f: order[f[0]], ctx=ctx)
    return frames


def score_val(cfg: DictConfig, model: torch.nn.Module, val_ds: Any, device: str, ckpt_dir: Path,
              stop: StopRequest | None = None, ctx: D.DistContext | None = None) -> dict[str, Any] | None:
    """A learning-curve point's scores: the val split predicted and scored as
    :func:`evaluate_detector` does it (same predictor, frames and bootstrap seed), without files,
    plots or timing.

    Returns {"ap", "recall"} on the main rank, None on the others (every rank must call it under
    torchrun). Raises :class:`Interrupted` on a stop request (resume evaluates again).
    """
    ctx = ctx or D.DistContext(device=device)
    e = cfg.eval
    predictor = _predictor(model, str(e.get("precision", "fp32")), tuple(e.get("bf16_stages", DEFAULT_BF16_STAGES)))
    frames = _predict_val(cfg, predictor, val_ds, device, stop, ctx)
    if stop is not None and stop.requested:
        raise Interrupted(stop.signum or 2, str(ckpt.latest(ckpt_dir)))
    if not ctx.is_main:
        return None
    return score_frames(frames, val_ds, list(cfg.dataset.class_names), image_size=e.image_size, fov_only=e.fov_only,
                        bootstrap=e.bootstrap, seed=cfg.seed, relaxed=e.relaxed, recall_ks=e.recall_ks,
                        recall_ious=e.recall_ious)


def evaluate_detector(cfg: DictConfig, model: torch.nn.Module, val_ds: Any, device: str, run_dir: Path,
                      stop: StopRequest | None = None, ctx: D.DistContext | None = None,
                      predictor: torch.nn.Module | None = None) -> dict[str, Any] | None:
    """The one evaluation of a detector: predict the val split, score it (:func:`evaluate_frames`),
    time the detector, draw the plots. The loop, ``bench.eval checkpoint=...`` and the API use it.

    ``predictor``: what predicts (and is timed) instead of the one ``cfg.eval.precision`` makes,
    e.g. a :class:`bench.deploy.runtimes.RuntimeDetector` of ``model`` (its network in ONNX
    Runtime or OpenVINO; the speed block then names the runtime, and FLOPs are ``model``'s).

    Returns the metrics.json blocks
    ``ap``, ``recall``, ``val_frames``, ``memory.inference``, ``speed`` and the artifacts.

    Under torchrun each rank predicts its share of the (first ``eval.max_frames``) val frames;
    the predictions are gathered by frame so each is scored once, in dataset order, and the main
    rank alone scores, times, plots and writes (the others return None).
    """
    ctx = ctx or D.DistContext(device=device)
    e = cfg.eval
    precision = str(e.get("precision", "fp32"))
    given = predictor is not None
    if predictor is None:
        predictor = _predictor(model, precision, tuple(e.get("bf16_stages", DEFAULT_BF16_STAGES)))
    with PeakMemory(device) as mem:
        frames = _predict_val(cfg, predictor, val_ds, device, stop, ctx)
    if stop is not None and stop.requested:  # the weights are in the last checkpoint: resume re-evaluates
        raise Interrupted(stop.signum or 2, str(ckpt.latest(run_dir / "checkpoints")))
    if not ctx.is_main:
        return None
    result = evaluate_frames(frames, val_ds, list(cfg.dataset.class_names), run_dir, image_size=e.image_size,
                             fov_only=e.fov_only, bootstrap=e.bootstrap, seed=cfg.seed, relaxed=e.relaxed,
                             recall_ks=e.recall_ks, recall_ious=e.recall_ious)
    speed = _speed_block(model, predictor, given, val_ds, device, e.speed, precision)
    artifacts = {"predictions": "predictions/", "recall_csv": "recall.csv", "recall_png": "recall.png",
                 **_pictures(frames[: e.bev_frames], val_ds, result["pr_curves"], cfg.model, run_dir)}
    skipped = getattr(val_ds, "skipped", None)
    if skipped and any(skipped.values()):
        log.warning("val split: skipped while reading (counted, see metrics.json skipped_frames.val): %s", skipped)
    return {"ap": result["ap"], "recall": result["recall"], "val_frames": result["val_frames"],
            "fov_dropped_detections": result["fov_dropped_detections"], "inference_memory": mem.as_dict(),
            "speed": speed, "artifacts": artifacts, "val_skipped_frames": skipped}


def _speed_block(model: torch.nn.Module, predictor: torch.nn.Module, given: bool, val_ds: Any, device: str,
                 speed_cfg: DictConfig, precision: str) -> dict[str, Any]:
    """metrics.json's ``speed``: the predictor timed on the first ``speed.frames`` val clouds (a
    runtime's block added when it is an ONNX Runtime / OpenVINO one; FLOPs are ``model``'s)."""
    clouds = [val_ds[i].points.to(device) for i in range(min(speed_cfg.frames, len(val_ds)))]
    runtime = isinstance(predictor, RuntimeDetector)
    speed = measure_speed(predictor if given else _speed_runner(model, predictor, speed_cfg.fast_path), clouds, device,
                          warmup=speed_cfg.warmup, iterations=speed_cfg.iterations, precision=precision,
                          params=sum(p.numel() for p in model.parameters()), flops_model=model if runtime else None)
    if runtime:
        speed.update(runtime_block(predictor.runtime, predictor))
    return speed


def _pictures(frames: list, val_ds: Any, pr: dict, model_cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """BEV pictures of ``frames`` and the 3D / BEV precision-recall plots; their artifact paths."""
    artifacts: dict[str, Any] = {"bev": []}
    index = {fid: i for i, fid in enumerate(val_ds.frame_ids)}
    for fid, pred, gt in frames:
        png = plots.bev_picture(run_dir / "bev" / f"{fid}.png", val_ds[index[fid]].points, gt, pred.detections.boxes,
                                pred.detections.scores, list(model_cfg.point_cloud_range),
                                title=f"{model_cfg.name} - val frame {fid} (green: ground truth, red: detections)")
        artifacts["bev"].append(str(png.relative_to(run_dir)))
    for metric in ("3d", "bev"):
        title = f"{model_cfg.name}: {metric.upper()} precision-recall (devkit's interpolated curve, val split)"
        if plots.pr_curves(run_dir / f"pr_{metric}.png", pr, metric, title=title):
            artifacts[f"pr_{metric}"] = f"pr_{metric}.png"
    return artifacts


@torch.no_grad()
def segmentation_confusion(model: torch.nn.Module, loader: Any, device: str, num_classes: int,
                           max_frames: int | None = None,
                           stop: StopRequest | None = None) -> list[tuple[str, torch.Tensor]]:
    """Per frame of the loader (at most ``max_frames``): (frame id, (K, K) confusion matrix of
    ``model.predict`` against the batch's ``point_labels``)."""
    model.eval()
    out: list[tuple[str, torch.Tensor]] = []
    for batch in loader:
        batch = batch.to(device)
        for fid, pred, target in zip(batch.frame_ids, model.predict(batch.points), batch.point_labels):
            out.append((fid, confusion_matrix(pred, target, num_classes)))
        if (max_frames is not None and len(out) >= max_frames) or (stop is not None and stop.requested):
            break
    return out[:max_frames] if max_frames is not None else out


def evaluate_segmenter(cfg: DictConfig, model: torch.nn.Module, val_ds: Any, device: str, run_dir: Path,
                       stop: StopRequest | None = None, ctx: D.DistContext | None = None) -> dict[str, Any] | None:
    """The one evaluation of a segmentation network: per-class IoU and mIoU over every point of
    the (first ``eval.max_frames``) val frames, then batch-1 speed (stages voxelize, encode,
    backbone, classify). Under torchrun each rank scores its share; the frames are gathered so
    each counts once.

    Returns the metrics.json blocks ``segmentation``, ``val_frames``, ``memory.inference``,
    ``speed`` and the artifacts (the main rank; None on the others).
    """
    ctx = ctx or D.DistContext(device=device)
    e = cfg.eval
    if str(e.get("precision", "fp32")) != "fp32":
        raise ValueError(f"eval.precision={e.precision}: a segmentation model is evaluated in fp32 only")
    classes = list(model.class_names)
    loader = engine.make_loader(val_ds, e.batch_size, shuffle=False, num_workers=e.num_workers, seed=cfg.seed,
                                epoch=0, rank=ctx.rank, world_size=ctx.world_size,
                                limit=e.max_frames if ctx.distributed else None)
    with PeakMemory(device) as mem:
        frames = segmentation_confusion(model, loader, device, len(classes),
                                        None if ctx.distributed else e.max_frames, stop)
    if stop is not None and stop.requested:
        raise Interrupted(stop.signum or 2, str(ckpt.latest(run_dir / "checkpoints")))
    if ctx.distributed:
        order = {fid: i for i, fid in enumerate(val_ds.frame_ids)}
        frames = D.gather_by_key(frames, key=lambda f: order[f[0]], ctx=ctx)
    if not ctx.is_main:
        return None
    if not frames:
        raise ValueError("no val frames to evaluate (is the val split empty?)")
    block = iou_block(sum(c for _, c in frames), classes)
    log.info("segmentation on %d val frames: mIoU %s %%; IoU %s", len(frames), _pct(block["miou"]),
             ", ".join(f"{c} {_pct(v)}" for c, v in block["iou"].items()))
    clouds = [val_ds[i].points.to(device) for i in range(min(e.speed.frames, len(val_ds)))]
    speed = measure_speed(model, clouds, device, warmup=e.speed.warmup, iterations=e.speed.iterations,
                          precision="fp32", params=sum(p.numel() for p in model.parameters()))
    return {"segmentation": block, "val_frames": len(frames), "inference_memory": mem.as_dict(), "speed": speed,
            "artifacts": {}, "val_skipped_frames": getattr(val_ds, "skipped", None)}


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"
