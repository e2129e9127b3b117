"""SECOND-lite's training step with the step-time options of train.speed, interleaved, 2 threads.

    python results/main_job/second_lite/step_options.py      # repo root

Batches of the default set's train split (``before_after.model_and_batches``), 2 warm-up steps a
variant, then 3 rounds of 3 steps each, the variants in turn; prints each round's median step
(ms) and the median over rounds of fp32 / variant.
"""
from __future__ import annotations

import copy
import statistics
import sys

import torch

from bench.loop.engine import build_optimizer
from bench.loop.train_speed import SpeedOptions, VariantTimes, _timed_step, apply

sys.path.insert(0, "results/benchmarks/train_speed")
from before_after import model_and_batches  # noqa: E402

VARIANTS = {"fp32": SpeedOptions(), "cl": SpeedOptions(channels_last=True),
            "bf16bb": SpeedOptions(bf16_stages=("backbone",)),
            "bf16bb_cl": SpeedOptions(bf16_stages=("backbone",), channels_last=True)}


def main() -> None:
    torch.set_num_threads(2)
    base, batches = model_and_batches("second_lite_cpu")
    models = {}
    for name, options in VARIANTS.items():
        m = copy.deepcopy(base).train()
        apply(m, options, "cpu")
        opt, _ = build_optimizer(m, lr=0.003, weight_decay=0.01, total_steps=10_000)
        models[name] = (m, opt)
        for i in range(2):
            _timed_step(m, opt, batches[i], VariantTimes(), 10.0)
    ms: dict[str, list[float]] = {k: [] for k in VARIANTS}
    for _ in range(3):
        for name, (m, opt) in models.items():
            t = VariantTimes()
            for i in range(2, 5):
                _timed_step(m, opt, batches[i], t, 10.0)
            ms[name].append(1e3 * statistics.median(t.total))
    for name, times in ms.items():
        ratio = statistics.median(a / b for a, b in zip(ms["fp32"], times))
        print(name, [round(x) for x in times], "ratio fp32/k", round(ratio, 2))


if __name__ == "__main__":
    main()
