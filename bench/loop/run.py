"""One run of the loop: build, train (or resume), evaluate, and keep ``metrics.json`` current.

:func:`train_and_evaluate` is what ``python -m bench.train`` and :func:`bench.api.train` run.
Everything a run writes lies in its run folder::

    metrics.json       the run's record (schema: bench.loop.metrics)
    checkpoints/       epoch_NNN.pt (+ interrupt.pt), latest.json; best.pt, best.json with eval.every
    predictions/       val-split detections in KITTI label_2 format with score
    recall.csv, recall.png, pr_<metric>.png, bev/<frame>.png
    curve.csv, curve.png   with eval.every=N: the val split scored during training (docs/learning_curves.md)

A segmentation network (a model config with a ``segmenter`` node, configs/model/seg_pillar.yaml)
trains on per-point labels of a ground-truth painted dataset and is scored by per-class IoU and
mIoU (metrics.json ``segmentation``; :func:`bench.loop.evaluate.evaluate_segmenter`) instead of AP.

``eval.every=N`` scores the val split after every N-th epoch as well (learning curve, best
checkpoint); ``train.until_plateau=true`` stops when it has stopped improving beyond its bootstrap
noise, or at ``train.max_epochs`` (:mod:`bench.loop.curve`).

Under torchrun (DDP: gloo on CPU, NCCL on CUDA) ``train.batch_size`` is the global batch, split
evenly over the ranks; rank 0 alone logs, checkpoints and writes results; val frames are split
over the ranks and gathered so each is scored once (see :mod:`bench.distributed`).

Bad input: a missing dataset names the path and the command that generates it; a NaN/inf loss
stops the run naming the iteration (the last good checkpoint stays); SIGINT/SIGTERM checkpoint
and exit with status "interrupted", and ``resume=true`` continues it to the same result as an
uninterrupted run on CPU.
"""
from __future__ import annotations

import contextlib
import logging
import math
import shutil
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import torch
from omegaconf import DictConfig, OmegaConf

from bench import distributed as D
from bench.loop import checkpoint as ckpt
from bench.loop import curve as C
from bench.loop import engine, metrics, seeding, train_speed
from bench.loop.config import config_group_key, group_label
from bench.loop.curve import LearningCurve, cpu_seconds, make_point
from bench.loop.curve import Settings as CurveSettings
from bench.loop.evaluate import evaluate_detector, evaluate_segmenter, score_val
from bench.loop.memory import PeakMemory
from bench.loop.run_lock import hold
from bench.loop.signals import Interrupted, StopRequest
from bench.loop.tensorboard import open_logger
from models.build import build_detector, is_segmentation

log = logging.getLogger("bench.train")

# Files and folders a fresh (non-resumed) run clears from a previous run of the same name.
_RUN_ARTIFACTS = ("metrics.json", "checkpoints", "predictions", "bev", "recall.csv", "recall.png",
                  "pr_3d.png", "pr_bev.png", "curve.csv", "curve.png", "tensorboard")


def _clear_previous(run_dir: Path) -> None:
    for name in _RUN_ARTIFACTS:
        p = run_dir / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def _amp_dtype(name: str) -> torch.dtype:
    try:
        return {"float16": torch.float16, "bfloat16": torch.bfloat16}[name]
    except KeyError:
        raise ValueError(f"train.amp_dtype={name!r}: valid choices are float16, bfloat16") from None


def per_rank_batch(batch_size: int, ctx: D.DistContext) -> int:
    """``train.batch_size`` is the global batch: each of ``world_size`` ranks takes an equal share."""
    if batch_size % ctx.world_size:
        raise ValueError(f"train.batch_size={batch_size} is the global batch and must divide among the "
                         f"{ctx.world_size} ranks (torchrun --nproc_per_node x nodes); use a multiple of "
                         f"{ctx.world_size}")
    return batch_size // ctx.world_size


