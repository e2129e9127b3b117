"""Distributed data-parallel plumbing for ``torchrun`` (torch.distributed; gloo on CPU, NCCL on GPU).

``torchrun --nproc_per_node=N -m bench.train ...`` sets RANK / WORLD_SIZE / LOCAL_RANK; without
them everything here degrades to a single process, so the loop calls these helpers
unconditionally. What the loop relies on:

* :func:`init` joins the process group with a timeout on every collective, so a rank that
  dies makes the others fail with a clear error instead of hanging (torchrun also tears the
  group down when a worker exits non-zero);
* only the main rank logs and writes (:attr:`DistContext.is_main`);
* :func:`gather_by_key` gathers per-frame results from all ranks and keeps each frame once,
  since ``DistributedSampler`` pads the last round with repeated frames;
* :func:`sync_batchnorm` converts BatchNorm layers to synchronised ones: torch's
  ``SyncBatchNorm`` on CUDA, and :class:`CpuSyncBatchNorm` on CPU, where torch's own raises
  (it supports GPU tensors only);
* :func:`wrap_ddp` puts a detector's *loss* behind ``DistributedDataParallel`` (DDP hooks
  ``forward``, while the loop trains through ``Detector.loss``), so gradients are averaged over
  ranks during ``backward`` and clipping sees the global gradient;
* :class:`AgreedStop` makes a stop request (SIGINT/SIGTERM on any rank) stop every rank at the
  same step; :func:`gather_objects` collects one object per rank (e.g. RNG states);
* :func:`run_rank` ends a rank's process without the interpreter's teardown, where torch's gloo
  aborts now and then after the job's work is done.

Fault injection for tests: ``BENCH_DIST_FAIL=<rank>:<step>`` makes that rank raise in its
``step``-th (1-based) training forward of this process (see :class:`LossForward`).
"""
from __future__ import annotations

import logging
import os
import sys
import traceback
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, Callable, Hashable, NoReturn, Sequence

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel as DDP


