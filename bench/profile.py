"""``python -m bench.profile model=NAME [checkpoint=PATH] [points=FILE.bin] [device=cpu|cuda] [precision=fp32|bf16|int8]
[runtime=auto|torch|onnxruntime|openvino]``

``python -m bench.profile mode=train model=NAME [dataset=...]``: training throughput of the
``train_bench.variants`` (:mod:`bench.loop.train_speed`), written to ``train_speed.json``.

A thin wrapper over :func:`bench.loop.profiling.profile` (also :func:`bench.api.profile`):
memory and speed of a detector without training. Writes
``<results_dir>/profile/<run_name>/profile.json``; the schema is in :mod:`bench.loop.profiling`.
"""
from __future__ import annotations

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from bench.api import profile
from bench.cli_errors import run_cli
from bench.configs import CONFIG_DIR
from bench.loop.config import check_overrides, register_resolvers
from bench.loop.train_speed import format_record

register_resolvers()


@hydra.main(version_base="1.3", config_path="configs", config_name="profile")
def main(cfg: DictConfig) -> None:
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    rec = profile(cfg, out_dir)
    if cfg.mode == "train":
        print(format_record(rec) + f"\n-> {out_dir / 'train_speed.json'}")
        return
    s = rec["speed"]
    stages = ", ".join(f"{k} {v:.1f}" for k, v in s["stages_ms"].items())
    print(f"{rec['model']} on {s['device_name']} ({rec['precision']}): median {s['latency_ms']['median']:.1f} ms, "
          f"p90 {s['latency_ms']['p90']:.1f} ms, {s['fps']:.1f} FPS; stages (ms): {stages}; "
          f"{s['params'] / 1e6:.2f} M params, {s['flops_per_frame'] / 1e9:.1f} GFLOP/frame; "
          f"peak RSS {rec['memory']['inference']['cpu_rss_peak_mb']:.0f} MiB -> {out_dir / 'profile.json'}")


def cli() -> None:
    problem = check_overrides(str(CONFIG_DIR), "profile", sys.argv[1:])
    if problem:
        print(f"Error in the command line: {problem}", file=sys.stderr)
        sys.exit(2)
    run_cli(main)


if __name__ == "__main__":
    cli()