def _speed_options(options: train_speed.SpeedOptions, state: dict[str, Any] | None, model: torch.nn.Module,
                   train_ds: Any, batch_size: int, seed: int, device: str,
                   ctx: D.DistContext) -> tuple[train_speed.SpeedOptions, dict[str, Any] | None]:
    """``train.speed`` with ``bf16_stages=auto`` decided: by the checkpoint a resumed run was
    started with (so it keeps its precision), else measured now (every rank; bf16 only if every
    rank finds it faster). Returns the options and the record of the decision (None: not auto)."""
    if not options.auto_bf16:
        return options, None
    base = replace(options, bf16_stages=(), auto_bf16=False)
    recorded = ((state or {}).get("meta") or {}).get("speed")
    if recorded is not None:
        stages = tuple(recorded.get("bf16_stages") or ())
        return (replace(base, bf16_stages=stages),
                {"measured": False, "chose_bf16": bool(stages), "reason": "kept from the checkpoint resumed"})
    # The batches come from the per-sample generators of epoch 0; the loop reseeds every epoch,
    # so measuring leaves the run as it would have been.
    resolved, record = train_speed.resolve_auto(
        model, lambda: train_speed.time_data(train_ds, batch_size, 2, seed)["batches"], options, device)
    if ctx.distributed:
        everywhere = not D.broadcast_flag(not record["chose_bf16"], ctx)
        resolved = resolved if everywhere == record["chose_bf16"] else base
        record = {**record, "chose_bf16": everywhere, "all_ranks_agreed": everywhere == record["chose_bf16"]}
    log.info("train.speed.bf16_stages=auto: %s", f"backbone in bf16 ({record['speedup_median']:.2f}x faster)"
             if record["chose_bf16"] else "float32" + (f" (bf16 {record['speedup_median']:.2f}x)"
                                                       if record.get("measured") else f": {record['reason']}"))
    return resolved, record


@dataclass
class _Optimization:
    """The optimizer, its one-cycle schedule and the mixed-precision settings of a run."""

    optimizer: torch.optim.Optimizer
    scheduler: Any
    use_amp: bool
    amp_dtype: torch.dtype
    scaler: torch.amp.GradScaler | None

    @classmethod
    def build(cls, t: DictConfig, model: torch.nn.Module, total_steps: int, device: str) -> _Optimization:
        optimizer, scheduler = engine.build_optimizer(
            model, lr=t.lr, weight_decay=t.weight_decay, total_steps=total_steps, betas=t.betas,
            pct_start=t.pct_start, div_factor=t.div_factor, final_div_factor=t.final_div_factor, moms=t.moms,
            decay_all=bool(t.get("weight_decay_all", True)))
        use_amp = bool(t.amp) and device.startswith("cuda")
        amp_dtype = _amp_dtype(t.amp_dtype)
        scaler = torch.amp.GradScaler("cuda") if use_amp and amp_dtype == torch.float16 else None
        return cls(optimizer, scheduler, use_amp, amp_dtype, scaler)


@dataclass
class _Resumed:
    """Where a run continues: from a checkpoint, or from the start (the defaults)."""

    pos: ckpt.Position = field(default_factory=ckpt.Position)
    history: list[float] = field(default_factory=list)   # each finished epoch's mean loss
    rng: Any = None            # this rank's RNG state, for a resume in the middle of an epoch
    sums: dict[str, float] | None = None   # the unfinished epoch's loss-term sums so far
    record: dict[str, Any] | None = None   # metrics.json train.resumed_from


def _restore(state: dict[str, Any] | None, latest: Path, cfg: DictConfig, config_key: str,
             model: torch.nn.Module, opt: _Optimization, lc: LearningCurve, ctx: D.DistContext) -> _Resumed:
    """Load a checkpoint's weights, optimizer, schedule and curve into the run (``state`` None:
    a fresh start). Raises RuntimeError when the checkpoint belongs to another configuration."""
    if state is None:
        return _Resumed()
    if state["meta"]["config_key"] != config_key or state["meta"]["seed"] != cfg.seed:
        raise RuntimeError(f"{latest} was written by another configuration (key {state['meta']['config_key']}, "
                           f"seed {state['meta']['seed']}; this run: {config_key}, seed {cfg.seed}); resume "
                           f"continues the same run only - use another run_name or resume=false")
    model.load_state_dict(state["model"])
    opt.optimizer.load_state_dict(state["optimizer"])
    opt.scheduler.load_state_dict(state["scheduler"])
    if opt.scaler is not None and state.get("scaler"):
        opt.scaler.load_state_dict(state["scaler"])
    pos = ckpt.Position(state["epoch"], state["batch"], state["step"])
    lc.load_state(state.get("curve"))
    rngs = state.get("rng_ranks") or [state["rng"]]
    mid_epoch = bool(pos.batch)
    log.info("resuming from %s: %d epoch(s) and %d batch(es) done, step %d", latest, pos.epoch, pos.batch, pos.step)
    return _Resumed(pos, list(state.get("loss_history", [])),
                    (rngs[ctx.rank] if len(rngs) == ctx.world_size else rngs[0]) if mid_epoch else None,
                    state.get("epoch_sums") if mid_epoch else None,
                    {"epoch": pos.epoch, "batch": pos.batch, "step": pos.step, "file": latest.name})


