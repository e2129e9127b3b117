"""torch.profiler table of one DDP rank's training step of SECOND-lite, in one process.

    python results/benchmarks/train_speed/rank_step_profile.py OUT.txt   # repo root

What one rank of ``torchrun --nproc_per_node=2 ... threads=1`` computes: one torch thread, 2 of
the 4 frames of the ``before_after.py`` batches, the bf16 backbone and channels-last
(``now_bf16_cl``), no process group (the collectives are not in this table). Two warm-up steps,
then 4 profiled steps; OUT.txt gets the step times and the ops by self CPU time.
"""
from __future__ import annotations

import copy
import sys
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parent))
from before_after import VARIANTS, model_and_batches  # noqa: E402
from ddp_ranks import half  # noqa: E402

from bench.io_atomic import atomic_write_text  # noqa: E402
from bench.loop import metrics  # noqa: E402
from bench.loop.engine import build_optimizer  # noqa: E402
from bench.loop.train_speed import VariantTimes, _timed_step, apply  # noqa: E402


def main(out_path: str) -> None:
    torch.set_num_threads(1)
    base, batches = model_and_batches("second_lite_cpu")
    model = copy.deepcopy(base).train()
    apply(model, VARIANTS["now_bf16_cl"][1], "cpu")
    opt, _ = build_optimizer(model, lr=0.003, weight_decay=0.01, total_steps=10_000)
    halves = [half(b, 0, 2) for b in batches]
    for i in range(2):
        _timed_step(model, opt, halves[i], VariantTimes(), 10.0)
    t = VariantTimes()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for i in range(4):
            _timed_step(model, opt, halves[i], t, 10.0)
    lines = [f"# python results/benchmarks/train_speed/rank_step_profile.py {out_path}",
             f"# git {metrics.git_info()}, {metrics.utc_now()}",
             f"# step ms {[round(x * 1e3) for x in t.total]}, forward {[round(x * 1e3) for x in t.forward]}, "
             f"backward {[round(x * 1e3) for x in t.backward]}",
             prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25)]
    atomic_write_text(Path(out_path), "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main(sys.argv[1])
