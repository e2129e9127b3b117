"""``python -m bench.train``: train a detector, evaluate it on the val split, record the run.

With no arguments it trains ``model=pointpillars_cpu`` on the embedded synthetic dataset
(``dataset=synth``, generated on first use) with the CPU schedule (``train=cpu``), evaluates,
writes ``results/runs/<run_name>/`` and prints the run's leaderboard row. Examples::

    python -m bench.train                                   # the default main job
    python -m bench.train train=smoke dataset=synth_tiny    # a seconds-long smoke run
    python -m bench.train model=pillarbin_cpu seed=1 resume=true
    python -m bench.train -m model=pointpillars_cpu,pillarbin_cpu,second_lite_cpu seed=0,1,2
    python -m bench.train -m experiment=pillarbin_ablation hydra/launcher=parallel
    torchrun --standalone --nproc_per_node=2 -m bench.train train=smoke dataset=synth_tiny dist.sync_bn=true

Under torchrun (DDP: gloo on CPU, NCCL on CUDA) ``train.batch_size`` is the global batch, split
evenly over the ranks; rank 0 alone logs, checkpoints and writes results; val frames are split
over the ranks and gathered so each is scored once (see :mod:`bench.distributed`).

Everything a run writes lies in ``<results_dir>/runs/<run_name>/`` (Hydra's own ``.hydra/`` and
log included; with ``-m`` Hydra also writes ``<results_dir>/runs/multirun.yaml``)::

    metrics.json       the run's record (schema: bench.loop.metrics)
    checkpoints/       epoch_NNN.pt (+ interrupt.pt), latest.json
    predictions/       val-split detections in KITTI label_2 format with score
    recall.csv, recall.png, pr_<metric>.png, bev/<frame>.png

Bad input: an unknown group option or key fails at start listing the valid ones; a missing
dataset names the path and the command that generates it; a NaN/inf loss stops the run naming
the iteration (the last good checkpoint stays); SIGINT/SIGTERM checkpoint and exit (code 130 /
143) with status "interrupted", and ``resume=true`` continues it to the same result as an
uninterrupted run on CPU.
"""
from __future__ import annotations

import contextlib
import logging
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from bench import distributed as D
from bench.loop import checkpoint as ckpt
from bench.loop import engine, metrics, seeding
from bench.loop.config import check_overrides, config_group_key, group_label, register_resolvers
from bench.loop.memory import PeakMemory
from bench.loop.signals import Interrupted, StopRequest

log = logging.getLogger("bench.train")

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
register_resolvers()

# Files and folders a fresh (non-resumed) run clears from a previous run of the same name.
_RUN_ARTIFACTS = ("metrics.json", "checkpoints", "predictions", "bev", "recall.csv", "recall.png",
                  "pr_3d.png", "pr_bev.png", "tensorboard")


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