@dataclass
class _Checkpointer:
    """Writes the run's checkpoints: weights, optimizer, schedule, curve and every rank's RNG."""

    ckpt_dir: Path
    keep: int
    model: torch.nn.Module
    opt: _Optimization
    lc: LearningCurve
    history: list[float]      # the run's, appended to as epochs finish
    meta: dict[str, Any]
    ctx: D.DistContext

    def state_dict(self, epoch_sums: dict[str, float] | None = None) -> dict[str, Any]:
        # Each rank's RNG state: a mid-epoch resume with the same world size restores every
        # rank's own, so anything that samples during training continues as if uninterrupted.
        # A collective: all ranks call it.
        ctx, opt = self.ctx, self.opt
        rngs = D.gather_objects(seeding.rng_state(), ctx)
        return {"model": self.model.state_dict(), "optimizer": opt.optimizer.state_dict(),
                "scheduler": opt.scheduler.state_dict(), "scaler": opt.scaler.state_dict() if opt.scaler else None,
                "rng": rngs[0], "rng_ranks": rngs if ctx.distributed else None, "loss_history": list(self.history),
                "epoch_sums": epoch_sums, "world_size": ctx.world_size, "curve": self.lc.state(), "meta": self.meta}

    def save(self, position: ckpt.Position, epoch_sums: dict[str, float] | None = None) -> Path:
        """Rank 0 writes; the others only learn the path (they hold the same weights). A
        collective, like :meth:`state_dict`."""
        state = self.state_dict(epoch_sums)
        if self.ctx.is_main:
            return ckpt.save(self.ckpt_dir, state, position, keep=self.keep)
        return self.ckpt_dir / (f"epoch_{position.epoch:03d}.pt" if position.batch == 0 else "interrupt.pt")


def _epoch_losses(lc: LearningCurve, history: Sequence[float], epochs_done: int) -> dict[str, float]:
    """The mean loss terms of epoch ``epochs_done`` (checkpoints of older runs kept the total only)."""
    i = epochs_done - 1
    return lc.parts_history[i] if len(lc.parts_history) == len(history) else {"loss": history[i]}


