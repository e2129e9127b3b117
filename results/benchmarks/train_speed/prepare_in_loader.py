"""Training samples/s end to end, with the loop's loader worker, with and without the inputs
prepared in it (``train.speed.prepare_in_loader``), interleaved in one run.

    python results/benchmarks/train_speed/prepare_in_loader.py OUT.json [rounds] [steps] [models] [threads]   # repo root

``before_after.py`` times the step on batches made beforehand, so data loading is not in its
figures; here the work moved into the loader is. Each variant trains ``steps`` + 1 batches of 4
a round through :func:`bench.loop.engine.train_one_epoch` (the loop's own epoch, with a
``train.num_workers=1`` loader over the default set's train split, GT sampling and augmentation;
``threads`` torch threads, default 2: with 1 on a 2-core machine the worker has a core to itself), the first batch of each round untimed (the worker's start). A step's time is
the loop's: from the end of one step to the end of the next, waiting for the loader included.
All variants of a round see the same batches (the same epoch of the same seed); the order
alternates by round. Variants (``before_after.py``'s, same initial weights):

* ``filed``: the loop as issue 12 found it (what the 2x is measured against);
* ``now_bf16_cl``: today's step with the backbone in bf16 and channels-last (the main job's options);
* ``now_bf16_cl_prep``: the same, its loader worker also voxelizing and planning the rulebook.

``models``: comma-separated (default ``second_lite_cpu``). Writes OUT.json: per-variant median
step and samples/s, the data wait, and within-round ratios to ``filed`` and to ``now_bf16_cl``.
"""
from __future__ import annotations

import copy
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

sys.path.insert(0, str(Path(__file__).resolve().parent))
from before_after import CONFIGS, VARIANTS, as_filed  # noqa: E402

from bench.data.default import ensure_dataset  # noqa: E402
from bench.io_atomic import atomic_write_json  # noqa: E402
from bench.loop import engine, metrics, seeding  # noqa: E402
from bench.loop.engine import build_optimizer  # noqa: E402
from bench.loop.memory import PeakMemory  # noqa: E402
from bench.loop.timing import device_name  # noqa: E402
from bench.loop.train_speed import apply  # noqa: E402
from models.build import build_detector  # noqa: E402

NAMES = ("filed", "now_bf16_cl", "now_bf16_cl_prep")


def _round(model: torch.nn.Module, opt: torch.optim.Optimizer, ds, prepare: bool, epoch: int, steps: int,
           children_every_s: float) -> tuple[list[float], float]:
    """``steps`` timed steps (after one untimed) of epoch ``epoch``: their seconds and data wait."""
    collate = engine.PreparingCollate(model.preparer()) if prepare else None
    loader = engine.make_loader(ds, 4, shuffle=True, num_workers=1, seed=0, epoch=epoch, drop_last=True,
                                collate_fn=collate)
    times: list[float] = []
    with PeakMemory(children_every_s=children_every_s):
        res = engine.train_one_epoch(model, loader, opt, None, device="cpu", epoch=epoch, num_batches=steps + 1,
                                     grad_clip=10.0, progress=False,
                                     on_step=lambda step, terms, lr, norm, frames, s: times.append(s))
    return times[1:], res.data_wait_s


def bench_model(name: str, rounds: int, steps: int) -> dict:
    with initialize_config_dir(config_dir=str(CONFIGS), version_base=None):
        cfg = compose("train", overrides=[f"model={name}"])
    ensure_dataset(cfg.dataset)
    seeding.seed_everything(0)
    ds = engine.build_dataset(cfg.dataset, cfg.dataset.train_split, cfg.model.point_cloud_range, train=True, seed=0)
    base = build_detector(cfg.model)
    runs = {}
    for v in NAMES:
        old, opts, every = VARIANTS[v]
        m = copy.deepcopy(base).train()
        opts = apply(m, opts, "cpu")
        if old:
            as_filed(m)
        opt, _ = build_optimizer(m, lr=0.003, weight_decay=0.01, total_steps=10_000)
        _round(m, opt, ds, opts.prepare_in_loader, 99, 1, every)   # oneDNN picks its kernels on first use
        runs[v] = {"model": m, "opt": opt, "prepare": opts.prepare_in_loader, "every": every,
                   "steps": [], "wait": 0.0, "per_round": []}
    for r in range(rounds):
        for v in (NAMES if r % 2 == 0 else NAMES[::-1]):
            x = runs[v]
            times, wait = _round(x["model"], x["opt"], ds, x["prepare"], r, steps, x["every"])
            x["steps"] += times
            x["wait"] += wait
            x["per_round"].append(statistics.median(times))
    out = {}
    for v in NAMES:
        x = runs[v]
        vs = {ref: [a / b for a, b in zip(runs[ref]["per_round"], x["per_round"])] for ref in ("filed", "now_bf16_cl")}
        out[v] = {"step_ms_median": round(1e3 * statistics.median(x["steps"]), 1),
                  "samples_per_s": round(4 / statistics.median(x["steps"]), 3),
                  "data_wait_ms_per_step": round(1e3 * x["wait"] / (rounds * (steps + 1)), 1),
                  "round_medians_ms": [round(1e3 * t, 1) for t in x["per_round"]],
                  **{f"speedup_vs_{ref}_median": round(statistics.median(q), 3) for ref, q in vs.items()},
                  **{f"speedup_vs_{ref}_range": [round(min(q), 3), round(max(q), 3)] for ref, q in vs.items()}}
    return out


def main(out_path: str, rounds: int = 6, steps: int = 5, models: str = "second_lite_cpu", threads: int = 2) -> None:
    torch.set_num_threads(threads)
    t0 = time.time()
    res = {m: bench_model(m, rounds, steps) for m in models.split(",")}
    record = {"command": "python results/benchmarks/train_speed/prepare_in_loader.py " + " ".join(sys.argv[1:]),
              "cpu": device_name("cpu"), "threads": threads, "num_workers": 1, "batch_size": 4, "rounds": rounds,
              "steps_per_round": steps, "git": metrics.git_info(), "created_at": metrics.utc_now(),
              "wall_s": round(time.time() - t0), "models": res}
    atomic_write_json(Path(out_path), record)
    for m, r in res.items():
        print(m, json.dumps({v: (x["step_ms_median"], x["speedup_vs_filed_median"], x["speedup_vs_now_bf16_cl_median"])
                             for v, x in r.items()}))


if __name__ == "__main__":
    main(sys.argv[1], *(int(a) for a in sys.argv[2:4]), *sys.argv[4:5], *(int(a) for a in sys.argv[5:6]))
