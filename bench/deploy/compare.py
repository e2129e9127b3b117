"""``python -m bench.deploy.compare [models=[...]] [points=FILE.bin] [rounds=N] [out_dir=DIR]``

Torch fast path against ONNX Runtime and OpenVINO, on one machine in one process, interleaved:
every runner (runtime x precision) of a model is built first, then ``rounds`` rounds each time
``per_round`` frames of every runner, the runners' order rotating from round to round, so a
change in the machine's load (a shared CPU) falls on all of them alike and the ratios between
them hold even when the absolute times drift. Then a short stage breakdown per runner
(:func:`bench.loop.timing.measure_speed`, not interleaved).

Before timing, each runner's head maps on the frame are compared with the plain torch model's
(``max_abs_diff``), so a fast wrong runner cannot pass unnoticed.

Writes ``<out_dir>/compare.json`` (every latency) and ``<out_dir>/README.md`` (the table, the
command, the machine) atomically.
"""
from __future__ import annotations

import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra import compose
from hydra.utils import to_absolute_path
from omegaconf import DictConfig, OmegaConf

from bench.data.kitti import read_points
from bench.deploy.export import export_detector
from bench.deploy.runtimes import build_runner, runtime_version
from bench.io_atomic import atomic_write_json, atomic_write_text
from bench.loop import metrics, seeding
from bench.loop.config import register_resolvers
from bench.loop.timing import device_name, measure_speed
from models.build import build_detector

register_resolvers()
RUNNERS = (("torch", "fp32"), ("onnxruntime", "fp32"), ("openvino", "fp32"), ("torch", "bf16"), ("openvino", "bf16"))


