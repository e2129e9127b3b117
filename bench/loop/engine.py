"""The loop's parts as functions with explicit arguments: build, train one epoch, predict.

:mod:`bench.train` composes them for one process; a torchrun wrapper can compose the same
functions with a ``DistributedSampler`` and rank-aware logging (nothing here reads a global
config or assumes rank 0).
"""
from __future__ import annotations

import contextlib
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator, Sequence

import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset, Sampler

from bench.data.dataset import collate, dataset_from_config
from bench.data.types import Batch
from bench.loop import seeding
from bench.loop.signals import StopRequest
from bench.progress import progress_bar
from models.types import Detections, FramePredictions

log = logging.getLogger(__name__)


class NonFiniteLoss(RuntimeError):
    """The loss became NaN or infinite; the run stops, the last good checkpoint stays."""


# ----------------------------------------------------------------------------- device

def resolve_device(name: str) -> str:
    """'auto' -> 'cuda' when available else 'cpu'; 'cuda' on a machine without CUDA is an error."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={name} but torch sees no CUDA device (torch {torch.__version__}); "
                         f"valid choices here: cpu, auto")
    if not (name == "cpu" or name.startswith("cuda")):
        raise ValueError(f"device={name!r} is not one of: cpu, cuda, cuda:N, auto")
    return name


# ----------------------------------------------------------------------------- data

def build_dataset(dataset_cfg: DictConfig, split: str, point_cloud_range: Sequence[float], train: bool,
                  seed: int | None = None, point_labels: bool = False) -> Dataset:
    """A :class:`bench.data.dataset.KittiDataset` of ``split`` (augmentation only when ``train``).

    The crop range is the detector's (``model.point_cloud_range``): what it can see is what it
    learns and is scored on. With an integer ``seed`` the augmentation of sample i in epoch e
    depends on (seed, e, i) only (the dataset's ``set_epoch``), whatever the worker count, which
    is what makes a mid-epoch resume exact. ``point_labels``: samples carry per-point classes
    (a segmentation model's training and evaluation; the dataset must be ground-truth painted).
    """
    cfg = OmegaConf.merge(dataset_cfg, {"point_cloud_range": list(point_cloud_range)})
    return dataset_from_config(cfg, split=split, training=train, seed=seed, point_labels=point_labels)


class EpochSampler(Sampler[int]):
    """The indices of one epoch for one rank.

    The epoch's order is a permutation drawn from ``(seed, epoch)`` (or 0..n-1 when not
    shuffling), cut to its first ``limit`` entries when given. With ``world_size`` ranks it is
    split as ``torch.utils.data.DistributedSampler`` splits it - padded with repeats from its
    start to a multiple of ``world_size``, rank r taking positions r, r + world, ... - but from
    the *same* permutation a single process uses, so per-rank batches of ``B / world`` frames
    make up exactly the single-process batch of ``B`` frames, step by step. ``start`` skips
    this rank's first ``start`` indices (a mid-epoch resume skips what was done).
    """

    def __init__(self, n: int, seed: int, epoch: int, shuffle: bool, start: int = 0, rank: int = 0,
                 world_size: int = 1, limit: int | None = None) -> None:
        order = torch.randperm(n, generator=seeding.epoch_generator(seed, epoch)) if shuffle else torch.arange(n)
        order = order[:limit].tolist() if limit is not None else order.tolist()
        if world_size > 1 and order:
            pad = -len(order) % world_size
            order = (order + order * (pad // len(order) + 1))[: len(order) + pad][rank::world_size]
        self.order = order[start:]

    def __iter__(self) -> Iterator[int]:
        return iter(self.order)

    def __len__(self) -> int:
        return len(self.order)


def make_loader(dataset: Dataset, batch_size: int, shuffle: bool, num_workers: int, seed: int, epoch: int,
                start_batch: int = 0, collate_fn: Callable | None = None, drop_last: bool = False,
                rank: int = 0, world_size: int = 1, limit: int | None = None) -> DataLoader:
    """A DataLoader for epoch ``epoch`` whose order and worker seeds depend on ``(seed, epoch)``
    only, skipping the first ``start_batch`` batches (mid-epoch resume).

    With ``world_size > 1`` it yields rank ``rank``'s share (:class:`EpochSampler`);
    ``batch_size`` is then the per-rank batch. ``limit``: only the first ``limit`` frames of the
    epoch's order (e.g. ``eval.max_frames``), before splitting among ranks.
    """
    collate_fn = collate_fn or collate
    if hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)  # before the iterator pickles the dataset into the workers
    sampler = EpochSampler(len(dataset), seed, epoch, shuffle, start=start_batch * batch_size, rank=rank,
                           world_size=world_size, limit=limit)
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers,
                      collate_fn=collate_fn, drop_last=drop_last,
                      generator=seeding.epoch_generator(seed, epoch),
                      worker_init_fn=seeding.worker_init_fn if num_workers > 0 else None,
                      persistent_workers=False)


class PreparingCollate:
    """:func:`collate`, then ``prepare`` (a detector's ``preparer()``: voxelize, plan a sparse
    encoder's rulebook) on the batch's clouds, so a loader worker does it while the step before
    runs (``train.speed.prepare_in_loader``); the batch carries the result as ``voxels``."""

    def __init__(self, prepare: Callable[[list[Tensor]], Any]) -> None:
        self.prepare = prepare

    def __call__(self, samples: Sequence[Any]) -> Batch:
        batch = collate(samples)
        batch.voxels = self.prepare(batch.points)
        return batch


def batches_per_epoch(n_frames: int, batch_size: int, drop_last: bool, cap: int | None) -> int:
    """Optimizer steps per epoch (the one-cycle schedule's length is epochs times this)."""
    n = n_frames // batch_size if drop_last else -(-n_frames // batch_size)
    return min(n, cap) if cap else n


# ----------------------------------------------------------------------------- optimiser

def build_optimizer(model: nn.Module, lr: float, weight_decay: float, total_steps: int,
                    betas: Sequence[float] = (0.95, 0.99), pct_start: float = 0.4, div_factor: float = 10.0,
                    final_div_factor: float = 1e4, moms: Sequence[float] = (0.95, 0.85),
                    decay_all: bool = True,
                    ) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler]:
    """AdamW + one-cycle, the recipe OpenPCDet's ``adam_onecycle`` trains these models with.

    The learning rate rises from ``lr / div_factor`` to ``lr`` over ``pct_start`` of the steps
    (cosine) and falls to ``lr / div_factor / final_div_factor``; beta1 cycles inversely between
    ``moms`` (0.95 -> 0.85 -> 0.95). With ``decay_all`` every parameter is decayed, BatchNorm
    and biases included, as OpenPCDet's ``OptimWrapper(true_wd=True, bn_wd=True)``
    (tools/train_utils/optimization/__init__.py); False leaves the 1-D ones (BN, biases) undecayed.
    The 1-D parameters form the second group in both cases.
    """
    if total_steps < 1:
        raise ValueError(f"one-cycle schedule needs total_steps >= 1, got {total_steps} "
                         f"(is the train split empty?)")
    decay, no_decay = [], []
    for p in model.parameters():
        if p.requires_grad:
            (no_decay if p.ndim <= 1 else decay).append(p)   # two groups either way: a stable state order
    optimizer = torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                                   {"params": no_decay, "weight_decay": weight_decay if decay_all else 0.0}],
                                  lr=lr, betas=tuple(betas))
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=lr, total_steps=total_steps, pct_start=pct_start, anneal_strategy="cos",
        cycle_momentum=True, base_momentum=min(moms), max_momentum=max(moms), div_factor=div_factor,
        final_div_factor=final_div_factor)
    return optimizer, scheduler