def train(cfg: DictConfig, model: torch.nn.Module, train_ds: Any, device: str, ckpt_dir: Path,
          config_key: str, stop: StopRequest, ctx: D.DistContext | None = None,
          on_step: Any = None) -> dict[str, Any]:
    """The training phase: epochs of :func:`engine.train_one_epoch` with a checkpoint after each.

    Resumes from ``ckpt_dir`` when ``cfg.resume`` and a checkpoint exist. Returns the ``train``
    block of metrics.json. Raises :class:`Interrupted` on SIGINT/SIGTERM (after a checkpoint) and
    :class:`engine.NonFiniteLoss` on a NaN/inf loss.

    Under torchrun (``ctx.distributed``) every rank runs this with its share of each global batch
    (``train.batch_size / world_size`` frames from the single-process order) and the loss behind
    DDP; only the main rank writes checkpoints, and every rank resumes from them.
    """
    ctx = ctx or D.DistContext(device=device)
    t = cfg.train
    local_batch = per_rank_batch(int(t.batch_size), ctx)
    loss_fn = D.wrap_ddp(model, ctx)
    per_epoch = engine.batches_per_epoch(len(train_ds), t.batch_size, t.drop_last, t.max_batches_per_epoch)
    if per_epoch < 1:
        raise ValueError(f"the train split ({cfg.dataset.train_split}) has {len(train_ds)} frames: no full batch of "
                         f"train.batch_size={t.batch_size} (drop_last={t.drop_last}); lower the batch size")
    optimizer, scheduler = engine.build_optimizer(
        model, lr=t.lr, weight_decay=t.weight_decay, total_steps=t.epochs * per_epoch, betas=t.betas,
        pct_start=t.pct_start, div_factor=t.div_factor, final_div_factor=t.final_div_factor, moms=t.moms)
    use_amp = bool(t.amp) and device.startswith("cuda")
    amp_dtype = _amp_dtype(t.amp_dtype)
    scaler = torch.amp.GradScaler("cuda") if use_amp and amp_dtype == torch.float16 else None

    pos, history, resume_rng, resume_sums, resumed_from = ckpt.Position(), [], None, None, None
    latest = ckpt.latest(ckpt_dir) if cfg.resume else None
    if latest is not None:
        state = ckpt.load(latest)
        if state["meta"]["config_key"] != config_key or state["meta"]["seed"] != cfg.seed:
            raise RuntimeError(f"{latest} was written by another configuration (key {state['meta']['config_key']}, "
                               f"seed {state['meta']['seed']}; this run: {config_key}, seed {cfg.seed}); resume "
                               f"continues the same run only - use another run_name or resume=false")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        if scaler is not None and state.get("scaler"):
            scaler.load_state_dict(state["scaler"])
        pos = ckpt.Position(state["epoch"], state["batch"], state["step"])
        history = list(state.get("loss_history", []))
        rngs = state.get("rng_ranks") or [state["rng"]]
        resume_rng = (rngs[ctx.rank] if len(rngs) == ctx.world_size else rngs[0]) if pos.batch else None
        resume_sums = state.get("epoch_sums") if pos.batch else None
        resumed_from = {"epoch": pos.epoch, "batch": pos.batch, "step": pos.step, "file": latest.name}
        log.info("resuming from %s: %d epoch(s) and %d batch(es) done, step %d", latest, pos.epoch, pos.batch, pos.step)
    elif cfg.resume:
        log.info("resume=true but %s holds no checkpoint: starting fresh", ckpt_dir)

    def state_dict(epoch_sums: dict[str, float] | None = None) -> dict[str, Any]:
        # Each rank's RNG state: a mid-epoch resume with the same world size restores every
        # rank's own, so anything that samples during training continues as if uninterrupted.
        # A collective: all ranks call it.
        rngs = D.gather_objects(seeding.rng_state(), ctx)
        return {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(), "scaler": scaler.state_dict() if scaler else None,
                "rng": rngs[0], "rng_ranks": rngs if ctx.distributed else None, "loss_history": list(history),
                "epoch_sums": epoch_sums, "world_size": ctx.world_size,
                "meta": {"model": cfg.model.name, "seed": cfg.seed, "config_key": config_key}}

    def save(state: dict[str, Any], position: ckpt.Position) -> Path:
        """Rank 0 writes; the others only learn the path (they hold the same weights)."""
        if ctx.is_main:
            return ckpt.save(ckpt_dir, state, position, keep=t.keep_checkpoints)
        return ckpt_dir / (f"epoch_{position.epoch:03d}.pt" if position.batch == 0 else "interrupt.pt")

    t_start, step = time.perf_counter(), pos.step
    for epoch in range(pos.epoch, t.epochs):
        start_batch = pos.batch if epoch == pos.epoch else 0
        seeding.seed_everything(seeding.epoch_seed(cfg.seed, epoch))
        loader = engine.make_loader(train_ds, local_batch, shuffle=True, num_workers=t.num_workers,
                                    seed=cfg.seed, epoch=epoch, start_batch=start_batch, drop_last=t.drop_last,
                                    rank=ctx.rank, world_size=ctx.world_size)
        res = engine.train_one_epoch(
            model, loader, optimizer, scheduler, device=device, epoch=epoch, num_batches=per_epoch, step=step,
            start_batch=start_batch, resume_rng=resume_rng if start_batch else None, grad_clip=t.grad_clip,
            amp=use_amp, amp_dtype=amp_dtype, scaler=scaler, stop=stop, progress=t.progress and ctx.is_main,
            sums=resume_sums if start_batch else None, loss_fn=loss_fn, on_step=on_step,
            desc=f"epoch {epoch + 1}/{t.epochs}")
        step = res.step
        if ctx.distributed:  # the global batch's loss (rank 0 alone saw half of it)
            res.sums = D.mean_over_ranks(res.sums, ctx)
            n = max(1, res.batches_done)
            res.parts = {k: v / n for k, v in res.sums.items()}
            res.mean_loss = res.parts.get("loss", float("nan"))
        if res.stopped:
            path = save(state_dict(res.sums), ckpt.Position(epoch, res.batches_done, step))
            raise Interrupted(stop.signum or 2, str(path))
        history.append(res.mean_loss)
        path = save(state_dict(), ckpt.Position(epoch + 1, 0, step))
        terms = " ".join(f"{k}={v:.3f}" for k, v in res.parts.items() if k != "loss")
        log.info("epoch %d/%d: loss %.4f (%s) %.1f frames/s; checkpoint %s", epoch + 1, t.epochs, res.mean_loss,
                 terms, res.frames * ctx.world_size / max(res.seconds, 1e-9), path.name)
        if stop.requested:
            raise Interrupted(stop.signum or 2, str(path))
    skipped = getattr(train_ds, "skipped", None)
    if skipped and any(skipped.values()):
        log.warning("train split: skipped while reading (counted, see metrics.json train.skipped_frames): %s", skipped)
    return {"epochs": t.epochs, "iterations": step, "batch_size": t.batch_size, "iters_per_epoch": per_epoch,
            "world_size": ctx.world_size, "per_rank_batch_size": local_batch,
            "sync_bn": bool(ctx.distributed and cfg.dist.sync_bn),
            "loss_history": history, "final_loss": history[-1] if history else None,
            "time_s": time.perf_counter() - t_start, "resumed_from": resumed_from,
            "skipped_frames": skipped}


