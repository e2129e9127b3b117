"""``python -m bench.pose_study``: the leader-follower pose study in one command.

For each detector in ``models`` (default PointPillars and Pillar-Bin, CPU-sized): take its
checkpoint (``checkpoints.<model>=PATH``, or ``random`` for untrained weights) or train it on
the ugv_leader set with the loop (:func:`bench.api.train`, as ``python -m bench.train
model=<m> dataset=ugv_leader train=<preset>`` would, reused when a completed run of the same name
exists); simulate the straight
and the curved leader-follower sequences (cached by config and seed); run detector -> pose
extraction -> CTRV filter -> controller over every frame; write

    <results_dir>/runs/pose_<model>_s<seed>/pose_metrics.json   (schema below)
    <results_dir>/runs/pose_<model>_s<seed>/<path>_trace.npz     per-frame arrays
    <out_dir>/pose_<table>.{md,csv,tex}                          the study's tables
    <out_dir>/plots/<model>_<path>_{trajectory,error,reliability}.png
    <out_dir>/<model>_pose_metrics.json, <out_dir>/README.md     (what to commit)

pose_metrics.json: {"schema": "pose_metrics/1", "status": "completed" | "failed", "error",
"model", "seed", "device", "checkpoint", "git_commit", "config" (resolved pose study config),
"paths": {"straight": PATH_METRICS, "curved": PATH_METRICS}} where PATH_METRICS is
:func:`bench.pose.run.run_sequence`'s dict: sequence, tau, tau_track, tracking, error {local, global,
raw_local}, jitter {local, raw_local}, calibration, relock, latency, gating.

Examples::

    python -m bench.pose_study                                   # train both, run both paths
    python -m bench.pose_study model=pillarbin_cpu               # one model
    python -m bench.pose_study checkpoints.pointpillars_cpu=results/runs/X/checkpoints/epoch_008.pt
    python -m bench.pose_study +experiment=pose_tiny results_dir=/tmp/r   # seconds, random weights
"""
from __future__ import annotations

import json
import logging
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import to_absolute_path
from omegaconf import DictConfig, OmegaConf

from bench import api
from bench.configs import CONFIG_DIR
from bench.data.kitti import read_points
from bench.io_atomic import atomic_write_json, atomic_write_text
from bench.loop import checkpoint as ckpt
from bench.loop.engine import resolve_device
from bench.loop.metrics import git_info
from bench.loop.timing import sync_device
from bench.pose import plots as P
from bench.pose.extract import ExtractConfig, check_tau
from bench.pose.filter import FilterConfig
from bench.pose.run import StudyConfig, run_sequence
from bench.pose.sequences import SequenceConfig, ensure_sequence
from bench.pose.tables import pose_tables, to_markdown, write_pose_tables
from models.build import build_detector, compose_model

log = logging.getLogger("bench.pose_study")


def study_config(cfg: DictConfig) -> StudyConfig:
    """The typed pose configuration; a bad tau or filter model fails here, at start."""
    p = cfg.pose
    check_tau(p.tau)
    ex = ExtractConfig(tau=float(p.tau), vehicle_class=str(p.vehicle_class),
                       prior_local_xy=tuple(float(v) for v in p.prior_local_xy),
                       acquire_radius_m=float(p.acquire_radius_m),
                       tau_track=None if p.get("tau_track") is None else float(p.tau_track))
    flt = FilterConfig(**OmegaConf.to_container(p.filter, resolve=True))
    r = p.relock
    return StudyConfig(extract=ex, filter=flt, gating_taus=tuple(float(t) for t in p.gating_taus),
                       match_iou=float(p.match_iou), ece_bins=int(p.ece_bins), relock_pos_tol_m=float(r.pos_tol_m),
                       relock_yaw_tol_deg=float(r.yaw_tol_deg), relock_hold=int(r.hold_frames),
                       relock_max_s=float(r.max_s), ap=bool(p.ap))


def sequence_configs(cfg: DictConfig) -> list[SequenceConfig]:
    extra = OmegaConf.to_container(cfg.sequences.config, resolve=True) or {}
    unknown = sorted(set(extra) - set(SequenceConfig.__dataclass_fields__))
    if unknown:
        raise KeyError(f"sequences.config key(s) {unknown} are not SequenceConfig fields; "
                       f"known: {sorted(SequenceConfig.__dataclass_fields__)}")
    extra = {k: tuple(v) if isinstance(v, list) else v for k, v in extra.items()}
    return [SequenceConfig(path=str(p), num_frames=int(cfg.sequences.num_frames), **extra)
            for p in cfg.sequences.paths]


