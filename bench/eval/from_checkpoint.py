"""Evaluate a trained checkpoint on its run's val split: ``python -m bench.eval checkpoint=PATH
[precision=fp32|bf16] [bf16_stages=[backbone]] [out_dir=DIR] [max_frames=N] [device=cpu|cuda]`` (quote a path that holds
``=``, as run folders of sweeps do: ``checkpoint='results/runs/a__train=smoke/checkpoints/epoch_002.pt'``).

What OpenPCDet's ``tools/test.py --ckpt`` does, through this harness's own evaluation: the run's
resolved config (``metrics.json`` beside ``checkpoints/``) rebuilds the detector and its val
dataset, the weights load strictly, and :func:`bench.train.evaluate` predicts, scores (devkit AP
with intervals, RoI recall) and times the val split exactly as at the end of training - under
``precision=bf16`` through ``models.inference``'s bf16 fast path, so low-precision AP is
measured, not assumed. Writes ``eval.json`` (the ``ap``, ``recall``, ``speed`` and ``memory``
blocks of metrics.json plus the checkpoint and precision), predictions and plots into
``out_dir`` (default ``<run dir>/eval_<precision>/``).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf


def run_config(checkpoint: Path) -> tuple[Path, Any]:
    """The run folder of ``checkpoint`` (``<run>/checkpoints/epoch_NNN.pt``) and its resolved config."""
    run_dir = checkpoint.resolve().parent.parent
    record = run_dir / "metrics.json"
    if not record.is_file():
        raise FileNotFoundError(f"checkpoint={checkpoint}: no {record}; a checkpoint is evaluated with the config "
                                f"of the bench.train run that wrote it (<run>/checkpoints/ beside <run>/metrics.json)")
    config = json.loads(record.read_text()).get("config")
    if not config:
        raise ValueError(f"{record} holds no 'config' block")
    return run_dir, OmegaConf.create(config)


def evaluate_checkpoint(checkpoint: Path, precision: str = "fp32", out_dir: Path | None = None,
                        max_frames: int | None = None, device: str = "cpu",
                        bf16_stages: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Predict, score and time the val split with ``checkpoint``; returns the ``eval.json`` record."""
    from bench.io_atomic import atomic_write_json
    from bench.loop import engine
    from bench.profile import load_weights
    from bench.train import evaluate
    from models.inference import DEFAULT_BF16_STAGES

    run_dir, cfg = run_config(checkpoint)
    bf16_stages = tuple(bf16_stages or DEFAULT_BF16_STAGES)
    cfg.eval.precision = precision
    cfg.eval.bf16_stages = list(bf16_stages)
    if max_frames is not None:  # else the run's own eval.max_frames, so fp32 reproduces its AP
        cfg.eval.max_frames = max_frames
    cfg.train.progress = False
    out_dir = out_dir or run_dir / f"eval_{precision}"
    out_dir.mkdir(parents=True, exist_ok=True)
    device = engine.resolve_device(device)
    model = engine.build_detector(cfg.model)
    weights = load_weights(model, str(checkpoint))
    model = model.to(device).eval()
    val = engine.build_dataset(cfg.dataset, cfg.dataset.val_split, cfg.model.point_cloud_range, train=False)
    block = evaluate(cfg, model, val, device, out_dir)
    record = {"checkpoint": weights, "run_dir": str(run_dir), "model": cfg.model.name, "dataset": cfg.dataset.name,
              "precision": precision, "bf16_stages": list(bf16_stages) if precision == "bf16" else None,
              "device": device, **{k: block[k] for k in ("ap", "recall", "val_frames")},
              "memory": {"inference": block["inference_memory"]}, "speed": block["speed"],
              "artifacts": block["artifacts"], "skipped_frames": {"val": block.get("val_skipped_frames")}}
    atomic_write_json(out_dir / "eval.json", record)
    return record