def _predictor(model: torch.nn.Module, precision: str, bf16_stages: Sequence[str]) -> torch.nn.Module:
    """What the val split is predicted with: the model itself in fp32, models.inference's fast
    path under bf16 autocast for ``eval.precision=bf16`` (AP of the deployed low-precision form)."""
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"eval.precision={precision!r}: valid choices are fp32, bf16")
    if precision == "fp32":
        return model
    from models.inference import InferenceDetector

    return InferenceDetector(model, precision=precision, bf16_stages=bf16_stages)


def _speed_runner(model: torch.nn.Module, predictor: torch.nn.Module, fast_path: bool) -> torch.nn.Module:
    """The deployed form of ``model`` that speed is measured on: the bf16 ``predictor`` itself
    (already the fast path), else models.inference's fp32 fast path (BN folded, channels-last)
    when asked and available, else the model itself."""
    if not fast_path:
        return model
    if predictor is not model:
        return predictor
    try:
        from models.inference import InferenceDetector

        return InferenceDetector(model, precision="fp32")
    except Exception as e:  # noqa: BLE001 - timing the plain model is still a valid measurement
        log.warning("inference fast path unavailable for %s (%s: %s); timing the plain model",
                    type(model).__name__, type(e).__name__, e)
        return model


def evaluate(cfg: DictConfig, model: torch.nn.Module, val_ds: Any, device: str, run_dir: Path,
             stop: StopRequest | None = None, ctx: D.DistContext | None = None) -> dict[str, Any] | None:
    """Predict the val split, score it, time the detector; returns the metrics.json blocks
    ``ap``, ``recall``, ``val_frames``, ``memory.inference``, ``speed`` and the artifacts.

    Under torchrun each rank predicts its share of the (first ``eval.max_frames``) val frames;
    the predictions are gathered by frame so each is scored once, in dataset order, and the main
    rank alone scores, times, plots and writes (the others return None).
    """
    ctx = ctx or D.DistContext(device=device)
    from bench.loop import plots
    from bench.loop.evaluate import evaluate_frames
    from bench.loop.timing import measure_speed

    e = cfg.eval
    precision = str(e.get("precision", "fp32"))
    from models.inference import DEFAULT_BF16_STAGES

    predictor = _predictor(model, precision, tuple(e.get("bf16_stages", DEFAULT_BF16_STAGES)))
    loader = engine.make_loader(val_ds, e.batch_size, shuffle=False, num_workers=e.num_workers, seed=cfg.seed,
                                epoch=0, rank=ctx.rank, world_size=ctx.world_size,
                                limit=e.max_frames if ctx.distributed else None)
    with PeakMemory(device) as mem:
        frames = engine.predict_dataset(predictor, loader, device, progress=cfg.train.progress and ctx.is_main,
                                        max_frames=None if ctx.distributed else e.max_frames, stop=stop)
    if ctx.distributed:  # each frame once (the shards' padding repeats some), in dataset order
        order = {fid: i for i, fid in enumerate(val_ds.frame_ids)}
        frames = D.gather_by_key(frames, key=lambda f: order[f[0]], ctx=ctx)
    if stop is not None and stop.requested:  # the weights are in the last checkpoint: resume re-evaluates
        raise Interrupted(stop.signum or 2, str(ckpt.latest(run_dir / "checkpoints")))
    if not ctx.is_main:
        return None
    result = evaluate_frames(frames, val_ds, list(cfg.dataset.class_names), run_dir, image_size=e.image_size,
                             fov_only=e.fov_only, bootstrap=e.bootstrap, seed=cfg.seed, relaxed=e.relaxed,
                             recall_ks=e.recall_ks, recall_ious=e.recall_ious)
    clouds = [val_ds[i].points.to(device) for i in range(min(e.speed.frames, len(val_ds)))]
    speed = measure_speed(_speed_runner(model, predictor, e.speed.fast_path), clouds, device, warmup=e.speed.warmup,
                          iterations=e.speed.iterations, precision=precision,
                          params=sum(p.numel() for p in model.parameters()))
    artifacts = {"predictions": "predictions/", "recall_csv": "recall.csv", "recall_png": "recall.png", "bev": []}
    index = {fid: i for i, fid in enumerate(val_ds.frame_ids)}
    for fid, pred, gt in frames[: e.bev_frames]:
        png = plots.bev_picture(run_dir / "bev" / f"{fid}.png", val_ds[index[fid]].points, gt, pred.detections.boxes,
                                pred.detections.scores, list(cfg.model.point_cloud_range),
                                title=f"{cfg.model.name} - val frame {fid} (green: ground truth, red: detections)")
        artifacts["bev"].append(str(png.relative_to(run_dir)))
    for metric in ("3d", "bev"):
        title = f"{cfg.model.name}: {metric.upper()} precision-recall (devkit's interpolated curve, val split)"
        if plots.pr_curves(run_dir / f"pr_{metric}.png", result["pr_curves"], metric, title=title):
            artifacts[f"pr_{metric}"] = f"pr_{metric}.png"
    return {"ap": result["ap"], "recall": result["recall"], "val_frames": result["val_frames"],
            "fov_dropped_detections": result["fov_dropped_detections"], "inference_memory": mem.as_dict(),
            "speed": speed, "artifacts": artifacts}


