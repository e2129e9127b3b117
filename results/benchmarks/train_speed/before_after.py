"""Training step of the loop as issue 12 found it against the loop now, interleaved in one run.

    python results/benchmarks/train_speed/before_after.py OUT.json [rounds] [steps] [models]   # repo root

For pointpillars_cpu, pillarbin_cpu and second_lite_cpu on the default synthetic set's train
split (batch 4, GT sampling and augmentation, 2 torch threads), times forward + backward +
optimizer step of three variants of the same initial model, the order alternating by round:

* ``filed``: the loop when issue 12 was filed (2026-12-16): the dense PFN (every padding row
  through the linear layer and BatchNorm), the dense per-class anchor assignment
  (``assign_targets`` with the nearest-BEV IoU over all anchors of a class), the anchor head's box
  and direction losses over every anchor (``AnchorHead.dense_box_loss``; since 2026-12-23 the
  head computes them on the positive anchors only), and the memory
  sampler listing the child processes at every 10 ms sample (``PeakMemory(children_every_s=0)``,
  results/benchmarks/memory_sampler/). The dense paths are still the library's own
  (``PillarEncoder``'s multi-layer path, ``assign_targets``); this script only selects them.
* ``now``: the loop's defaults today (PFN on real points, windowed anchor assignment, the
  sampler listing children once a second), fp32.
* ``now_bf16``: ``now`` with ``train.speed.bf16_stages=[backbone]``.
* ``now_bf16_cl``: ``now_bf16`` with channels-last 2D convolutions, the options of the main job's
  ``train=quickstart`` where its ``auto`` picks bf16 (added 2026-12-22; records made before have
  three variants).
* ``now_bf16_cl_prep``: ``now_bf16_cl`` starting from the batch's voxels (and a sparse encoder's
  rulebook) prepared before the step, as ``train.speed.prepare_in_loader`` has the loader's
  worker do (added 2026-12-25). The preparation is not in this step's time: it is data loading,
  timed end to end with the loader by ``prepare_in_loader.py``.

``models``: a comma-separated subset of the three (default all).

Each variant's steps run inside its own ``PeakMemory``, as the loop keeps one open for the whole
training phase. Writes OUT.json (per-round medians, within-round ratios to ``filed``).
"""
from __future__ import annotations

import copy
import functools
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from bench.data.default import ensure_dataset
from bench.io_atomic import atomic_write_json
from bench.loop import engine, metrics, seeding
from bench.loop.engine import build_optimizer
from bench.loop.memory import PeakMemory
from bench.loop.timing import device_name
from bench.loop.train_speed import SpeedOptions, VariantTimes, _timed_step, apply, prepared_batches, time_data
from models.build import build_detector
from models.heads.anchor_targets import nearest_bev_iou

MODELS = ("pointpillars_cpu", "pillarbin_cpu", "second_lite_cpu")
CONFIGS = Path(__file__).resolve().parents[3] / "configs"


def as_filed(model: torch.nn.Module) -> None:
    """Select the dense PFN, the dense per-class anchor assignment and the anchor head's box and
    direction losses over every anchor (the code of 2026-12-16)."""
    if hasattr(model.encoder, "_sparse_ok"):
        model.encoder._sparse_ok = lambda: False
    if hasattr(model.head, "iou_fn"):
        # AnchorHead takes the windowed path only for nearest_bev_iou itself; the same function
        # under another name goes through assign_targets, the dense per-class assignment.
        model.head.iou_fn = functools.partial(nearest_bev_iou)
    if hasattr(model.head, "dense_box_loss"):
        model.head.dense_box_loss = True   # box and direction losses over every anchor (until 2026-12-23)


VARIANTS = {  # name: (select the old paths, speed options, seconds between child listings)
    "filed": (True, SpeedOptions(batch_targets=False), 0.0),
    "now": (False, SpeedOptions(batch_targets=False), 1.0),
    "now_bf16": (False, SpeedOptions(bf16_stages=("backbone",), batch_targets=False), 1.0),
    "now_bf16_cl": (False, SpeedOptions(bf16_stages=("backbone",), channels_last=True, batch_targets=False), 1.0),
    "now_bf16_cl_prep": (False, SpeedOptions(bf16_stages=("backbone",), channels_last=True, batch_targets=False,
                                             prepare_in_loader=True), 1.0),
}