def _add_point(lc: LearningCurve, epochs_done: int, step: int, losses: dict[str, float], scored: dict[str, Any],
               eval_s: float, ckpt_dir: Path, best_state: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """Add an evaluation to the curve; a new best writes ``checkpoints/best.pt`` (``best_state()``)."""
    point = make_point(epochs_done, step, lc.clock, losses, scored, lc.settings.key, eval_s)
    if lc.add(point):
        ckpt.save_best(ckpt_dir, best_state(), {"epoch": epochs_done, "step": step, "metric": lc.settings.key.name,
                                                "value": point["metric"], "interval": point["metric_interval"]})
    return point


def _global_batch_losses(res: engine.EpochResult, ctx: D.DistContext) -> None:
    """Under DDP: the global batch's loss terms in ``res`` (each rank saw its share only)."""
    if ctx.distributed:
        res.sums = D.mean_over_ranks(res.sums, ctx)
        res.parts = {k: v / max(1, res.batches_done) for k, v in res.sums.items()}
        res.mean_loss = res.parts.get("loss", float("nan"))


@dataclass
class _Epochs:
    """A run's fixed training parts (speed options applied, optimizer built); :meth:`train` runs
    one epoch of them and books its time on the curve's clock."""

    cfg: DictConfig
    model: torch.nn.Module
    train_ds: Any
    device: str
    ctx: D.DistContext
    stop: StopRequest
    on_step: Callable[..., None] | None
    speed: train_speed.SpeedOptions
    bf16_auto: dict[str, Any] | None
    loss_fn: Callable[..., Any]
    local_batch: int
    per_epoch: int
    cap: int
    opt: _Optimization

    @classmethod
    def build(cls, cfg: DictConfig, model: torch.nn.Module, train_ds: Any, device: str, ctx: D.DistContext,
              stop: StopRequest, on_step: Callable[..., None] | None, state: dict[str, Any] | None,
              cap: int) -> _Epochs:
        """Raises ValueError when the train split holds no full batch."""
        t = cfg.train
        local_batch = per_rank_batch(int(t.batch_size), ctx)
        speed, bf16_auto = _speed_options(train_speed.SpeedOptions.from_config(t.get("speed")), state, model,
                                          train_ds, local_batch, int(cfg.seed), device, ctx)
        speed = train_speed.apply(model, speed, device)
        per_epoch = engine.batches_per_epoch(len(train_ds), t.batch_size, t.drop_last, t.max_batches_per_epoch)
        if per_epoch < 1:
            raise ValueError(f"the train split ({cfg.dataset.train_split}) has {len(train_ds)} frames: no full batch "
                             f"of train.batch_size={t.batch_size} (drop_last={t.drop_last}); lower the batch size")
        return cls(cfg, model, train_ds, device, ctx, stop, on_step, speed, bf16_auto, D.wrap_ddp(model, ctx),
                   local_batch, per_epoch, cap, _Optimization.build(t, model, cap * per_epoch, device))

    def train(self, epoch: int, step: int, start_batch: int, resumed: _Resumed,
              clock: C.Clock) -> engine.EpochResult:
        """Epoch ``epoch`` (0-based) from batch ``start_batch``: its own seed and sample order, the
        resumed RNG and loss sums when it continues an interrupted epoch."""
        t, ctx, opt = self.cfg.train, self.ctx, self.opt
        seeding.seed_everything(seeding.epoch_seed(self.cfg.seed, epoch))
        collate = engine.PreparingCollate(self.model.preparer()) if self.speed.prepare_in_loader else None
        loader = engine.make_loader(self.train_ds, self.local_batch, shuffle=True, num_workers=t.num_workers,
                                    seed=self.cfg.seed, epoch=epoch, start_batch=start_batch, drop_last=t.drop_last,
                                    rank=ctx.rank, world_size=ctx.world_size, collate_fn=collate)
        wall0, cpu0 = time.perf_counter(), cpu_seconds()
        res = engine.train_one_epoch(
            self.model, loader, opt.optimizer, opt.scheduler, device=self.device, epoch=epoch,
            num_batches=self.per_epoch, step=step, start_batch=start_batch,
            resume_rng=resumed.rng if start_batch else None, grad_clip=t.grad_clip, amp=opt.use_amp,
            amp_dtype=opt.amp_dtype, scaler=opt.scaler, stop=self.stop, progress=t.progress and ctx.is_main,
            sums=resumed.sums if start_batch else None, loss_fn=self.loss_fn, on_step=self.on_step,
            desc=f"epoch {epoch + 1}/{self.cap}")
        clock.train_wall_s += time.perf_counter() - wall0
        clock.train_cpu_s += D.mean_over_ranks({"cpu": cpu_seconds() - cpu0}, ctx)["cpu"] * ctx.world_size
        _global_batch_losses(res, ctx)
        return res


@dataclass
class _CurveScorer:
    """Scores the val split during training: a point on the curve, the best checkpoint, ``publish``."""

    score: Callable[[], dict[str, Any] | None]
    lc: LearningCurve
    history: list[float]
    ckpt_dir: Path
    best_state: Callable[[], dict[str, Any]]
    publish: Callable[[LearningCurve], None] | None
    ctx: D.DistContext

    def __call__(self, epochs_done: int, step: int) -> bool:
        """Score and add the point; True, on every rank, when ``until_plateau`` and the curve has
        reached a plateau. Every rank calls it."""
        lc, t0 = self.lc, time.perf_counter()
        scored = self.score()
        lc.clock.eval_wall_s += time.perf_counter() - t0
        reached = False
        if self.ctx.is_main:
            point = _add_point(lc, epochs_done, step, _epoch_losses(lc, self.history, epochs_done), scored,
                               time.perf_counter() - t0, self.ckpt_dir, self.best_state)
            verdict = lc.verdict()
            log.info("epoch %d: %s = %.2f; %s", epochs_done, lc.settings.key.name, point["metric"], verdict.detail)
            if self.publish is not None:
                self.publish(lc)
            reached = lc.settings.until_plateau and verdict.reached is True
        return D.broadcast_flag(reached, self.ctx)

    def on_resume(self, pos: ckpt.Position) -> bool:
        """At a resume from an epoch's end: the evaluation that checkpoint missed, or, for a run
        that had stopped at a plateau, True again."""
        if pos.batch != 0 or pos.epoch == 0:
            return False
        # An epoch's checkpoint is written before its evaluation: one that did not finish is done
        # now (same weights, same result).
        lc, at_plateau = self.lc, False
        if lc.settings.due(pos.epoch) and not lc.evaluated(pos.epoch):
            at_plateau = self(pos.epoch, pos.step)
        elif lc.settings.until_plateau and self.ctx.is_main:
            at_plateau = lc.verdict().reached is True
        return D.broadcast_flag(at_plateau, self.ctx)


def fit(cfg: DictConfig, model: torch.nn.Module, train_ds: Any, device: str, ckpt_dir: Path,
        config_key: str, stop: StopRequest, ctx: D.DistContext | None = None,
        score: Callable[[], dict[str, Any] | None] | None = None, curve: LearningCurve | None = None,
        publish: Callable[[LearningCurve], None] | None = None,
        on_step: Callable[..., None] | None = None) -> dict[str, Any]:
    """The training phase: epochs of :func:`engine.train_one_epoch` with a checkpoint after each.

    Learning curve (:mod:`bench.loop.curve`): with ``eval.every=N`` and a ``score`` function
    (:func:`bench.loop.evaluate.score_val`; every rank calls it) the val split is scored after
    every N-th epoch but the last; each point goes into ``curve`` (restored from and saved in the
    checkpoints), the best one's weights into ``checkpoints/best.pt``, and ``publish(curve)`` runs
    on the main rank. With ``train.until_plateau`` training stops at the first plateau, else at
    ``train.max_epochs``.

    Resumes from ``ckpt_dir`` when ``cfg.resume`` and a checkpoint exist. Returns the ``train``
    block of metrics.json. Raises :class:`Interrupted` on SIGINT/SIGTERM (after a checkpoint) and
    :class:`engine.NonFiniteLoss` on a NaN/inf loss.

    Under torchrun (``ctx.distributed``) every rank runs this with its share of each global batch
    (``train.batch_size / world_size`` frames from the single-process order) and the loss behind
    DDP; only the main rank writes checkpoints, and every rank resumes from them.
    """
    ctx = ctx or D.DistContext(device=device)
    lc = curve if curve is not None else LearningCurve(CurveSettings.from_config(cfg))
    latest = ckpt.latest(ckpt_dir) if cfg.resume else None
    state = ckpt.load(latest) if latest is not None else None
    if cfg.resume and state is None:
        log.info("resume=true but %s holds no checkpoint: starting fresh", ckpt_dir)
    run = _Epochs.build(cfg, model, train_ds, device, ctx, stop, on_step, state, lc.settings.max_epochs)
    resumed = _restore(state, latest, cfg, config_key, model, run.opt, lc, ctx)
    pos, history = resumed.pos, resumed.history
    meta = {"model": cfg.model.name, "seed": cfg.seed, "config_key": config_key, "speed": run.speed.as_dict()}
    saver = _Checkpointer(ckpt_dir, int(cfg.train.keep_checkpoints), model, run.opt, lc, history, meta, ctx)
    scorer = None if score is None else _CurveScorer(score, lc, history, ckpt_dir,
                                                     lambda: {"model": model.state_dict(), "meta": meta}, publish, ctx)
    t_start, step, epochs_done = time.perf_counter(), pos.step, pos.epoch
    at_plateau = scorer.on_resume(pos) if scorer is not None else False
    thru = train_speed.Throughput()
    for epoch in range(pos.epoch, run.cap):
        if at_plateau:
            break
        res = run.train(epoch, step, pos.batch if epoch == pos.epoch else 0, resumed, lc.clock)
        step = res.step
        thru.add(res.frames * ctx.world_size, res.seconds, res.data_wait_s)
        if res.stopped:
            path = saver.save(ckpt.Position(epoch, res.batches_done, step), res.sums)
            raise Interrupted(stop.signum or 2, str(path))
        history.append(res.mean_loss)
        lc.parts_history.append(dict(res.parts))
        epochs_done = epoch + 1
        path = saver.save(ckpt.Position(epoch + 1, 0, step))
        terms = " ".join(f"{k}={v:.3f}" for k, v in res.parts.items() if k != "loss")
        log.info("epoch %d/%d: loss %.4f (%s) %.1f frames/s; checkpoint %s%s", epoch + 1, run.cap, res.mean_loss,
                 terms, res.frames * ctx.world_size / max(res.seconds, 1e-9), path.name,
                 _to_go(time.perf_counter() - t_start, epoch + 1 - pos.epoch, run.cap - epoch - 1, run.cap))
        if stop.requested:
            raise Interrupted(stop.signum or 2, str(path))
        if scorer is not None and lc.settings.due(epoch + 1):
            at_plateau = scorer(epoch + 1, step)
    skipped = getattr(train_ds, "skipped", None)
    if skipped and any(skipped.values()):
        log.warning("train split: skipped while reading (counted, see metrics.json train.skipped_frames): %s", skipped)
    t = cfg.train
    return {"epochs": epochs_done, "max_epochs": run.cap, "stopped_at_plateau": at_plateau, **lc.clock.as_dict(),
            "iterations": step, "batch_size": t.batch_size, "iters_per_epoch": run.per_epoch,
            "world_size": ctx.world_size, "per_rank_batch_size": run.local_batch,
            "sync_bn": bool(ctx.distributed and cfg.dist.sync_bn),
            "loss_history": history, "final_loss": history[-1] if history else None,
            "time_s": time.perf_counter() - t_start, "resumed_from": resumed.record, "skipped_frames": skipped,
            "speed": {**run.speed.as_dict(), **({"bf16_auto": run.bf16_auto} if run.bf16_auto else {})},
            **thru.as_dict()}


def _to_go(elapsed_s: float, epochs_done: int, epochs_left: int, cap: int) -> str:
    """``"; about N min to epoch CAP"`` at this process's pace so far (its evaluations included),
    so that a user on a slower machine than the README's sees after one epoch what the run will
    take (an upper bound under ``train.until_plateau``)."""
    if epochs_left <= 0 or epochs_done <= 0:
        return ""
    return f"; about {math.ceil(elapsed_s / epochs_done * epochs_left / 60)} min to epoch {cap}"


def train_and_evaluate(cfg: DictConfig, run_dir: Path, overrides: Sequence[str] = (),
                       experiment: str | None = None, command: Sequence[str] | None = None) -> dict[str, Any]:
    """One run (:func:`_train_and_evaluate`), holding the run folder: a second identical run
    refuses at start, naming the process that holds it (:mod:`bench.loop.run_lock`). Under
    torchrun rank 0 holds it for all ranks."""
    with hold(run_dir) if D.env_rank() == 0 else contextlib.nullcontext():
        return _train_and_evaluate(cfg, run_dir, overrides, experiment, command)


def _train_and_evaluate(cfg: DictConfig, run_dir: Path, overrides: Sequence[str] = (),
                        experiment: str | None = None, command: Sequence[str] | None = None) -> dict[str, Any]:
    """One run: build, train (or resume), evaluate, and keep ``run_dir/metrics.json`` current.

    Returns the final metrics record. Re-raises any failure after recording it as ``failed``
    (so a multirun marks the job failed and goes on); :class:`Interrupted` after recording
    ``interrupted``. Under torchrun every rank calls this; only the main rank (rank 0) clears,
    writes or records anything in ``run_dir``.
    """
    device = engine.resolve_device(cfg.device)
    # Joined first: too few GPUs for the ranks asked for fails here, before anything is written.
    ctx = D.init(device, timeout_s=float(cfg.dist.timeout_s))
    device = ctx.device
    main = ctx.is_main
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
        if not cfg.resume:
            _clear_previous(run_dir)
    record = _new_record(cfg, run_dir, overrides, experiment, command, main)
    key = record["config_key"]
    out = run_dir / "metrics.json"
    write = (lambda: metrics.write(out, record)) if main else (lambda: None)
    write()
    t0 = time.perf_counter()
    raw_stop, stack = StopRequest(), contextlib.ExitStack()
    stop = D.AgreedStop(raw_stop, ctx) if ctx.distributed else raw_stop
    try:
        record["device"] = device
        if cfg.threads:
            torch.set_num_threads(int(cfg.threads))
        seeding.seed_everything(int(cfg.seed))
        seeding.make_deterministic(device)
        stack.enter_context(raw_stop)
        lc = _learning_curve(cfg)  # its keys fail here, before any work
        train_ds, val_ds = _build_datasets(cfg, ctx)
        model = build_detector(cfg.model)
        if ctx.distributed and cfg.dist.sync_bn:
            model = D.sync_batchnorm(model, device)
        model = model.to(device)
        ckpt_dir = run_dir / "checkpoints"
        tb = open_logger((cfg.get("log") or {}).get("tensorboard", "auto"), run_dir, main, ctx.world_size)
        if tb is not None:
            stack.callback(tb.close)

        def publish(curve: LearningCurve) -> None:  # each point as it comes: long runs show progress
            record["curve"] = list(curve.points)
            _write_curve_files(cfg, curve, run_dir)
            write()

        score = (lambda: score_val(cfg, model, val_ds, device, ckpt_dir, stop, ctx)) if lc.settings.every else None
        with PeakMemory(device) as train_mem:
            record["train"] = fit(cfg, model, train_ds, device, ckpt_dir, key, stop, ctx, score=score, curve=lc,
                                  publish=publish, on_step=tb.on_step if tb else None)
        record["memory"] = {"train": train_mem.as_dict(), "inference": None}
        write()
        model = D.revert_sync_batchnorm(model)  # evaluation and timing use the plain layers
        _final_evaluation(cfg, model, val_ds, device, run_dir, stop, ctx, lc, record, tb)
        record["status"] = "completed"
    except Interrupted as e:
        record["status"], record["error"] = "interrupted", metrics.error_block(e)
        raise
    except BaseException as e:  # noqa: BLE001 - recorded, then re-raised unchanged
        record["status"], record["error"] = ("interrupted" if isinstance(e, KeyboardInterrupt) else "failed",
                                             metrics.error_block(e))
        if ctx.distributed:  # torchrun interleaves the ranks' output: say whose error this is
            print(f"[rank {ctx.rank}/{ctx.world_size}] {type(e).__name__}: {e}", file=sys.stderr, flush=True)
        raise
    finally:
        record["finished_at"], record["wall_time_s"] = metrics.utc_now(), time.perf_counter() - t0
        write()
        stack.close()
        D.shutdown()
    return record


def _new_record(cfg: DictConfig, run_dir: Path, overrides: Sequence[str], experiment: str | None,
                command: Sequence[str] | None, main: bool) -> dict[str, Any]:
    """The run's metrics.json record as it starts: the command, the resolved config and its key."""
    resolved = OmegaConf.to_container(cfg, resolve=True)
    command = list(command) if command is not None else ["python", "-m", "bench.train", *overrides]
    return metrics.new_record(
        run_name=cfg.run_name, run_dir=str(run_dir), command=command, overrides=list(overrides),
        group=group_label(cfg.model.name, cfg.dataset.name, overrides), config_key=config_group_key(resolved),
        experiment=experiment, model=cfg.model.name, dataset=cfg.dataset.name, seed=int(cfg.seed), device=None,
        git=metrics.git_info() if main else None, config=resolved, val_frames=None, fov_dropped_detections=None)


def _learning_curve(cfg: DictConfig) -> LearningCurve:
    """The run's (empty) learning curve; ValueError for a bad ``eval`` key, or ``eval.every`` on a
    segmentation network (scored once, at the end, by IoU: it has no AP to follow)."""
    lc = LearningCurve(CurveSettings.from_config(cfg))
    if is_segmentation(cfg.model) and lc.settings.every:
        raise ValueError(f"eval.every={lc.settings.every} scores detection AP during training; a segmentation "
                         f"model (model={cfg.model.name}) is scored once, at the end: set eval.every=null")
    return lc


def _final_evaluation(cfg: DictConfig, model: torch.nn.Module, val_ds: Any, device: str, run_dir: Path,
                      stop: StopRequest, ctx: D.DistContext, lc: LearningCurve, record: dict[str, Any],
                      tb: Any) -> None:
    """The trained model on the val split (AP, or IoU / mIoU for a segmentation network), into
    ``record``: inference memory, skipped frames, the last checkpoint, the curve's final point.
    Only the main rank's evaluation returns a result; the others leave ``record`` as it is."""
    t_eval = time.perf_counter()
    segmentation = is_segmentation(cfg.model)
    evaluate = evaluate_segmenter if segmentation else evaluate_detector
    ev = evaluate(cfg, model, val_ds, device, run_dir, stop, ctx)
    if ev is None:
        return
    if tb is not None and not segmentation:
        tb.on_evaluation(record["train"]["iterations"], ev["ap"], ev["recall"])
    record["memory"]["inference"] = ev.pop("inference_memory")
    # Per split: NaN/inf points dropped and empty clouds, in train and in val alike.
    record["skipped_frames"] = {"train": record["train"].get("skipped_frames"), "val": ev.pop("val_skipped_frames")}
    record.update(ev)
    record["artifacts"]["checkpoint"] = str(ckpt.latest(run_dir / "checkpoints").relative_to(run_dir))
    record.update(_finish_curve(cfg, lc, record, model, run_dir, time.perf_counter() - t_eval))


def _write_curve_files(cfg: DictConfig, lc: LearningCurve, run_dir: Path) -> dict[str, str]:
    """curve.csv and curve.png of the points so far; returns their artifact entries."""
    out = {"curve_csv": str(C.write_csv(run_dir / "curve.csv", lc.points).relative_to(run_dir))}
    best = lc.best()
    try:
        png = C.plot(run_dir / "curve.png", lc.points, lc.settings.key, best_epoch=best["epoch"] if best else None,
                     title=f"{cfg.model.name} on {cfg.dataset.name}, seed {cfg.seed}: val AP during training")
        if png is not None:
            out["curve_png"] = str(png.relative_to(run_dir))
    except Exception as e:  # noqa: BLE001 - a plot must never cost a run its metrics
        log.warning("learning-curve plot unavailable (%s: %s); curve.csv has the numbers", type(e).__name__, e)
    return out


def _finish_curve(cfg: DictConfig, lc: LearningCurve, record: dict[str, Any], model: torch.nn.Module,
                  run_dir: Path, eval_s: float) -> dict[str, Any]:
    """The final evaluation as the curve's last point, then the ``curve``, ``best`` and ``stop``
    blocks of metrics.json (bench.loop.metrics) and the curve files."""
    tr, s = record["train"], lc.settings
    epochs = int(tr["epochs"])
    if s.until_plateau:
        reason = "plateau" if tr["stopped_at_plateau"] else "max_epochs"
    else:
        reason = "epochs"
    stop = {"reason": reason, "epochs": epochs, "max_epochs": s.max_epochs, "until_plateau": s.until_plateau,
            "metric": s.key.name, "patience": s.patience, "plateau_reached": None,
            "detail": "no evaluation during training (eval.every=null): the plateau is not known"}
    if s.every is None:
        return {"curve": None, "best": None, "stop": stop}
    if not lc.evaluated(epochs):
        lc.clock.eval_wall_s += eval_s
        meta = {"model": cfg.model.name, "seed": cfg.seed, "config_key": record["config_key"]}
        _add_point(lc, epochs, tr["iterations"], _epoch_losses(lc, tr["loss_history"], epochs), record, eval_s,
                   run_dir / "checkpoints", lambda: {"model": model.state_dict(), "meta": meta})
    verdict = lc.verdict()
    stop.update(plateau_reached=verdict.reached, detail=verdict.detail)
    best = lc.best()
    record["artifacts"].update(_write_curve_files(cfg, lc, run_dir))
    record["artifacts"]["best_checkpoint"] = "checkpoints/best.pt"
    log.info("stopped (%s) after %d epoch(s): %s", reason, epochs, verdict.detail)
    return {"curve": list(lc.points), "stop": stop,
            "best": {"metric": s.key.name, "epoch": best["epoch"], "step": best["step"], "value": best["metric"],
                     "interval": best["metric_interval"], "file": "checkpoints/best.pt"}}


def _build_datasets(cfg: DictConfig, ctx: D.DistContext) -> tuple[Any, Any]:
    """Train and val datasets; under torchrun the main rank builds first (it may generate the
    synthetic data on first use) while the others wait, so no two ranks generate at once."""
    # A segmentation model reads the 4 plain columns of a painted dataset whose one-hot becomes
    # the labels (bench.data.dataset.KittiDataset(point_labels=True) checks it is painted).
    seg = is_segmentation(cfg.model)
    want, have = int(cfg.model.get("num_point_features", 4)), 4 if seg else int(cfg.dataset.get("num_features", 4))
    if want != have:   # painted (SeSame) models read 8 columns, plain clouds have 4
        raise ValueError(f"model {cfg.model.name} reads {want} features a point (model.num_point_features) but "
                         f"dataset {cfg.dataset.name} has {have} (dataset.num_features); painted models need a "
                         f"painted dataset (e.g. dataset=synth_painted_gt) and plain ones a plain dataset")

    def build() -> tuple[Any, Any]:
        return (engine.build_dataset(cfg.dataset, cfg.dataset.train_split, cfg.model.point_cloud_range, train=True,
                                     seed=int(cfg.seed), point_labels=seg),
                engine.build_dataset(cfg.dataset, cfg.dataset.val_split, cfg.model.point_cloud_range, train=False,
                                     point_labels=seg))

    if ctx.is_main:
        built = build()
        D.barrier(ctx)
        return built
    D.barrier(ctx)
    return build()