# ----------------------------------------------------------------------------- training

@dataclass
class EpochResult:
    """What :func:`train_one_epoch` did."""

    mean_loss: float
    batches_done: int        # batches of this epoch finished (== len(loader) unless stopped)
    step: int                # optimizer steps so far in the run
    stopped: bool            # a stop was requested (signal) before the epoch ended
    parts: dict[str, float] = field(default_factory=dict)  # mean of each loss term over the epoch
    seconds: float = 0.0     # of this call
    frames: int = 0          # of this call
    sums: dict[str, float] = field(default_factory=dict)   # loss-term sums over batches 0..done-1
    data_wait_s: float = 0.0  # of ``seconds``, waiting for the loader (and moving batches to the device)


def _autocast(device: str, amp: bool, dtype: torch.dtype) -> contextlib.AbstractContextManager:
    if amp and device.startswith("cuda"):
        return torch.autocast("cuda", dtype=dtype)
    return contextlib.nullcontext()


def train_one_epoch(model: nn.Module, loader: Iterable, optimizer: torch.optim.Optimizer,
                    scheduler: torch.optim.lr_scheduler.LRScheduler | None, *, device: str, epoch: int,
                    num_batches: int, step: int = 0, start_batch: int = 0, resume_rng: dict | None = None,
                    grad_clip: float | None = 10.0, amp: bool = False, amp_dtype: torch.dtype = torch.float16,
                    scaler: torch.amp.GradScaler | None = None, stop: StopRequest | None = None,
                    sums: dict[str, float] | None = None, progress: bool = True, desc: str = "train",
                    loss_fn: Callable[..., dict[str, Tensor]] | None = None,
                    on_step: Callable[..., None] | None = None) -> EpochResult:
    """Batches ``start_batch .. num_batches - 1`` of epoch ``epoch`` (0-based).

    Args:
        loader: yields :class:`bench.data.types.Batch`, already positioned at ``start_batch``
            (:func:`make_loader`); iteration stops after ``num_batches`` in total.
        step: optimizer steps done before this call (the run's global iteration count).
        resume_rng: main-process RNG states to restore before the first batch (mid-epoch resume).
        sums: loss-term sums over the ``start_batch`` batches already done (mid-epoch resume), so
            the epoch's mean loss is the same as an uninterrupted epoch's.
        stop: polled after each step; when set the epoch ends early with ``stopped=True``.
        loss_fn: ``(*loss_inputs(model, batch)) -> loss dict``; default ``model.loss``. Under DDP the
            wrapped loss (:func:`bench.distributed.wrap_ddp`), which averages gradients over ranks.
        on_step: called after each step as ``on_step(step, losses, lr, grad_norm, frames, seconds)``
            (e.g. :meth:`bench.loop.tensorboard.TensorBoardLogger.on_step`).
    Raises:
        NonFiniteLoss: naming the iteration, before the bad step touches the weights.
    """
    model.train()
    loss_fn = loss_fn or model.loss
    if resume_rng is not None:
        seeding.set_rng_state(resume_rng)
    tally = _Tally(dict(sums or {}), start_batch)
    t0 = t_step = time.perf_counter()
    bar = progress_bar(total=num_batches, initial=start_batch, desc=desc, disable=not progress, unit="it",
                       dynamic_ncols=True, leave=False)
    stopped, batches = False, iter(loader)
    try:
        while tally.done < num_batches:
            tw = time.perf_counter()
            batch, stopped = _next_batch(batches, stop, tally.done)
            if batch is None:
                break
            batch = batch.to(device)
            tally.data_wait_s += time.perf_counter() - tw
            with _autocast(device, amp, amp_dtype):
                losses = loss_fn(*loss_inputs(model, batch))
            terms = _finite_terms(losses, f"iteration {step + 1} (epoch {epoch + 1}, batch {tally.done + 1})")
            optimizer.zero_grad(set_to_none=True)
            lr = optimizer.param_groups[0]["lr"]                 # the rate this step used
            grad_norm = _backward_step(losses["loss"], model, optimizer, scaler, grad_clip,
                                       want_norm=on_step is not None)
            if scheduler is not None:
                scheduler.step()
            step += 1
            tally.add(terms, len(batch))
            if on_step is not None:
                now = time.perf_counter()
                on_step(step, terms, lr, grad_norm, len(batch), now - t_step)
                t_step = now
            bar.set_postfix(loss=f"{terms['loss']:.3f}", avg=f"{tally.sums['loss'] / tally.done:.3f}",
                            lr=f"{optimizer.param_groups[0]['lr']:.2e}", refresh=False)
            bar.update(1)
            if stop is not None and stop.requested and tally.done < num_batches:
                stopped = True
                break
    finally:
        bar.close()
    return tally.result(step, stopped, time.perf_counter() - t0)


