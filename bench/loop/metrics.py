"""``metrics.json``: what every run records (schema version 1, stable; the leaderboard reads it).

Written atomically (temp file + rename) at the start of a run (status ``running``), after
training, and at the end (``completed``, ``failed`` or ``interrupted``), so a reader never sees a
half-written file and a killed run is visibly not completed. Top-level keys::

    schema_version  1
    status          "running" | "completed" | "failed" | "interrupted"
    error           null, or {"type": str, "message": str, "traceback": str} when failed/interrupted
    run_name, run_dir, command (argv), overrides (Hydra task overrides, list of str),
    group           readable label of the configuration: model@dataset plus the overrides other
                    than seed/run_name/paths/resume/device
    config_key      hash of the resolved config without seed, names and paths: the seeds of one
                    configuration share it (the leaderboard groups rows by it)
    experiment      the experiment= choice or null
    model, dataset  model.name, dataset.name
    seed, device    int, "cpu" | "cuda[:i]"
    git             {"commit": str | null, "dirty": bool | null (tracked files changed outside
                    results/), "dirty_paths": up to 20 of them}
    started_at, finished_at   ISO-8601 UTC;  wall_time_s
    config          the fully resolved Hydra config
    train           {"epochs", "iterations", "batch_size", "iters_per_epoch", "loss_history"
                     (mean loss per epoch), "final_loss", "time_s", "resumed_from" (null or
                     {"epoch", "batch", "step"}), "skipped_frames", "speed" (the train.speed
                     options in effect), "samples_per_s" (frames per second of the training steps,
                     data wait included), "compute_samples_per_s" (forward + backward + step
                     alone), "data_wait_s", "data_wait_fraction", "samples_timed"}
    ap              the evaluation's JSON (bench.eval.kitti_ap.evaluate) over the val split:
                    {class: {"bbox"|"aos"|"bev"|"3d": {"R11"|"R40": {"easy"|"moderate"|"hard": %}}}},
                    null where a class has no ground truth; its bootstrap 95 % intervals as
                    bench.eval returns them (a top-level "intervals" key of the same nesting with
                    [low, high] leaves)
    val_frames      frames evaluated
    skipped_frames  per split, what reading dropped: {"train": {...}, "val": {...}}, each
                    {"nonfinite_points", "frames_with_nonfinite", "empty_frames"}
                    (bench.data.dataset.KittiDataset.skipped; train's is also train.skipped_frames)
    fov_dropped_detections   detections dropped before AP as outside the camera's view (labels
                    cover only that view; bench.loop.evaluate)
    recall          {"ks": [K...], "ious": [0.5, 0.7],
                     "pre_nms":  {"bev": {"0.5": [recall per K], "0.7": [...]}, "3d": {...}},
                     "post_nms": {...},
                     "rois": {...}}       (RoI recall, bench.eval.recall; fractions 0..1; "rois":
                                          two-stage detectors only, recall among their first K RoIs)
    memory          {"train": PeakMemory block, "inference": PeakMemory block}; a PeakMemory block
                    is {"cpu_rss_peak_mb", "cpu_rss_start_mb", "cpu_children_rss_peak_mb",
                    "cuda_allocated_peak_mb", "cuda_reserved_peak_mb"} (MiB; CUDA null on CPU)
    speed           {"device", "device_name", "precision", "fast_path", "batch_size": 1, "warmup",
                     "iterations", "threads", "latency_ms": {"median", "p90", "mean", "min"},
                     "fps", "stages_ms": {"voxelize", "encode", "backbone", "head",
                     "postprocess"}, "params", "flops_per_frame", "flops_note"}
    artifacts       relative paths of predictions/ (KITTI label_2 + score), recall.csv,
                    plots and the final checkpoint; with eval.every also "curve_csv", "curve_png"
                    and "best_checkpoint"

Learning curve (bench.loop.curve; added keys, null in runs without them)::

    train           also "epochs" = epochs trained (train.epochs unless stopped at a plateau),
                    "max_epochs" (the epochs the one-cycle schedule spans), "stopped_at_plateau",
                    "train_wall_s" / "train_cpu_s" (training epochs only, CPU of every rank and
                    loader worker, cumulative over resumes), "eval_wall_s" (evaluations during
                    training); "time_s" stays this process's wall time of the training phase
    curve           null without eval.every; else one point per evaluation, in epoch order:
                    {"epoch", "step", "train_wall_s", "train_cpu_s", "eval_wall_s", "wall_s"
                     (train + eval so far), "eval_s" (this evaluation), "loss", "losses" (the
                     epoch's mean loss terms), "metric" (eval.metric's value), "metric_interval"
                     ([lo, hi] or null), "ap" (BEV and 3D AP of every class, R11 and R40, with an
                     "intervals" key of the same nesting), "recall" {"ks", "pre_nms"}}; the last
                    point is the final evaluation's
    best            {"metric", "epoch", "step", "value", "interval", "file": "checkpoints/best.pt"}
                    or null: the point with the highest eval.metric (the earliest of equals)
    stop            {"reason": "epochs" (the schedule's train.epochs) | "plateau" (until_plateau
                     stopped it) | "max_epochs" (until_plateau reached its cap), "epochs",
                     "max_epochs", "until_plateau", "metric", "patience", "plateau_reached"
                     (true / false / null = too few evaluations or no curve), "detail" (the rule's
                     numbers in words)}

Segmentation runs (a model config with a ``segmenter`` node, e.g. model=seg_pillar_cpu) have
``ap``, ``recall`` and ``fov_dropped_detections`` null and instead::

    segmentation    {"classes", "iou": {class: % or null (no true and no predicted point)},
                     "miou" (mean of the defined IoUs, %), "accuracy" (%), "points",
                     "points_per_class", "confusion" (K x K counts, rows the true class), "units"}
                    over every point of the val frames (bench.eval.segmentation); ``speed``'s
                    ``stages_ms`` are voxelize, encode, backbone, classify

Blocks a run has not reached yet are null. ``profile.json`` (``python -m bench.profile``) holds
the same ``memory`` (key ``inference``) and ``speed`` blocks.
"""
from __future__ import annotations