@dataclass(frozen=True)
class DistContext:
    """Where this process stands in the job."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: str = "cpu"

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


log = logging.getLogger(__name__)


def env_rank() -> int:
    """This process's global rank from the launcher's environment (torchrun's ``RANK``, or
    ``SLURM_PROCID`` in a multi-task SLURM job) without joining anything; 0 when alone."""
    if "RANK" in os.environ:
        return int(os.environ["RANK"])
    if int(os.environ.get("SLURM_NTASKS", "1")) > 1:
        return int(os.environ.get("SLURM_PROCID", "0"))
    return 0


def init(device: str = "cpu", timeout_s: float = 300.0) -> DistContext:
    """Join the torchrun process group if the environment names one; else a single process.

    ``timeout_s`` bounds every collective (gloo and NCCL): a rank whose peer died or hangs
    fails after at most that long with torch's timeout error instead of waiting forever.

    Raises:
        RuntimeError: CUDA is asked for but this machine has fewer GPUs than local ranks.
    """
    _export_slurm_env()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext(device=device)
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", world))
    if device.startswith("cuda"):
        have = torch.cuda.device_count()
        if have < local_world:
            raise RuntimeError(f"torchrun started {local_world} processes on this node with device={device}, "
                               f"but only {have} CUDA device(s) are visible; use --nproc_per_node={have} "
                               f"or device=cpu")
        torch.cuda.set_device(local_rank)
        device = f"cuda:{local_rank}"
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo",
                                timeout=timedelta(seconds=timeout_s))
    ctx = DistContext(rank, world, local_rank, device)
    log.info("joined the process group: rank %d of %d (%s, collective timeout %.0f s)", rank, world,
             dist.get_backend(), timeout_s)
    return ctx


def _export_slurm_env() -> None:
    """Under a multi-task SLURM job (e.g. Hydra's submitit launcher) without torchrun, derive
    torchrun's variables from SLURM's through submitit, which the launcher installs."""
    if "RANK" in os.environ or int(os.environ.get("SLURM_NTASKS", "1")) <= 1:
        return
    from submitit.helpers import TorchDistributedEnvironment

    TorchDistributedEnvironment().export(set_cuda_visible_devices=False)


def shutdown() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def run_rank(main: Callable[[], object]) -> None:
    """Run a command's ``main``; in a rank of a multi-process job (``WORLD_SIZE`` > 1), then end
    the process at once with ``main``'s exit status (0, a ``SystemExit``'s code, or after
    printing an uncaught error's traceback 1, 130 for ``KeyboardInterrupt``), skipping the
    interpreter's teardown.

    Why: with torch 2.13 on CPU, a process that has used a gloo process group sometimes aborts
    while the interpreter shuts down, after its work is done and written ("terminate called
    without an active exception", SIGABRT, no Python frame on the stack), and torchrun then fails
    the whole job. It happened in 1 of 60 two-rank smoke runs of ``bench.train`` here (0 of 60
    with this function) and in 5 of 30 runs of a 20-line DDP script that destroys its process
    group with the DDP module still alive, against 0 of 30 ending with ``os._exit`` after
    destroying the group (``results/flaky_tests/gloo_exit/``). Outside a multi-process job
    ``main`` runs as usual.
    """
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        main()
        return
    try:
        main()
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if e.code is not None and not isinstance(e.code, int):
            print(e.code, file=sys.stderr)
    except BaseException as e:  # noqa: BLE001 - printed, then the process ends as Python would
        traceback.print_exc()
        code = 130 if isinstance(e, KeyboardInterrupt) else 1
    exit_process(code)


def exit_process(code: int) -> NoReturn:
    """``os._exit`` after flushing what teardown would have: the process group, log handlers
    (file handlers close here) and the standard streams."""
    shutdown()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()


def gather_by_key(items: Sequence[Any], key: Callable[[Any], Hashable], ctx: DistContext) -> list[Any]:
    """All ranks' ``items`` in one list (on every rank), each key once, sorted by key."""
    if not ctx.distributed:
        return sorted(items, key=key)
    parts: list[list[Any]] = [[] for _ in range(ctx.world_size)]
    dist.all_gather_object(parts, list(items))
    merged: dict[Hashable, Any] = {}
    for part in parts:
        for item in part:
            merged.setdefault(key(item), item)
    return [merged[k] for k in sorted(merged)]


def broadcast_flag(flag: bool, ctx: DistContext) -> bool:
    """True on every rank if it is True on any rank (e.g. 'stop: signal or NaN loss')."""
    if not ctx.distributed:
        return flag
    t = torch.tensor([int(flag)], device=ctx.device if ctx.device.startswith("cuda") else "cpu")
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item())


class _GatherOverRanks(torch.autograd.Function):
    """``(world, *x.shape)``: every rank's ``x`` stacked in rank order, differentiable. Every
    rank's output depends on every rank's input, so the gradient of this rank's ``x`` is the sum
    over ranks of the output gradients' row of this rank: one all-reduce, then that row.

    Written here instead of ``torch.distributed.nn.functional`` (deprecated in torch 2.x): with
    its ``all_reduce``, one of two gloo workers aborted at exit ("terminate called without an
    active exception") in 4 of 30 runs of ``pytest tests/test_distributed_syncbn.py`` here
    (torch 2.13, CPU); with the hand-written all-reduce function this one replaced (2026-12-24),
    in none of 30, and with this one in none of 30 (``results/flaky_tests/``).
    """

    @staticmethod
    def forward(ctx: Any, x: Tensor) -> Tensor:
        x = x.contiguous()
        out = [torch.empty_like(x) for _ in range(dist.get_world_size())]
        dist.all_gather(out, x)
        ctx.rank = dist.get_rank()
        return torch.stack(out)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> Tensor:
        grad = grad.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(grad)
        return grad[ctx.rank]


class CpuSyncBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm whose training statistics are taken over the whole global batch, on any device.

    Each rank's per-channel mean and centred sum of squares (and its count) are gathered through
    the differentiable :class:`_GatherOverRanks` and combined exactly (Chan et al.'s pairwise
    update), so gradients flow through the global statistics as they would through one process
    holding the whole batch. One collective forward and one backward a layer, as torch's CUDA
    ``SyncBatchNorm`` (``torch/nn/modules/_functions.py``: an all-gather of mean, invstd and
    count forward, an all-reduce backward); until 2026-12-24 it took two of each (a global mean,
    then the centred squares about it), and on CPU the collectives' latency, not their size, is
    what they cost (``results/benchmarks/train_speed/ddp_ranks.py``).
    """

    def _check_input_dim(self, input: Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D)")

    def forward(self, x: Tensor) -> Tensor:
        if not (self.training and dist.is_available() and dist.is_initialized()):
            return super().forward(x)
        dims = [0] + list(range(2, x.dim()))
        c = x.shape[1]
        shape = [1, c] + [1] * (x.dim() - 2)
        # Centred sums per rank, combined by Chan's update, rather than global sums of x and x^2:
        # E[x^2] - E[x]^2 cancels catastrophically in float32 when a channel's mean is large
        # against its spread (e.g. raw point coordinates in a PFN).
        n_local = x.numel() / c
        local_mean = x.sum(dims) / max(n_local, 1.0)
        local_m2 = (x - local_mean.view(shape)).square().sum(dims)
        count = torch.tensor([n_local], dtype=x.dtype, device=x.device)
        stats = _GatherOverRanks.apply(torch.cat([local_mean, local_m2, count]))   # (world, 2c + 1)
        ns = stats[:, 2 * c:]
        n = ns.sum()
        mean = (ns * stats[:, :c]).sum(0) / n
        var = (stats[:, c:2 * c] + ns * (stats[:, :c] - mean).square()).sum(0) / n
        centred = x - mean.view(shape)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(m * mean)
                self.running_var.mul_(1 - m).add_(m * var * n / (n - 1).clamp(min=1))
        y = centred * torch.rsqrt(var.view(shape) + self.eps)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y


def sync_batchnorm(model: nn.Module, device: str) -> nn.Module:
    """Replace every BatchNorm of ``model`` by its synchronised form for ``device`` (torch's
    ``SyncBatchNorm`` on CUDA, :class:`CpuSyncBatchNorm` elsewhere), weights and statistics kept.
    :func:`revert_sync_batchnorm` undoes it."""
    make = nn.SyncBatchNorm if device.startswith("cuda") else CpuSyncBatchNorm
    return _convert(model, lambda m: isinstance(m, nn.modules.batchnorm._BatchNorm)
                    and not isinstance(m, (nn.SyncBatchNorm, CpuSyncBatchNorm)), lambda m: make)


def revert_sync_batchnorm(model: nn.Module) -> nn.Module:
    """Synchronised BatchNorm layers back to the plain ones :func:`sync_batchnorm` replaced.

    Evaluation, BN folding (``models.inference``) and FLOP counting expect plain BatchNorm
    layers and run on the main rank alone, where a synchronised layer left in training mode
    would wait for peers that are not there.
    """
    return _convert(model, lambda m: hasattr(m, "plain_type"), lambda m: m.plain_type)


def _convert(module: nn.Module, match: Callable[[nn.Module], bool],
             target: Callable[[nn.Module], type]) -> nn.Module:
    if match(module):
        cls = target(module)
        new = cls(module.num_features, module.eps, module.momentum, module.affine, module.track_running_stats)
        new.train(module.training)
        if module.affine:
            with torch.no_grad():
                new.weight.copy_(module.weight)
                new.bias.copy_(module.bias)
            new.weight.requires_grad_(module.weight.requires_grad)
            new.bias.requires_grad_(module.bias.requires_grad)
        if module.track_running_stats:
            new.running_mean.copy_(module.running_mean)
            new.running_var.copy_(module.running_var)
            new.num_batches_tracked.copy_(module.num_batches_tracked)
        new.to(module.weight.device if module.affine else module.running_mean.device)
        if not hasattr(module, "plain_type"):
            new.plain_type = type(module)  # what revert_sync_batchnorm restores
        return new
    for name, child in module.named_children():
        setattr(module, name, _convert(child, match, target))
    return module


# ----------------------------------------------------------------------------- training

class LossForward(nn.Module):
    """``forward(*inputs) = detector.loss(*inputs)`` (points, boxes, labels for a detector; points,
    point labels for a segmentation network): what DDP wraps.

    DDP synchronises gradients of what its ``forward`` computed; the loop trains through
    ``Detector.loss``, so this module makes the loss the forward. ``BENCH_DIST_FAIL=r:s`` makes
    rank ``r`` raise in its ``s``-th call (tests of a dying rank).
    """

    def __init__(self, detector: nn.Module, rank: int = 0) -> None:
        super().__init__()
        self.detector = detector
        self.rank = rank
        self.calls = 0
        fail = os.environ.get("BENCH_DIST_FAIL", "")
        self._fail = tuple(int(v) for v in fail.split(":")) if fail else None

    def forward(self, *inputs: Sequence[Tensor]) -> dict[str, Tensor]:
        self.calls += 1
        if self._fail is not None and self._fail == (self.rank, self.calls):
            raise RuntimeError(f"injected failure on rank {self.rank} at training step {self.calls} of this "
                               f"process (BENCH_DIST_FAIL={os.environ['BENCH_DIST_FAIL']})")
        return self.detector.loss(*inputs)


def wrap_ddp(model: nn.Module, ctx: DistContext) -> Callable[..., dict[str, Tensor]]:
    """The callable the loop computes its training loss with: ``model.loss`` alone, or the loss
    behind ``DistributedDataParallel`` when the job has several ranks.

    DDP broadcasts rank 0's weights and buffers at construction (all ranks start equal) and
    all-reduces (averages) gradients during ``backward``. ``find_unused_parameters`` is on:
    a head may leave parameters out of a batch's loss, which DDP would otherwise wait for.
    """
    if not ctx.distributed:
        return LossForward(model, ctx.rank) if os.environ.get("BENCH_DIST_FAIL") else model.loss

    ids = [ctx.local_rank] if ctx.device.startswith("cuda") else None
    return DDP(LossForward(model, ctx.rank), device_ids=ids, find_unused_parameters=True)


class AgreedStop:
    """A :class:`bench.loop.signals.StopRequest` whose ``requested`` is True on every rank as
    soon as it is True on one (an all-reduce per poll).

    Every rank must poll it equally often; the loop polls once per step and once per epoch on
    every rank, and once per val batch (the val shards are padded to equal length).
    """

    def __init__(self, stop: Any, ctx: DistContext) -> None:
        self._stop = stop
        self._ctx = ctx

    @property
    def requested(self) -> bool:
        return broadcast_flag(self._stop.requested, self._ctx)

    @property
    def signum(self) -> int | None:
        return self._stop.signum


def gather_objects(obj: Any, ctx: DistContext) -> list[Any]:
    """``[obj of rank 0, obj of rank 1, ...]`` on every rank (``[obj]`` in one process)."""
    if not ctx.distributed:
        return [obj]
    parts: list[Any] = [None] * ctx.world_size
    dist.all_gather_object(parts, obj)
    return parts


def mean_over_ranks(values: dict[str, float], ctx: DistContext) -> dict[str, float]:
    """Each entry averaged over the ranks (e.g. loss sums of equal-sized per-rank batches: the
    mean of the ranks' frame-mean losses is the loss of the global batch)."""
    if not ctx.distributed or not values:
        return dict(values)
    keys = sorted(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64)
    dist.all_reduce(t)
    return {k: float(v) / ctx.world_size for k, v in zip(keys, t.tolist())}