def prepared(model: torch.nn.Module, batches: list) -> list:
    """The batches with the voxels (and rulebook) a ``prepare_in_loader`` worker would add."""
    return prepared_batches(model, batches)[0]


def model_and_batches(name: str) -> tuple[torch.nn.Module, list]:
    """The model (seed 0) and 6 augmented batches of 4 from the default set's train split."""
    with initialize_config_dir(config_dir=str(CONFIGS), version_base=None):
        cfg = compose("train", overrides=[f"model={name}"])
    ensure_dataset(cfg.dataset)
    seeding.seed_everything(0)
    ds = engine.build_dataset(cfg.dataset, cfg.dataset.train_split, cfg.model.point_cloud_range, train=True, seed=0)
    batches = time_data(ds, 4, 6, 0)["batches"]
    return build_detector(cfg.model), batches


def bench_model(name: str, rounds: int, steps: int) -> dict:
    base, batches = model_and_batches(name)
    runs = {}
    for v, (old, opts, _) in VARIANTS.items():
        m = copy.deepcopy(base).train()
        apply(m, opts, "cpu")
        if old:
            as_filed(m)
        opt, _ = build_optimizer(m, lr=0.003, weight_decay=0.01, total_steps=10_000)
        data = prepared(m, batches) if opts.prepare_in_loader else batches
        for i in range(2):  # oneDNN picks its kernels on first use
            _timed_step(m, opt, data[i], VariantTimes(), 10.0)
        runs[v] = (m, opt, VariantTimes(), data)
    names = list(VARIANTS)
    for r in range(rounds):
        for v in (names if r % 2 == 0 else names[::-1]):
            m, opt, t, data = runs[v]
            n0 = len(t.total)
            with PeakMemory(children_every_s=VARIANTS[v][2]):
                for s in range(steps):
                    _timed_step(m, opt, data[(r * steps + s) % len(data)], t, 10.0)
            t.per_round.append(statistics.median(t.total[n0:]))
    out = {}
    for v in names:
        t = runs[v][2]
        ratios = [a / b for a, b in zip(runs["filed"][2].per_round, t.per_round)]
        out[v] = {"step_ms_median": round(1e3 * statistics.median(t.total), 1),
                  "forward_ms_median": round(1e3 * statistics.median(t.forward), 1),
                  "backward_ms_median": round(1e3 * statistics.median(t.backward), 1),
                  "samples_per_s": round(4 / statistics.median(t.total), 3),
                  "speedup_vs_filed_median": round(statistics.median(ratios), 3),
                  "speedup_vs_filed_range": [round(min(ratios), 3), round(max(ratios), 3)],
                  "round_medians_ms": [round(1e3 * x, 1) for x in t.per_round]}
    return out


def main(out_path: str, rounds: int = 6, steps: int = 3, models: str = ",".join(MODELS)) -> None:
    torch.set_num_threads(2)
    t0 = time.time()
    res = {m: bench_model(m, rounds, steps) for m in models.split(",")}
    record = {"command": "python results/benchmarks/train_speed/before_after.py " + " ".join(sys.argv[1:]),
              "cpu": device_name("cpu"), "threads": 2, "batch_size": 4, "rounds": rounds, "steps_per_round": steps,
              "git": metrics.git_info(), "created_at": metrics.utc_now(), "wall_s": round(time.time() - t0),
              "models": res}
    atomic_write_json(Path(out_path), record)
    for m, r in res.items():
        print(m, json.dumps({v: (x["step_ms_median"], x["speedup_vs_filed_median"], x["speedup_vs_filed_range"])
                             for v, x in r.items()}))


if __name__ == "__main__":
    main(sys.argv[1], *(int(a) for a in sys.argv[2:4]), *sys.argv[4:5])