def _percentile(values: Sequence[float], q: float) -> float:
    ordered = sorted(values)
    k = (len(ordered) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (k - lo)


def _max_diff(a: Any, b: Any) -> float:
    """Largest |a - b| over the tensor fields two head outputs share."""
    return max(float((x.float() - y.float()).abs().max()) for x, y in zip(a, b) if x is not None and x.numel())


def build_runners(model: torch.nn.Module, frame: torch.Tensor, runners: Sequence[tuple[str, str]],
                  onnx_dir: Path) -> dict[str, torch.nn.Module]:
    """``{"runtime/precision": runner}``; the ONNX graphs are exported once into ``onnx_dir``."""
    path = onnx_dir / "model.onnx"
    if any(rt != "torch" for rt, _ in runners):
        export_detector(model, frame, path)
    return {f"{rt}/{p}": build_runner(model, rt, p, onnx_path=path, calibration=[frame]) for rt, p in runners}


def interleaved_latency(runners: dict[str, torch.nn.Module], frame: torch.Tensor, warmup: int, rounds: int,
                        per_round: int) -> dict[str, list[float]]:
    """Batch-1 ``predict`` latencies (ms) of every runner, timed in rotating interleaved rounds."""
    names = list(runners)
    with torch.inference_mode():
        for name in names:
            for _ in range(warmup):
                runners[name].predict([frame])
        times: dict[str, list[float]] = {n: [] for n in names}
        for r in range(rounds):
            for name in names[r % len(names):] + names[: r % len(names)]:
                for _ in range(per_round):
                    t0 = time.perf_counter()
                    runners[name].predict([frame])
                    times[name].append((time.perf_counter() - t0) * 1e3)
    return times


def _model_config(name: str) -> DictConfig:
    """``configs/model/<name>.yaml``'s model node, composed by the running Hydra app."""
    return compose(config_name="runtimes", overrides=[f"+model={name}"]).model


def compare_model(cfg: DictConfig, name: str, frame: torch.Tensor) -> dict[str, Any]:
    """Build, check and time every runner of model ``name``; returns its block of compare.json."""
    seeding.seed_everything(int(cfg.seed))
    model = build_detector(_model_config(name)).eval()
    runner_list = [tuple(r.split("/")) for r in cfg.runners]
    with tempfile.TemporaryDirectory() as tmp:
        runners = build_runners(model, frame, runner_list, Path(tmp))
        with torch.no_grad():
            ref = model([frame])
            diffs = {n: _max_diff(r([frame]), ref) for n, r in runners.items()}
        times = interleaved_latency(runners, frame, int(cfg.warmup), int(cfg.rounds), int(cfg.per_round))
        stages = {n: measure_speed(r, [frame], "cpu", warmup=1, iterations=int(cfg.stage_iterations),
                                   precision=n.split("/")[1], flops_model=model)["stages_ms"]
                  for n, r in runners.items()}
    base = statistics.median(times["torch/fp32"]) if "torch/fp32" in times else None
    rows = {}
    for n, t in times.items():
        med = statistics.median(t)
        rows[n] = {"median_ms": med, "p90_ms": _percentile(t, 0.9), "n": len(t),
                   "vs_torch_fp32": med / base if base else None, "max_abs_diff_vs_torch": diffs[n],
                   "stages_ms": stages[n], "latencies_ms": t}
    return {"model": name, "voxels": len(model.voxelizer([frame]).coords), "runners": rows}


def render(record: dict[str, Any], command: str) -> str:
    """The README of the comparison: machine, command, one table per model."""
    lines = ["# Deployment runtimes side by side (batch 1, the real KITTI frame)", "",
             f"Made by `{command}` on {record['device_name']}, {record['created_at']} "
             f"(git {record['git'].get('commit')}{', dirty' if record['git'].get('dirty') else ''}). "
             f"torch {record['versions']['torch']}, onnxruntime {record['versions'].get('onnxruntime')}, "
             f"openvino {record['versions'].get('openvino')}; {record['threads']} threads each.", "",
             "Random weights (seed 0: no KITTI-trained checkpoints of these configs exist here; latency does "
             "not depend on the weights' values, only on the pillar / voxel count of the frame). The machine "
             "is shared with other developers: the runners were timed in interleaved rounds (see "
             "`bench/deploy/compare.py`), so compare the **ratios** within a model, measured in one run; the "
             f"absolute times drift with the load. Frame: {record['frame']}.", ""]
    for m in record["models"]:
        lines += [f"## {m['model']} ({m['voxels']} voxels / pillars)", "",
                  "| runtime / precision | median ms | p90 ms | × torch fp32 | max abs diff of the head maps vs "
                  "torch | stages (ms, separate pass) |", "|---|---|---|---|---|---|"]
        for n, r in m["runners"].items():
            st = ", ".join(f"{k} {v:.0f}" for k, v in r["stages_ms"].items())
            lines.append(f"| {n} | {r['median_ms']:.0f} | {r['p90_ms']:.0f} | {r['vs_torch_fp32']:.2f} | "
                         f"{r['max_abs_diff_vs_torch']:.1e} | {st} |")
        lines.append("")
    return "\n".join(lines)


def run(cfg: DictConfig) -> dict[str, Any]:
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    path = Path(to_absolute_path(str(cfg.points)))
    if not path.is_file():
        raise FileNotFoundError(f"points={cfg.points}: {path} does not exist (give a KITTI velodyne .bin)")
    frame = torch.from_numpy(read_points(path))
    record = {"schema_version": 1, "frame": str(cfg.points), "device_name": device_name("cpu"),
              "machine": platform.machine(), "threads": torch.get_num_threads(), "git": metrics.git_info(),
              "created_at": metrics.utc_now(), "config": OmegaConf.to_container(cfg, resolve=True),
              "versions": {rt: runtime_version(rt) for rt in ("torch", "onnxruntime", "openvino")
                           if any(r.startswith(rt) for r in cfg.runners)},
              "models": [compare_model(cfg, str(m), frame) for m in cfg.models]}
    out = Path(to_absolute_path(str(cfg.out_dir)))
    atomic_write_json(out / "compare.json", record)
    command = "python -m bench.deploy.compare " + " ".join(sys.argv[1:])
    atomic_write_text(out / "README.md", render(record, command.strip()))
    return record


@hydra.main(version_base="1.3", config_path="../../configs", config_name="runtimes")
def main(cfg: DictConfig) -> None:
    rec = run(cfg)
    for m in rec["models"]:
        print(m["model"] + ": " + ", ".join(f"{n} {r['median_ms']:.0f} ms ({r['vs_torch_fp32']:.2f}x)"
                                            for n, r in m["runners"].items()))


if __name__ == "__main__":
    main()