@dataclass
class _Tally:
    """One epoch's running loss-term sums, counting on from a mid-epoch resume's ``done`` batches."""

    sums: dict[str, float]
    done: int
    frames: int = 0
    data_wait_s: float = 0.0

    def add(self, terms: dict[str, float], frames: int) -> None:
        self.done += 1
        self.frames += frames
        for k, v in terms.items():
            self.sums[k] = self.sums.get(k, 0.0) + v

    def result(self, step: int, stopped: bool, seconds: float) -> EpochResult:
        n = max(1, self.done)
        return EpochResult(mean_loss=self.sums.get("loss", float("nan")) / n, batches_done=self.done, step=step,
                           stopped=stopped, parts={k: v / n for k, v in self.sums.items()}, seconds=seconds,
                           frames=self.frames, sums=self.sums, data_wait_s=self.data_wait_s)


def _next_batch(batches: Iterator[Batch], stop: StopRequest | None, done: int) -> tuple[Batch | None, bool]:
    """The loader's next batch, or ``(None, stopped)`` at its end or after a stop request."""
    try:
        return next(batches), False
    except StopIteration:
        return None, False
    except Exception:
        if stop is not None and stop.requested:
            # The stop signal also reached the loader (e.g. a worker killed with the process
            # group): the weights are those of the last finished step, so stop cleanly and let
            # the caller checkpoint them.
            log.warning("data loader failed after a stop request; stopping at batch %d", done)
            return None, True
        raise