def train_and_evaluate(cfg: DictConfig, run_dir: Path, overrides: Sequence[str] = (),
                       experiment: str | None = None) -> dict[str, Any]:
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
    resolved = OmegaConf.to_container(cfg, resolve=True)
    key = config_group_key(resolved)
    command = ["python", "-m", "bench.train", *sys.argv[1:]]
    if ctx.distributed:
        command = ["torchrun", f"--nproc_per_node={os.environ.get('LOCAL_WORLD_SIZE', ctx.world_size)}",
                   "-m", "bench.train", *sys.argv[1:]]
    record = metrics.new_record(
        run_name=cfg.run_name, run_dir=str(run_dir), command=command,
        overrides=list(overrides), group=group_label(cfg.model.name, cfg.dataset.name, overrides), config_key=key,
        experiment=experiment, model=cfg.model.name, dataset=cfg.dataset.name, seed=int(cfg.seed), device=None,
        git=metrics.git_info() if main else None, config=resolved, val_frames=None, fov_dropped_detections=None)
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
        train_ds, val_ds = _build_datasets(cfg, ctx)
        model = engine.build_detector(cfg.model)
        if ctx.distributed and cfg.dist.sync_bn:
            model = D.sync_batchnorm(model, device)
        model = model.to(device)
        from bench.loop.tensorboard import open_logger

        tb = open_logger((cfg.get("log") or {}).get("tensorboard", "auto"), run_dir, main, ctx.world_size)
        if tb is not None:
            stack.callback(tb.close)
        with PeakMemory(device) as train_mem:
            record["train"] = train(cfg, model, train_ds, device, run_dir / "checkpoints", key, stop, ctx,
                                    on_step=tb.on_step if tb else None)
        record["memory"] = {"train": train_mem.as_dict(), "inference": None}
        write()
        model = D.revert_sync_batchnorm(model)  # evaluation and timing use the plain layers
        ev = evaluate(cfg, model, val_ds, device, run_dir, stop, ctx)
        if ev is not None and tb is not None:
            tb.on_evaluation(record["train"]["iterations"], ev["ap"], ev["recall"])
        if ev is not None:
            record["memory"]["inference"] = ev.pop("inference_memory")
            record.update(ev)
            record["artifacts"]["checkpoint"] = str(ckpt.latest(run_dir / "checkpoints").relative_to(run_dir))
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


