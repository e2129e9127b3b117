"""Where PV-RCNN++'s CPU training step goes, stage by stage (one torch thread).

    python results/benchmarks/train_speed/pv_rcnn_stages.py [OUT.txt] [STEPS]    # repo root

Times the stages of ``pv_rcnn_pp_cpu``'s ``loss`` (wall clock of each module's call, summed over
STEPS steps after one warm-up step; default 3) on the augmented batches of 4 that
``before_after.py`` uses, then backward + AdamW. The stages nest inside ``FORWARD``: ``pfe`` (the
keypoints and their VectorPool features), ``roi_pool`` (RoI-grid pooling), ``encoder`` (the sparse
3D convolutions), ``backbone`` (BEV 2D convolutions), ``head`` (the center head), ``propose``
(decoding and NMS), ``assign`` / ``point_targets`` / losses.
"""
from __future__ import annotations

import collections
import functools
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from before_after import model_and_batches  # noqa: E402

from bench.io_atomic import atomic_write_text  # noqa: E402
from bench.loop.engine import build_optimizer  # noqa: E402


def _timed(totals: dict[str, float], obj: object, name: str, label: str) -> None:
    """Replace ``obj.name`` by a wrapper that adds its wall time to ``totals[label]``."""
    f = getattr(obj, name)

    @functools.wraps(f)
    def g(*a, **k):
        t0 = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            totals[label] += time.perf_counter() - t0
    setattr(obj, name, g)


def main(out: str | None, steps: int) -> str:
    torch.set_num_threads(1)
    m, batches = model_and_batches("pv_rcnn_pp_cpu")
    m.train()
    totals: dict[str, float] = collections.defaultdict(float)
    for obj, name, label in ((m.encoder, "forward_multi_scale", "encoder"), (m.backbone, "forward", "backbone"),
                             (m.head, "forward", "head"), (m.head, "loss", "head.loss"), (m, "propose", "propose"),
                             (m.roi_head, "assign_targets", "assign"), (m.pfe, "forward", "pfe"),
                             (m.point_head, "targets", "point_targets"), (m.roi_pool, "forward", "roi_pool"),
                             (m.roi_head, "forward", "roi_head"), (m.roi_head, "loss", "roi_loss")):
        _timed(totals, obj, name, label)
    opt, _ = build_optimizer(m, lr=0.003, weight_decay=0.01, total_steps=10_000)
    for i in range(steps + 1):
        if i == 1:
            totals.clear()   # the first step picks oneDNN's kernels
        b = batches[i % len(batches)]
        t0 = time.perf_counter()
        loss = m.loss(b.points, b.boxes, b.labels)["loss"]
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        totals["FORWARD"] += t1 - t0
        totals["BACKWARD+OPTIMIZER"] += time.perf_counter() - t1
    lines = [f"pv_rcnn_pp_cpu, batch 4, 1 thread, {steps} steps after one warm-up (ms a step):"]
    lines += [f"{k:20s} {1e3 * v / steps:8.0f}" for k, v in sorted(totals.items(), key=lambda x: -x[1])]
    text = "\n".join(lines) + "\n"
    if out:
        atomic_write_text(Path(out), text)
    return text


if __name__ == "__main__":
    print(main(sys.argv[1] if len(sys.argv) > 1 else None, int(sys.argv[2]) if len(sys.argv) > 2 else 3), end="")