def _finite_terms(losses: dict[str, Tensor], where: str) -> dict[str, float]:
    """The loss terms as floats; :class:`NonFiniteLoss` naming ``where`` if the total is NaN/inf
    (raised before the step, so the bad loss never touches the weights)."""
    terms = {k: float(v.detach()) for k, v in losses.items()}
    if not math.isfinite(terms["loss"]):
        raise NonFiniteLoss(f"loss is {terms['loss']} at {where}; loss terms {terms}")
    return terms


def loss_inputs(model: nn.Module, batch: Batch) -> tuple[Any, ...]:
    """What ``model.loss`` takes from a batch: (points, boxes, labels) for a detector, and the
    voxels the loader prepared when it did; (points, point_labels) for a segmentation network
    (``task = "segmentation"``)."""
    if getattr(model, "task", "detection") == "segmentation":
        if len(batch.point_labels) != len(batch.points):
            raise ValueError(f"a segmentation model needs per-point labels, but the batch has "
                             f"{len(batch.point_labels)} label tensors for {len(batch.points)} clouds")
        return batch.points, batch.point_labels
    if batch.voxels is not None:
        return batch.points, batch.boxes, batch.labels, batch.voxels
    return batch.points, batch.boxes, batch.labels


def _backward_step(loss: Tensor, model: nn.Module, optimizer: torch.optim.Optimizer,
                   scaler: torch.amp.GradScaler | None, grad_clip: float | None,
                   want_norm: bool = False) -> float | None:
    """Backward, clip, step; returns the gradients' total norm before clipping (None when
    neither clipping nor ``want_norm`` asked for it)."""
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.unscale_(optimizer)
    else:
        loss.backward()
    norm = None
    if grad_clip:
        norm = float(nn.utils.clip_grad_norm_(model.parameters(), grad_clip))
    elif want_norm:
        norm = float(nn.utils.get_total_norm([p.grad for p in model.parameters() if p.grad is not None]))
    if scaler is not None:
        scaler.step(optimizer)
        scaler.update()
    else:
        optimizer.step()
    return norm


# ----------------------------------------------------------------------------- inference

@torch.no_grad()
def predict_frames(model: nn.Module, points: Sequence[Tensor]) -> list[FramePredictions]:
    """``model.predict(points)``; for a two-stage detector, which exposes
    ``predict_with_proposals(points) -> (list[FramePredictions], RoIs)`` (:mod:`models.two_stage`),
    its predictions with each frame's RoIs in ``FramePredictions.proposals`` (the RoI-recall study
    reads them)."""
    if not hasattr(model, "predict_with_proposals"):
        return model.predict(points)
    preds, rois = model.predict_with_proposals(points)
    return [p._replace(proposals=r) for p, r in zip(preds, rois.frames())]


def predict_dataset(model: nn.Module, loader: Iterable, device: str, progress: bool = True,
                    max_frames: int | None = None, stop: StopRequest | None = None) -> list[tuple[str, Any, Tensor]]:
    """Run :func:`predict_frames` over a loader of val batches (returns early when ``stop`` is set).

    Returns: per frame ``(frame_id, FramePredictions on CPU, gt boxes (M, 7) on CPU)``.
    """
    model.eval()
    out: list[tuple[str, Any, Tensor]] = []
    to_cpu = lambda d: Detections(d.boxes.float().cpu(), d.scores.float().cpu(), d.labels.cpu())  # noqa: E731
    for batch in progress_bar(loader, desc="predict", disable=not progress, unit="batch", leave=False, dynamic_ncols=True):
        preds = predict_frames(model, batch.to(device).points)
        for fid, p, gt in zip(batch.frame_ids, preds, batch.boxes):
            proposals = None if p.proposals is None else to_cpu(p.proposals)
            out.append((fid, FramePredictions(to_cpu(p.detections), to_cpu(p.candidates), proposals), gt.cpu()))
        if (max_frames is not None and len(out) >= max_frames) or (stop is not None and stop.requested):
            break
    return out[:max_frames] if max_frames is not None else out
