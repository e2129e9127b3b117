"""What the loop's RSS sampler costs a training step, variants interleaved round by round.

    python results/benchmarks/memory_sampler/run.py [rounds] [steps]    # from the repository root

A pointpillars_cpu training step (batch 2, the real KITTI frame 000134 and its mirror, 2 torch
threads; the step of tests/bench_models.py) with no sampler, with bench.loop.memory.PeakMemory
listing the children at every 10 ms sample (the sampler before 2026-12-21), and listing them
once a second (the sampler now). Prints and writes results.json beside this file: per-round
medians and the within-round ratios to 'off'.
"""
from __future__ import annotations

import json
import platform
import statistics
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import psutil
import torch

from bench.data.kitti import read_points
from bench.io_atomic import atomic_write_json
from bench.loop.memory import PeakMemory
from models.build import build_detector, compose_model

FRAME = Path("../shared/kitti_samples/training/velodyne_reduced/000134.bin")
VARIANTS = {"off": None, "list_children_every_sample": 0.0, "list_children_every_1s": 1.0}


def main(rounds: int = 8, steps: int = 4) -> None:
    torch.set_num_threads(2)
    torch.manual_seed(0)
    points = torch.from_numpy(read_points(FRAME))
    det = build_detector(compose_model("pointpillars_cpu")).train()
    opt = torch.optim.AdamW(det.parameters(), lr=1e-3)
    boxes, labels = torch.tensor([[20.0, 2.0, -0.9, 3.9, 1.6, 1.56, 0.3]]), torch.tensor([0])

    def step() -> float:
        t0 = time.perf_counter()
        loss = det.loss([points, points.flip(0)], [boxes, boxes], [labels, labels])["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return time.perf_counter() - t0
    for _ in range(3):
        step()
    names = list(VARIANTS)
    per_round: dict[str, list[float]] = {n: [] for n in names}
    for r in range(rounds):
        for name in names[r % 3:] + names[: r % 3]:          # the order rotates from round to round
            every = VARIANTS[name]
            with nullcontext() if every is None else PeakMemory(children_every_s=every):
                per_round[name].append(statistics.median(step() for _ in range(steps)))
    ratios = {n: [a / b for a, b in zip(per_round[n], per_round["off"])] for n in names}
    proc = psutil.Process()
    t0 = time.perf_counter()
    for _ in range(100):
        proc.children(recursive=True)
    children_ms = (time.perf_counter() - t0) * 10          # per call, over 100 calls
    out = {"command": "python results/benchmarks/memory_sampler/run.py " + " ".join(sys.argv[1:]),
           "machine": platform.processor() or platform.machine(), "cpu": _cpu(), "threads": 2,
           "rounds": rounds, "steps": steps,
           "children_listing_ms": round(children_ms, 2), "processes_on_machine": len(psutil.pids()),
           "median_step_ms": {n: round(1e3 * statistics.median(v), 1) for n, v in per_round.items()},
           "ratio_to_off_median": {n: round(statistics.median(v), 3) for n, v in ratios.items()},
           "ratio_to_off_range": {n: [round(min(v), 3), round(max(v), 3)] for n, v in ratios.items()},
           "per_round_ms": {n: [round(1e3 * x, 1) for x in v] for n, v in per_round.items()}}
    atomic_write_json(Path(__file__).with_name("results.json"), out)
    print(json.dumps({k: out[k] for k in ("median_step_ms", "ratio_to_off_median", "ratio_to_off_range",
                                          "children_listing_ms", "processes_on_machine")}, indent=1))


def _cpu() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