def model_names(cfg: DictConfig) -> list[str]:
    choice = HydraConfig.get().runtime.choices.get("model") if HydraConfig.initialized() else None
    names = [str(choice)] if choice and choice != "None" else [str(m) for m in cfg.models]
    known = sorted(p.stem for p in (CONFIG_DIR / "model").glob("*.yaml"))
    bad = [n for n in names if n not in known]
    if bad:
        raise KeyError(f"unknown model(s) {bad}; choices: {known}")
    return names


def training_overrides(cfg: DictConfig, model: str, dataset_choice: str) -> list[str]:
    """The ``python -m bench.train`` overrides that train ``model`` for the study."""
    return [f"model={model}", f"dataset={dataset_choice}", f"train={cfg.train.preset}", f"seed={cfg.seed}",
            f"results_dir={Path(to_absolute_path(str(cfg.results_dir)))}",
            f"data_dir={Path(to_absolute_path(str(cfg.data_dir)))}", f"device={cfg.device}",
            *[str(o) for o in cfg.train.overrides]]


def train_run(cfg: DictConfig, model: str, dataset_choice: str) -> Path:
    """Train ``model`` on the study's dataset with the loop (:func:`bench.api.train`, the run
    folder and name ``python -m bench.train`` would give); returns its checkpoint. A completed
    run of the same name is reused unless ``train.retrain``."""
    run = api.train(training_overrides(cfg, model, dataset_choice), reuse_completed=not cfg.train.retrain)
    if run.status != "completed" or run.checkpoint is None:
        raise RuntimeError(f"training {model} ended {run.status}; see {run.run_dir}/metrics.json")
    return run.checkpoint


def load_detector(cfg: DictConfig, model: str, dataset_choice: str, device: str) -> tuple[torch.nn.Module, str]:
    """The study's detector: untrained (``checkpoints.<model>=random``), a given checkpoint or run
    folder, or trained here (:func:`train_run`)."""
    torch.manual_seed(int(cfg.seed))
    det = build_detector(compose_model(model))
    source = (cfg.checkpoints or {}).get(model)
    if source == "random":
        where = "random (untrained weights, seed %d)" % cfg.seed
    else:
        path = Path(to_absolute_path(str(source))) if source else train_run(cfg, model, dataset_choice)
        where = ckpt.load_weights(det, path)
    return det.to(device).eval(), where


def _training_summary(checkpoint: str) -> dict[str, Any] | None:
    """The loop's record of the run a checkpoint came from: its val AP (Car, R40) and schedule."""
    p = Path(checkpoint.split(" (")[0])
    mfile = next((d / "metrics.json" for d in (p.parent.parent, p.parent) if (d / "metrics.json").is_file()), None)
    if mfile is None:
        return None
    m = json.loads(mfile.read_text())
    car = (m.get("ap") or {}).get("Car") or {}
    return {"run_dir": str(mfile.parent), "status": m.get("status"), "dataset": m.get("dataset"),
            "val_ap_car_r40_moderate": {k: ((car.get(k) or {}).get("R40") or {}).get("moderate")
                                        for k in ("3d", "bev")},
            "epochs": (m.get("train") or {}).get("epochs"), "iterations": (m.get("train") or {}).get("iterations"),
            "final_loss": (m.get("train") or {}).get("final_loss")}


def _predictor(det: torch.nn.Module, device: str):

    def predict(points: torch.Tensor):
        with torch.no_grad():
            out = det.predict([points.to(device)])[0]
        sync_device(device)  # timing must include the device's work
        return out
    return predict


def study_model(cfg: DictConfig, model: str, dataset_choice: str, sequences: list, scfg: StudyConfig,
                device: str, out_dir: Path) -> dict[str, Any]:
    results = Path(to_absolute_path(str(cfg.results_dir)))
    run_dir = results / "runs" / f"pose_{model}_s{cfg.seed}"
    record: dict[str, Any] = {"schema": "pose_metrics/1", "status": "failed", "model": model, "seed": int(cfg.seed),
                              "sequence_seed": int(cfg.sequences.seed), "device": device,
                              "git_commit": git_info()["commit"], "config": OmegaConf.to_container(cfg, resolve=True)}
    try:
        det, where = load_detector(cfg, model, dataset_choice, device)
        record["checkpoint"] = where
        record["training"] = _training_summary(where)
        predict = _predictor(det, device)
        record["paths"] = {}
        for seq in sequences:
            for _ in range(int(cfg.pose.warmup_frames)):   # first calls pay one-off costs
                predict(torch.from_numpy(read_points(seq.velodyne(0))))
            metrics, trace = run_sequence(predict, det.class_names, seq, scfg)
            record["paths"][seq.name] = metrics
            run_dir.mkdir(parents=True, exist_ok=True)
            arrays = trace.to_arrays()
            with open(run_dir / f".{seq.name}_trace.npz.tmp", "wb") as f:
                np.savez(f, **arrays)
            Path(run_dir / f".{seq.name}_trace.npz.tmp").replace(run_dir / f"{seq.name}_trace.npz")
            if cfg.plots:
                _plots(out_dir / "plots", model, seq, trace, metrics)
        record["status"] = "completed"
    except Exception as err:  # record the failure, then let the study go on with the next model
        record["error"] = f"{type(err).__name__}: {err}"
        log.exception("pose study of %s failed", model)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run_dir / "pose_metrics.json", record)
    atomic_write_json(out_dir / f"{model}_pose_metrics.json", {k: v for k, v in record.items() if k != "config"})
    return record


