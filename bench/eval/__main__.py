"""``python -m bench.eval gt_dir=LABEL_DIR pred_dir=PRED_DIR [out=FILE.json] [split=FILE]`` (Hydra app),
or ``python -m bench.eval checkpoint=RUN/checkpoints/epoch_NNN.pt [runtime=torch|onnxruntime|openvino]
[precision=fp32|bf16|int8]`` to predict and score a trained checkpoint's val split, the network run
by that runtime (:func:`bench.api.evaluate_checkpoint`).

Primary config: ``configs/eval.yaml`` (``relaxed=true``, ``bootstrap=0``, ``classes=[Car]`` ...).
Prints the devkit-style table (and the 95% intervals) and, with ``out=``, writes the JSON of
:func:`bench.eval.kitti_ap.evaluate` atomically.
"""
from __future__ import annotations

import json
from pathlib import Path

import hydra
from omegaconf import DictConfig

from bench.api import eval_dir_name, evaluate_checkpoint
from bench.configs import CONFIG_DIR
from bench.eval.kitti_ap import format_intervals, format_table
from bench.eval.label_files import evaluate_dirs
from bench.io_atomic import atomic_write_json


def _abs(p) -> Path | None:
    return None if p is None else Path(hydra.utils.to_absolute_path(str(p)))


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="eval")
def main(cfg: DictConfig) -> None:
    if cfg.checkpoint is not None:
        return _checkpoint(cfg)
    if cfg.gt_dir is None or cfg.pred_dir is None:
        raise ValueError("eval: set gt_dir=LABEL_DIR and pred_dir=PRED_DIR, or checkpoint=PATH")
    result = evaluate_dirs(_abs(cfg.gt_dir), _abs(cfg.pred_dir), _abs(cfg.split),
                           classes=tuple(cfg.classes), relaxed=bool(cfg.relaxed),
                           bootstrap=int(cfg.bootstrap), seed=int(cfg.seed))
    print(format_table(result))
    if cfg.show_intervals and "intervals" in result:
        print(format_intervals(result))
    if cfg.out is not None:
        out = _abs(cfg.out)
        atomic_write_json(out, result)
        print(json.dumps({"out": str(out), "frames": result["meta"]["frames"]}))


def _checkpoint(cfg: DictConfig) -> None:
    rec = evaluate_checkpoint(_abs(cfg.checkpoint), precision=str(cfg.precision), out_dir=_abs(cfg.out_dir),
                              max_frames=cfg.max_frames, device=str(cfg.device),
                              bf16_stages=tuple(cfg.bf16_stages), runtime=str(cfg.runtime), onnx=_abs(cfg.onnx),
                              threads=int(cfg.threads) if cfg.threads else None,
                              calibration_frames=int(cfg.calibration_frames),
                              num_rois=int(cfg.num_rois) if cfg.num_rois is not None else None,
                              dataset_root=_abs(cfg.dataset_root))
    print(format_table(rec["ap"]))
    out = _abs(cfg.out_dir) or Path(rec["run_dir"]) / eval_dir_name(rec["runtime"], rec["precision"], rec["num_rois"])
    print(json.dumps({"eval_json": str(out / "eval.json"), "runtime": rec["runtime"], "precision": rec["precision"],
                      "frames": rec["val_frames"], "latency_ms_median": rec["speed"]["latency_ms"]["median"]}))


if __name__ == "__main__":
    from bench.cli_errors import run_cli

    run_cli(main)  # a clear error prints as one line