import datetime as _dt
import subprocess
import traceback
from pathlib import Path
from typing import Any

from bench.io_atomic import atomic_write_json

SCHEMA_VERSION = 1
STATUSES = ("running", "completed", "failed", "interrupted")
BLOCKS = ("train", "ap", "recall", "memory", "speed", "artifacts", "curve", "best", "stop")


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


# The harness's own output: a run rewrites files committed under results/ (its metrics.json,
# curves) while it trains, so changes there do not make the code that ran differ from its commit.
_NOT_CODE = ":(exclude)results"


def git_info(repo: Path | None = None) -> dict[str, Any]:
    """Commit of the repo holding this package and whether its code differs from it: ``dirty``
    counts tracked files changed outside ``results/``, ``dirty_paths`` names up to 20 of them
    (all None when git is unavailable)."""
    repo = repo or Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".", _NOT_CODE],
                                cwd=repo, capture_output=True, text=True, timeout=10, check=True).stdout
        paths = [line[3:] for line in status.splitlines() if line.strip()]
        return {"commit": commit, "dirty": bool(paths), "dirty_paths": paths[:20]}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None, "dirty_paths": None}


def new_record(**fields: Any) -> dict[str, Any]:
    """A ``running`` record with every block null; ``fields`` fill the identity keys."""
    record: dict[str, Any] = {"schema_version": SCHEMA_VERSION, "status": "running", "error": None}
    record.update(fields)
    record.setdefault("started_at", utc_now())
    record.setdefault("finished_at", None)
    for block in BLOCKS:
        record.setdefault(block, None)
    return record


def write(path: Path, record: dict[str, Any]) -> None:
    """Validate the status and write ``record`` atomically."""
    if record.get("status") not in STATUSES:
        raise ValueError(f"metrics status must be one of {STATUSES}, got {record.get('status')!r}")
    atomic_write_json(path, record)


def error_block(exc: BaseException) -> dict[str, str]:
    return {"type": type(exc).__name__, "message": str(exc),
            "traceback": "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))}