def _plots(plot_dir: Path, model: str, seq, trace, metrics: dict[str, Any]) -> None:
    tr = seq.truth
    tag = f"{model}_{seq.name}"
    P.trajectory(plot_dir / f"{tag}_trajectory.png", tr.follower, tr.leader, trace.est_global, trace.meas_global,
                 f"{model}, {seq.name} path")
    P.error_over_time(plot_dir / f"{tag}_error.png", tr.t, trace.est_local, tr.leader_local, trace.meas_local,
                      tr.occlusion_spans, f"{model}, {seq.name} path")
    P.reliability(plot_dir / f"{tag}_reliability.png", metrics["calibration"], f"{model}, {seq.name} path")


def write_readme(out_dir: Path, cfg: DictConfig, records: list[dict[str, Any]], command: str, seconds: float) -> None:
    tables = pose_tables(Path(to_absolute_path(str(cfg.results_dir))))
    lines = ["# Pose study results", "", "Made by (from the repository root):", "", "```", command, "```", "",
             f"Seeds: detector/training seed {cfg.seed}, sequence seed {cfg.sequences.seed}; "
             f"{cfg.sequences.num_frames} frames per path at 10 Hz; tau = {cfg.pose.tau} "
             f"(to continue a track: {study_config(cfg).extract.gate(tracking=True)}); "
             f"filter {cfg.pose.filter.model}; device {records[0]['device'] if records else '?'}; "
             f"wall time {seconds / 60:.1f} min.", ""]
    for r in records:
        t = r.get("training") or {}
        ap = t.get("val_ap_car_r40_moderate") or {}
        train = (f"; trained {t.get('epochs')} epochs / {t.get('iterations')} iterations, val Car AP R40 moderate "
                 f"3D {ap.get('3d')} / BEV {ap.get('bev')}" if t else "")
        lines.append(f"- {r['model']}: {r['status']}; weights: {r.get('checkpoint', '-')}{train}"
                     + (f"; error: {r['error']}" if r.get("error") else ""))
    for r in records:
        for path, p in (r.get("paths") or {}).items():
            tk = p.get("tracking", {})
            if not tk.get("locked_frames"):
                lines.append(f"- {r['model']} never locked on the leader on the {path} path at tau = {p.get('tau')}: "
                             f"the best score of a box on the leader was {tk.get('max_leader_confidence')} "
                             f"(median over visible frames {tk.get('median_leader_confidence_visible')}).")
    lines += ["", "Definitions: see bench/pose/metrics.py (errors, jitter, ECE, gating, re-lock, latency). "
              "Empty cells are undefined values (e.g. errors when the leader was never tracked). Errors are "
              "of the filtered pose in the follower's frame unless the table says otherwise. Timings depend "
              "on the machine's load at the time.", ""]
    for name, df in tables.items():
        if name == "failed" and df.empty:
            continue
        lines += [f"## {name}", "", to_markdown(df), ""]
    atomic_write_text(out_dir / "README.md", "\n".join(lines))


@hydra.main(config_path="configs", config_name="pose_study", version_base="1.3")
def main(cfg: DictConfig) -> None:
    t0 = time.time()
    scfg = study_config(cfg)                # bad tau / filter model: fail before any work
    names = model_names(cfg)
    seq_cfgs = sequence_configs(cfg)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    device = resolve_device(str(cfg.device))
    dataset_choice = HydraConfig.get().runtime.choices.get("dataset", "ugv_leader")
    out_dir = Path(to_absolute_path(str(cfg.out_dir)))
    cache = Path(to_absolute_path(str(cfg.sequences.cache_dir)))
    sequences = [ensure_sequence(c, int(cfg.sequences.seed), cache) for c in seq_cfgs]
    records = [study_model(cfg, m, dataset_choice, sequences, scfg, device, out_dir) for m in names]
    results = Path(to_absolute_path(str(cfg.results_dir)))
    write_pose_tables(pose_tables(results), out_dir)
    command = "python -m bench.pose_study " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    write_readme(out_dir, cfg, records, command.strip(), time.time() - t0)
    for r in records:
        log.info("%s: %s", r["model"], r["status"])
    if any(r["status"] != "completed" for r in records):
        raise SystemExit(1)


if __name__ == "__main__":
    from bench.cli_errors import run_cli

    run_cli(main)  # a clear error prints as one line
