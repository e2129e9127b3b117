"""PV-RCNN++'s neighbour search before and after the top-k selection, measured in one run.

    python results/benchmarks/train_speed/pv_rcnn_neighbors.py OUT.json [ROUNDS] [STEPS]   # repo root

``cube_neighbors`` (``models/pv_rcnn_pp/vector_pool.py``) keeps each query's 32 nearest support
points inside its cube. As filed it formed the pairs in cells one cube wide, sorted them by point
index, then sorted every pair twice (stably by distance, then by centre): :func:`by_sorting`
below is that selection, kept here as the baseline. Now the cells are half a cube wide (3.4x the
pairs tested instead of 8x) and one int64 key a pair (distance bits, point index) is picked per
centre by ``topk``. Both give the same neighbours in the same order; this script checks that on
every call it times, then

* ``calls``: every ``cube_neighbors`` call of ``pv_rcnn_pp_cpu``'s training forward on two augmented
  batches of 4 (the arguments captured once), ROUNDS rounds, the two versions alternating;
* ``steps``: whole training steps (forward, backward, AdamW) of two copies of the model, one per
  version, alternating step by step on the same batches, STEPS each; the losses must be equal.

One torch thread. Writes OUT.json (medians, ratios, the device).
"""
from __future__ import annotations

import copy
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from before_after import model_and_batches  # noqa: E402

import models.pv_rcnn_pp.vector_pool as vp  # noqa: E402
from bench.io_atomic import atomic_write_json  # noqa: E402
from bench.loop.engine import build_optimizer  # noqa: E402
from bench.loop.timing import device_name  # noqa: E402

CURRENT = vp.cube_neighbors


def by_sorting(centers, points, half, max_neighbors=1000, order="nearest"):
    """The selection as filed (``order="nearest"`` only): pairs by centre and index from one-cube
    cells, a stable sort by distance, a stable sort by centre, the first ``max_neighbors``."""
    M = centers.shape[0]
    qi, pj = vp.cube_pairs(centers, points, half, cells_per_cube=1)
    if qi.numel() == 0:
        return centers.new_zeros((M, 0), dtype=torch.long), centers.new_zeros((M, 0), dtype=torch.bool)
    d2 = ((points[pj] - centers[qi]) ** 2).sum(-1)
    by_dist = torch.sort(d2, stable=True).indices
    by_centre = by_dist[torch.sort(qi[by_dist], stable=True).indices]
    qi, pj = qi[by_centre], pj[by_centre]
    count = torch.bincount(qi, minlength=M)
    rank = torch.arange(qi.numel()) - (count.cumsum(0) - count)[qi]
    k = min(int(max_neighbors), int(count.max()))
    keep = rank < k
    idx = torch.zeros((M, k), dtype=torch.long)
    valid = torch.zeros((M, k), dtype=torch.bool)
    idx[qi[keep], rank[keep]] = pj[keep]
    valid[qi[keep], rank[keep]] = True
    return idx, valid


VERSIONS = {"filed": by_sorting, "topk": CURRENT}


def capture(model, batches) -> list[tuple]:
    calls = []

    def record(c, p, half, k=1000, order="nearest"):
        calls.append((c.detach().clone(), p.detach().clone(), half, k, order))
        return CURRENT(c, p, half, k, order)
    vp.cube_neighbors = record
    try:
        for b in batches:
            model.loss(b.points, b.boxes, b.labels)
    finally:
        vp.cube_neighbors = CURRENT
    return calls


def time_calls(calls, rounds: int) -> dict:
    for args in calls:
        a, b = by_sorting(*args), CURRENT(*args)
        if not (torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])):
            raise AssertionError(f"the two selections differ (half={args[2]})")
    times: dict[str, list[float]] = {v: [] for v in VERSIONS}
    for r in range(rounds):
        for v in (list(VERSIONS) if r % 2 == 0 else list(VERSIONS)[::-1]):
            t0 = time.perf_counter()
            for args in calls:
                VERSIONS[v](*args)
            times[v].append(time.perf_counter() - t0)
    med = {v: statistics.median(t) for v, t in times.items()}
    return {"n_calls": len(calls), "median_s": med, "ratio_filed_over_topk": med["filed"] / med["topk"],
            "round_ratios": [f / t for f, t in zip(times["filed"], times["topk"])]}


def time_steps(base, batches, steps: int) -> dict:
    runs = {}
    for v in VERSIONS:
        m = copy.deepcopy(base).train()
        runs[v] = (m, build_optimizer(m, lr=0.003, weight_decay=0.01, total_steps=10_000)[0], [], [])
    for i in range(steps + 1):                       # step 0 warms oneDNN up, not timed
        for v in (list(VERSIONS) if i % 2 == 0 else list(VERSIONS)[::-1]):
            m, opt, ts, losses = runs[v]
            vp.cube_neighbors = VERSIONS[v]
            b = batches[i % len(batches)]
            torch.manual_seed(i)                     # the RoI sampler draws: the same draws each
            t0 = time.perf_counter()
            loss = m.loss(b.points, b.boxes, b.labels)["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if i:
                ts.append(time.perf_counter() - t0)
            losses.append(float(loss))
    vp.cube_neighbors = CURRENT
    if runs["filed"][3] != runs["topk"][3]:
        raise AssertionError(f"losses differ: {runs['filed'][3]} vs {runs['topk'][3]}")
    med = {v: statistics.median(r[2]) for v, r in runs.items()}
    return {"steps": steps, "median_step_s": med, "ratio_filed_over_topk": med["filed"] / med["topk"],
            "losses_equal": True, "losses": runs["topk"][3]}


def main(out: str, rounds: int = 5, steps: int = 6) -> dict:
    torch.set_num_threads(1)
    model, batches = model_and_batches("pv_rcnn_pp_cpu")
    model.train()
    result = {"model": "pv_rcnn_pp_cpu", "batch": 4, "threads": 1, "device": device_name("cpu"),
              "command": f"python results/benchmarks/train_speed/pv_rcnn_neighbors.py {out} {rounds} {steps}",
              "calls": time_calls(capture(copy.deepcopy(model), batches[:2]), rounds),
              "steps": time_steps(model, batches, steps)}
    atomic_write_json(Path(out), result)
    return result


if __name__ == "__main__":
    r = main(sys.argv[1], *(int(a) for a in sys.argv[2:4]))
    print(f"calls: {r['calls']['ratio_filed_over_topk']:.2f}x, steps: {r['steps']['ratio_filed_over_topk']:.2f}x "
          f"({r['steps']['median_step_s']['filed']:.2f} s -> {r['steps']['median_step_s']['topk']:.2f} s)")
