"""One training step in one process against the same step split over two DDP ranks, in one run.

    python results/benchmarks/train_speed/ddp_ranks.py OUT.json [rounds] [steps] [model]   # repo root

Why: spconv's CPU convolutions run on one thread (``models/encoders/spconv_shim.py``: they race
at two), so SECOND-lite's sparse middle leaves the second core idle in a one-process step. Two
``torchrun`` ranks of one thread each (gloo, synchronised BatchNorm, gradients averaged by DDP:
the loop's ``torchrun --nproc_per_node=2 -m bench.train ... threads=1 dist.sync_bn=true``) each
run half of the batch, the sparse middle included, on their own core.

Variants, the same initial model (seed 0) and the same 6 augmented batches of 4 of the default
set's train split (those of ``before_after.py``):

* ``filed``: one process, 2 threads, the loop as issue 12 found it (``before_after.as_filed``);
* ``now``, ``now_bf16_cl``: one process, 2 threads, the loop today in fp32, and with the backbone
  in bf16 and channels-last 2D convolutions (the main job's options where ``auto`` picks bf16);
* ``ddp2``, ``ddp2_bf16_cl``: the same two, on two ranks of one thread each (spawned processes
  that stay alive between rounds; rank r trains frames 2r and 2r + 1 of each batch) with
  ``bench.distributed``'s ``CpuSyncBatchNorm`` and ``wrap_ddp``, as the loop builds them;
* ``ddp2_own_bn``, ``ddp2_own_bn_bf16_cl``: ``ddp2`` and ``ddp2_bf16_cl`` without synchronised BatchNorm (each rank's statistics over its own
  2 frames: ``dist.sync_bn=false``, a different model from one process's), to see what the
  statistics' all-reduces cost.
* ``now_bf16_cl_prep``, ``ddp2_own_bn_bf16_cl_prep`` (added 2026-12-25): ``now_bf16_cl`` and
  ``ddp2_own_bn_bf16_cl`` starting from voxels and rulebook prepared before the step, as
  ``train.speed.prepare_in_loader``'s worker prepares them (not in the step's time here: see
  ``prepare_in_loader.py`` for the loop end to end).

Rounds interleave every variant (the order alternating); a variant's ratio is ``filed``'s median
step over its own in the same round. A DDP step is rank 0's forward + backward (with the gradient
all-reduce) + clipping + AdamW, which every rank waits for. Writes OUT.json.
"""
from __future__ import annotations

import copy
import json
import os
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import torch
import torch.multiprocessing as mp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from before_after import VARIANTS as FILED_VARIANTS  # noqa: E402
from before_after import as_filed, model_and_batches, prepared  # noqa: E402

from bench import distributed as D  # noqa: E402
from bench.data.types import Batch  # noqa: E402
from bench.io_atomic import atomic_write_json  # noqa: E402
from bench.loop import metrics  # noqa: E402
from bench.loop.engine import build_optimizer  # noqa: E402
from bench.loop.train_speed import VariantTimes, _timed_step, apply  # noqa: E402

LOCAL = {"filed": FILED_VARIANTS["filed"][1], "now": FILED_VARIANTS["now"][1],
         "now_bf16_cl": FILED_VARIANTS["now_bf16_cl"][1], "now_bf16_cl_prep": FILED_VARIANTS["now_bf16_cl_prep"][1]}
RANKED = {"ddp2": FILED_VARIANTS["now"][1], "ddp2_bf16_cl": FILED_VARIANTS["now_bf16_cl"][1],
          "ddp2_own_bn": FILED_VARIANTS["now"][1],   # BatchNorm statistics of each rank's 2 frames
          "ddp2_own_bn_bf16_cl": FILED_VARIANTS["now_bf16_cl"][1],
          "ddp2_own_bn_bf16_cl_prep": FILED_VARIANTS["now_bf16_cl_prep"][1]}


def half(batch: Batch, rank: int, ranks: int) -> Batch:
    """Rank ``rank``'s share of ``batch``: the frames the loop's sampler would give it."""
    n = len(batch) // ranks
    s = slice(rank * n, (rank + 1) * n)
    return Batch(batch.frame_ids[s], batch.points[s], batch.boxes[s], batch.labels[s],
                 batch.difficulty[s], batch.point_labels[s])