def _build_datasets(cfg: DictConfig, ctx: D.DistContext) -> tuple[Any, Any]:
    """Train and val datasets; under torchrun the main rank builds first (it may generate the
    synthetic data on first use) while the others wait, so no two ranks generate at once."""
    def build() -> tuple[Any, Any]:
        return (engine.build_dataset(cfg.dataset, cfg.dataset.train_split, cfg.model.point_cloud_range, train=True,
                                     seed=int(cfg.seed)),
                engine.build_dataset(cfg.dataset, cfg.dataset.val_split, cfg.model.point_cloud_range, train=False))

    if ctx.is_main:
        built = build()
        D.barrier(ctx)
        return built
    D.barrier(ctx)
    return build()


@hydra.main(version_base="1.3", config_path="../configs", config_name="train")
def main(cfg: DictConfig) -> str:
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    rank = D.env_rank()
    if rank > 0:
        _quiet_non_main_rank(rank)
    try:
        record = train_and_evaluate(cfg, run_dir, overrides=list(hc.overrides.task),
                                    experiment=hc.runtime.choices.get("experiment"))
    except Interrupted as e:
        log.warning("%s", e)
        sys.exit(128 + e.signum)
    if rank == 0:
        from bench.leaderboard import run_row_markdown

        print(run_row_markdown(record))
    return record["status"]


def _quiet_non_main_rank(rank: int) -> None:
    """Ranks other than 0 log warnings and errors only, to the console, marked with their rank
    (torchrun interleaves the ranks' output), and never into the run folder's log file."""
    root = logging.getLogger()
    for h in list(root.handlers):
        if isinstance(h, logging.FileHandler):
            root.removeHandler(h)
            h.close()
    for h in root.handlers:
        h.setFormatter(logging.Formatter(f"[rank {rank}][%(name)s][%(levelname)s] - %(message)s"))
    root.setLevel(logging.WARNING)


def _non_main_overrides() -> list[str]:
    """Hydra overrides for a torchrun rank > 0: no ``.hydra/`` copy of the config and no log file
    in the run folder (rank 0 writes both); the run folder path itself stays the same, since every
    rank reads its checkpoints on ``resume=true``."""
    if "RANK" not in os.environ or int(os.environ["RANK"]) == 0:
        return []
    return ["hydra.output_subdir=null", "hydra/job_logging=stdout"]


def cli(argv: Sequence[str] | None = None) -> None:
    """Entry point: check plain keys first (listing valid ones), then hand over to Hydra."""
    argv = list(sys.argv[1:] if argv is None else argv)
    problem = check_overrides(str(CONFIG_DIR), "train", argv)
    if problem:
        print(f"Error in the command line: {problem}", file=sys.stderr)
        sys.exit(2)
    sys.argv[1:] = argv + _non_main_overrides()
    main()


if __name__ == "__main__":
    from torch.distributed.elastic.multiprocessing.errors import record as _elastic_record

    # Under torchrun, an uncaught error's traceback goes into the agent's failure summary.
    _elastic_record(cli)()