def worker(rank: int, ranks: int, port: int, blob: str, conn) -> None:
    """A rank: its own model per variant, then timed steps whenever the parent asks."""
    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(ranks),
                      LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(ranks))
    ctx = D.init("cpu")
    state = torch.load(blob, weights_only=False)
    runs = {}
    for v, opts in RANKED.items():
        m = copy.deepcopy(state["model"]).train()
        m = m if "own_bn" in v else D.sync_batchnorm(m, "cpu")
        apply(m, opts, "cpu")
        loss = D.wrap_ddp(m, ctx)
        opt, _ = build_optimizer(m, lr=0.003, weight_decay=0.01, total_steps=10_000)
        shim = SimpleNamespace(loss=loss, parameters=m.parameters)
        halves = [half(b, rank, ranks) for b in state["batches"]]
        data = prepared(m, halves) if opts.prepare_in_loader else halves
        for i in range(2):
            _timed_step(shim, opt, data[i], VariantTimes(), 10.0)
        runs[v] = (shim, opt, data)
    conn.send("ready")
    while (msg := conn.recv()) != "stop":
        v, r, steps = msg
        shim, opt, data = runs[v]
        t = VariantTimes()
        for s in range(steps):
            _timed_step(shim, opt, data[(r * steps + s) % len(data)], t, 10.0)
        conn.send(t.total)
    D.shutdown()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(out_path: str, rounds: int = 6, steps: int = 3, model: str = "second_lite_cpu") -> None:
    torch.set_num_threads(2)
    t0 = time.time()
    base, batches = model_and_batches(model)
    local = {}
    for v, opts in LOCAL.items():
        m = copy.deepcopy(base).train()
        apply(m, opts, "cpu")
        if v == "filed":
            as_filed(m)
        opt, _ = build_optimizer(m, lr=0.003, weight_decay=0.01, total_steps=10_000)
        data = prepared(m, batches) if opts.prepare_in_loader else batches
        for i in range(2):
            _timed_step(m, opt, data[i], VariantTimes(), 10.0)
        local[v] = (m, opt, data)
    with tempfile.TemporaryDirectory() as tmp:
        blob = str(Path(tmp) / "state.pt")
        torch.save({"model": base, "batches": batches}, blob)
        mpc = mp.get_context("spawn")
        port, pipes, procs = free_port(), [], []
        for rank in range(2):
            a, b = mpc.Pipe()
            p = mpc.Process(target=worker, args=(rank, 2, port, blob, b))
            p.start()
            pipes.append(a)
            procs.append(p)
        assert all(c.recv() == "ready" for c in pipes)
        per_round: dict[str, list[float]] = {v: [] for v in (*LOCAL, *RANKED)}
        steps_s: dict[str, list[float]] = {v: [] for v in per_round}
        names = list(per_round)
        for r in range(rounds):
            for v in (names if r % 2 == 0 else names[::-1]):
                if v in LOCAL:
                    m, opt, data = local[v]
                    t = VariantTimes()
                    for s in range(steps):
                        _timed_step(m, opt, data[(r * steps + s) % len(data)], t, 10.0)
                    times = t.total
                else:
                    for c in pipes:
                        c.send((v, r, steps))
                    times = [c.recv() for c in pipes][0]   # rank 0's; the ranks wait for each other
                steps_s[v] += times
                per_round[v].append(statistics.median(times))
        for c in pipes:
            c.send("stop")
        for p in procs:
            p.join(60)
    res = {}
    for v in names:
        ratios = [a / b for a, b in zip(per_round["filed"], per_round[v])]
        med = statistics.median(steps_s[v])
        res[v] = {"step_ms_median": round(1e3 * med, 1), "samples_per_s": round(4 / med, 3),
                  "speedup_vs_filed_median": round(statistics.median(ratios), 3),
                  "speedup_vs_filed_range": [round(min(ratios), 3), round(max(ratios), 3)],
                  "round_medians_ms": [round(1e3 * x, 1) for x in per_round[v]]}
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), "unknown")
    record = {"command": "python results/benchmarks/train_speed/ddp_ranks.py " + " ".join(sys.argv[1:]),
              "cpu": cpu, "cores": os.cpu_count(), "model": model, "batch_size": 4, "rounds": rounds,
              "steps_per_round": steps, "git": metrics.git_info(), "created_at": metrics.utc_now(),
              "wall_s": round(time.time() - t0), "variants": res}
    atomic_write_json(Path(out_path), record)
    print(json.dumps({v: (x["step_ms_median"], x["speedup_vs_filed_median"], x["speedup_vs_filed_range"])
                      for v, x in res.items()}))


if __name__ == "__main__":
    main(sys.argv[1], *(int(a) for a in sys.argv[2:4]), *sys.argv[4:5])
