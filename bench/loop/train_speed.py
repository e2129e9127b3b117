"""Training throughput: the speed options of the loop and their benchmark.

Options (``train.speed`` in the train config; docs/training_speed.md):

* ``bf16_stages``: detector stages (encoder, backbone, head) whose forward runs under
  ``torch.autocast("cpu", torch.bfloat16)`` in training (AMX on recent Xeons); autograd runs
  their backward in the same precision. Weights, optimizer state and losses stay float32.
  ``auto``: the backbone in bf16 if a short interleaved measurement at the start of the run
  (:func:`resolve_auto`, a few seconds) finds its training step at least
  :data:`AUTO_MIN_SPEEDUP` times faster than float32 on this machine, else nothing in bf16. It
  pays on some CPUs and costs 5-6x on others (results/benchmarks/train_speed.md), so a config
  that must run well everywhere asks the machine. The choice and its measurement go into
  metrics.json (``train.speed.bf16_auto``) and the checkpoints; a resumed run keeps it.
* ``channels_last``: the BEV map and the 2D convolutions' weights in channels-last memory
  format, the layout oneDNN's CPU convolutions run fastest.
* ``batch_targets`` (any device; false by default and in ``configs/train/cpu.yaml``): true assigns the anchor targets of a whole batch in one dense pass
  (:func:`models.heads.anchor_targets.assign_targets_batch`); false frame by frame over each
  box's grid window (:func:`models.heads.anchor_targets.assign_targets_local`, faster). The
  same targets either way.

Both act on CPU only (CUDA mixed precision is ``train.amp``) and only in training mode; the
weights are the same tensors, so checkpoints and evaluation do not change. bf16 applies to a
float32 model only (a float64 one keeps its precision).

The benchmark (``python -m bench.profile mode=train``, :func:`benchmark`) times forward +
backward + optimizer step of each variant on the same pre-loaded batches, interleaving the
variants round by round (the machine is shared: a ratio taken within a round is what means
something), and times data loading on its own.
"""
from __future__ import annotations

import copy
import statistics
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from bench.data.default import ensure_dataset
from bench.io_atomic import atomic_write_json
from bench.loop import engine, metrics, seeding
from bench.loop.engine import build_optimizer
from bench.loop.memory import PeakMemory
from bench.loop.timing import cpu_flags, device_name, has_bf16_units, sync_device
from models.build import build_detector
from models.detector import BF16_STAGES

AUTO_BF16_STAGES = ("backbone",)   # what bf16_stages=auto may turn on (the measured-safe stage)
AUTO_MIN_SPEEDUP = 1.10            # bf16 is taken only when its step is at least this much faster


@dataclass(frozen=True)
class SpeedOptions:
    """The training-speed options of one run (``train.speed``)."""

    bf16_stages: tuple[str, ...] = ()
    channels_last: bool = False
    batch_targets: bool = False
    auto_bf16: bool = False        # bf16_stages=auto, not yet resolved (resolve_auto)
    prepare_in_loader: bool = False
    """The loader's workers voxelize each batch and plan a sparse encoder's rulebook
    (``Detector.preparer``), so the step starts from prepared voxels: the same arithmetic,
    less of it in the step (CPU only; ``apply`` turns it off elsewhere)."""

    @classmethod
    def from_config(cls, node: Mapping[str, Any] | None, where: str = "train.speed") -> "SpeedOptions":
        """From a ``train.speed`` node (None or missing: all off); unknown keys or stages are errors."""
        if node is None:
            return cls()
        d = OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else dict(node)
        keys = ("bf16_stages", "channels_last", "batch_targets", "prepare_in_loader")
        unknown = sorted(set(d) - set(keys))
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {unknown}; valid: {', '.join(keys)}")
        prepare = bool(d.get("prepare_in_loader", False))
        if d.get("bf16_stages") == "auto":
            return cls(channels_last=bool(d.get("channels_last", False)),
                       batch_targets=bool(d.get("batch_targets", False)), auto_bf16=True, prepare_in_loader=prepare)
        if isinstance(d.get("bf16_stages"), str):
            raise ValueError(f"{where}.bf16_stages={d['bf16_stages']!r}: a list of stages from {list(BF16_STAGES)} or 'auto'")
        stages = tuple(d.get("bf16_stages") or ())
        bad = sorted(set(stages) - set(BF16_STAGES))
        if bad:
            raise ValueError(f"{where}.bf16_stages={list(stages)}: unknown stage(s) {bad}; choose from {list(BF16_STAGES)}")
        return cls(bf16_stages=stages, channels_last=bool(d.get("channels_last", False)),
                   batch_targets=bool(d.get("batch_targets", False)), prepare_in_loader=prepare)

    def as_dict(self) -> dict[str, Any]:
        return {"bf16_stages": list(self.bf16_stages), "channels_last": self.channels_last,
                "batch_targets": self.batch_targets, "prepare_in_loader": self.prepare_in_loader}

    @property
    def label(self) -> str:
        parts = [f"bf16[{'+'.join(self.bf16_stages)}]"] if self.bf16_stages else []
        parts += ["bf16[auto]"] if self.auto_bf16 else []
        parts += ["channels_last"] if self.channels_last else []
        parts += ["batch_targets"] if self.batch_targets else []
        parts += ["prepare_in_loader"] if self.prepare_in_loader else []
        return ",".join(parts) or "fp32"


def bf16_applies(model: nn.Module, device: str) -> bool:
    """Whether training bf16 autocast can act on ``model``: a float32 detector on the CPU. (CPU
    autocast lowers float32 ops only: a float64 model, the DDP equivalence test's, keeps its
    precision; CUDA mixed precision is ``train.amp``.)"""
    return device.startswith("cpu") and hasattr(model, "train_bf16_stages") and \
        not any(p.is_floating_point() and p.dtype != torch.float32 for p in model.parameters())


def apply(model: nn.Module, options: SpeedOptions, device: str) -> SpeedOptions:
    """Set ``options`` on a :class:`models.detector.Detector` (in place) and return what is in
    effect: on a non-CPU device, or a model without the detector's stages, bf16 and channels-last
    are off. ``bf16_stages=auto`` must be resolved first (:func:`resolve_auto`)."""
    if options.auto_bf16:
        raise ValueError("train.speed.bf16_stages=auto is decided by a measurement first (resolve_auto)")
    head = getattr(model, "head", None)
    if hasattr(head, "batch_targets"):
        head.batch_targets = bool(options.batch_targets)
    if not device.startswith("cpu") or not hasattr(model, "train_bf16_stages"):
        options = SpeedOptions(batch_targets=options.batch_targets)
    elif not bf16_applies(model, device):
        options = SpeedOptions(channels_last=options.channels_last, batch_targets=options.batch_targets,
                               prepare_in_loader=options.prepare_in_loader)
    if options.prepare_in_loader and not hasattr(model, "preparer"):
        options = replace(options, prepare_in_loader=False)
    if options.bf16_stages:   # (a model here has the detector's stages: see the branches above)
        model.check_bf16_stages(options.bf16_stages, "train.speed.bf16_stages")
    model.train_bf16_stages = tuple(options.bf16_stages)
    model.train_channels_last = bool(options.channels_last)
    if options.channels_last:
        # 2D convolutions only (the sparse 3D middle of SECOND-lite is not a Conv2d).
        for m in model.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last)
    return options


def resolve_auto(model: nn.Module, batches: Callable[[], Sequence[Any]], options: SpeedOptions, device: str,
                 rounds: int = 4, steps: int = 2,
                 flags: set[str] | None = None) -> tuple[SpeedOptions, dict[str, Any]]:
    """``bf16_stages=auto`` decided on this machine: :data:`AUTO_BF16_STAGES` in bf16 when the
    interleaved timing (:func:`benchmark`: ``rounds`` rounds of ``steps`` steps, on copies of
    ``model``, over the batches that ``batches()`` returns) gives a median speed-up of at least
    :data:`AUTO_MIN_SPEEDUP`; ``batches`` is called only when there is something to measure.

    ``model`` is left as it was (its copies train). A CPU whose flags (``flags``, by default
    :func:`bench.loop.timing.cpu_flags`) show no bf16 units is given float32 unmeasured: there
    the probe's minute would only confirm a slowdown. Returns the resolved options and what was
    measured (metrics.json ``train.speed.bf16_auto``).
    """
    base = replace(options, bf16_stages=(), auto_bf16=False)
    record: dict[str, Any] = {"candidate": list(AUTO_BF16_STAGES), "min_speedup": AUTO_MIN_SPEEDUP}
    if not bf16_applies(model, device):
        return base, {**record, "measured": False, "chose_bf16": False,
                      "reason": "bf16 training autocast applies to a float32 detector on the CPU only "
                                "(CUDA: train.amp)"}
    flags = cpu_flags() if flags is None else flags
    if flags is not None and not has_bf16_units(flags):
        return base, {**record, "measured": False, "chose_bf16": False,
                      "reason": "this CPU has no bf16 units (no AVX512-BF16 or AMX in its flags): "
                                "bf16 would be emulated, slower than float32"}
    data = list(batches())
    fast = replace(base, bf16_stages=AUTO_BF16_STAGES)
    res = benchmark(model, data, {"fp32": base, "bf16": fast}, rounds=rounds, steps=steps,
                    batch_size=len(data[0]))
    sp = res["variants"]["bf16"]["speedup_vs_baseline"]
    chosen = sp["median"] >= AUTO_MIN_SPEEDUP
    return (fast if chosen else base), {**record, "measured": True, "chose_bf16": chosen,
                                        "speedup_median": sp["median"], "speedup_per_round": sp["per_round"],
                                        "step_s_median": {k: v["step_s_median"] for k, v in res["variants"].items()}}


@dataclass
class Throughput:
    """Training throughput of the epochs this process ran (metrics.json ``train`` block)."""

    frames: int = 0
    seconds: float = 0.0
    data_wait_s: float = 0.0

    def add(self, frames: int, seconds: float, data_wait_s: float) -> None:
        self.frames += int(frames)
        self.seconds += float(seconds)
        self.data_wait_s += float(data_wait_s)

    def as_dict(self) -> dict[str, Any]:
        """``samples_per_s``: frames trained per wall second of the training steps (data wait
        included); ``compute_samples_per_s``: per second of forward + backward + step alone."""
        compute = self.seconds - self.data_wait_s
        return {"samples_per_s": self.frames / self.seconds if self.seconds > 0 else None,
                "compute_samples_per_s": self.frames / compute if compute > 0 else None,
                "data_wait_s": self.data_wait_s,
                "data_wait_fraction": self.data_wait_s / self.seconds if self.seconds > 0 else None,
                "samples_timed": self.frames}


# ----------------------------------------------------------------------------- benchmark

@dataclass
class VariantTimes:
    """Per-step seconds of one variant, over all rounds."""

    forward: list[float] = field(default_factory=list)
    backward: list[float] = field(default_factory=list)
    step: list[float] = field(default_factory=list)
    total: list[float] = field(default_factory=list)
    per_round: list[float] = field(default_factory=list)   # median total step time of each round


def _timed_step(model: nn.Module, optimizer: torch.optim.Optimizer, batch: Any, t: VariantTimes,
                grad_clip: float | None, device: str = "cpu") -> None:
    sync_device(device)
    t0 = time.perf_counter()
    loss = model.loss(*engine.loss_inputs(model, batch))["loss"]
    sync_device(device)
    t1 = time.perf_counter()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    sync_device(device)
    t2 = time.perf_counter()
    if grad_clip:
        nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    optimizer.step()
    sync_device(device)
    t3 = time.perf_counter()
    t.forward.append(t1 - t0)
    t.backward.append(t2 - t1)
    t.step.append(t3 - t2)
    t.total.append(t3 - t0)


def time_data(dataset: Any, batch_size: int, n_batches: int, seed: int) -> dict[str, Any]:
    """Seconds to read, augment (GT sampling, flips, ...) and collate ``n_batches`` batches in
    this process (what one loader worker does); returns the batches and the per-batch times."""
    loader = engine.make_loader(dataset, batch_size, shuffle=True, num_workers=0, seed=seed, epoch=0, drop_last=True)
    it, batches, times = iter(loader), [], []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in a DataLoader worker
    try:
        for _ in range(n_batches):
            t0 = time.perf_counter()
            batches.append(next(it))
            times.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    return {"batches": batches, "seconds": times}


def prepared_batches(model: nn.Module, batches: Sequence[Any]) -> tuple[list[Any], list[float]]:
    """``batches`` with the voxels (and a sparse encoder's rulebook) that a
    ``prepare_in_loader`` worker adds (``model.preparer()``, one thread as in a worker), and the
    seconds each took: work moved out of the step into data loading."""
    prepare, out, secs = model.preparer(), [], []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for b in batches:
            t0 = time.perf_counter()
            out.append(replace(b, voxels=prepare(b.points)))
            secs.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    return out, secs


def _summary(t: VariantTimes, batch_size: int) -> dict[str, Any]:
    med = statistics.median(t.total)
    return {"step_s_median": med, "samples_per_s": batch_size / med,
            "forward_s_median": statistics.median(t.forward), "backward_s_median": statistics.median(t.backward),
            "optimizer_s_median": statistics.median(t.step), "steps": len(t.total),
            "round_medians_s": t.per_round}


def benchmark(model: nn.Module, batches: Sequence[Any], variants: Mapping[str, SpeedOptions], *, rounds: int,
              steps: int, batch_size: int, lr: float = 0.003, grad_clip: float | None = 10.0,
              warmup: int = 1, device: str = "cpu") -> dict[str, Any]:
    """Interleaved training-step timing of ``variants`` (the first is the baseline) on ``device``.

    Each variant trains its own copy of ``model`` (same initial weights, moved to ``device`` with
    the batches; on CUDA every phase is timed to a synchronisation) with AdamW. A round runs
    ``steps`` steps of every variant, cycling through ``batches``; the variants' order alternates
    from round to round. The ratio of a round is baseline median / variant median in that round;
    the reported ratio is the median over rounds (with min and max).

    A variant with ``prepare_in_loader`` steps on batches prepared beforehand
    (:func:`prepared_batches`); what that preparation took per batch, data loading's share
    now, is reported apart (``prepare_s_median``), not in the step.
    """
    names = list(variants)
    if device != "cpu":
        batches = [b.to(device) for b in batches]
    runs, prep_s = {}, {}
    for name in names:
        m = copy.deepcopy(model).to(device).train()
        data = batches
        if apply(m, variants[name], device).prepare_in_loader:
            data, prep_s[name] = prepared_batches(m, batches)
        opt, _ = build_optimizer(m, lr=lr, weight_decay=0.01, total_steps=10_000)
        runs[name] = (m, opt, VariantTimes(), data)
        for i in range(warmup):  # oneDNN / cuDNN pick kernels on first use: keep that out of the timings
            _timed_step(m, opt, data[i % len(data)], VariantTimes(), grad_clip, device)
    k = 0
    for r in range(rounds):
        order = names if r % 2 == 0 else names[::-1]
        for name in order:
            m, opt, t, data = runs[name]
            n0 = len(t.total)
            for s in range(steps):
                _timed_step(m, opt, data[(k + s) % len(data)], t, grad_clip, device)
            t.per_round.append(statistics.median(t.total[n0:]))
        k += steps
    base = names[0]
    out: dict[str, Any] = {"baseline": base, "rounds": rounds, "steps_per_round": steps, "batch_size": batch_size,
                           "variants": {}}
    for name in names:
        t = runs[name][2]
        ratios = [b / v for b, v in zip(runs[base][2].per_round, t.per_round)]
        out["variants"][name] = {"options": asdict(variants[name]), **_summary(t, batch_size),
                                 "speedup_vs_baseline": {"median": statistics.median(ratios), "min": min(ratios),
                                                         "max": max(ratios), "per_round": ratios}}
        if name in prep_s:
            out["variants"][name]["prepare_s_median"] = statistics.median(prep_s[name])
    return out


def profile_train(cfg: DictConfig, out_dir: Any) -> dict[str, Any]:
    """``python -m bench.profile mode=train``: data-loading time and interleaved training-step
    timing of ``train_bench.variants`` for ``cfg.model`` on ``cfg.dataset``'s train split.
    Writes ``<out_dir>/train_speed.json`` (atomically) and returns the record."""
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    device = engine.resolve_device(str(cfg.device))
    b = cfg.train_bench
    variants = {str(k): SpeedOptions.from_config(v, where=f"train_bench.variants.{k}") for k, v in b.variants.items()}
    if not variants:
        raise ValueError("train_bench.variants is empty: name at least one (the first is the baseline)")
    ensure_dataset(cfg.dataset)
    seeding.seed_everything(int(cfg.seed))
    ds = engine.build_dataset(cfg.dataset, cfg.dataset.train_split, cfg.model.point_cloud_range, train=True,
                              seed=int(cfg.seed))
    data = time_data(ds, int(b.batch_size), int(b.batches), int(cfg.seed))
    model = build_detector(cfg.model)
    with PeakMemory(device) as mem:   # every variant's copy is held at once: the peak of them all
        res = benchmark(model, data["batches"], variants, rounds=int(b.rounds), steps=int(b.steps),
                        batch_size=int(b.batch_size), device=device)
    per_sample = statistics.median(data["seconds"]) / int(b.batch_size)
    record = {"schema_version": metrics.SCHEMA_VERSION, "mode": "train", "model": cfg.model.name,
              "dataset": cfg.dataset.name, "device": device, "device_name": device_name(device),
              "threads": torch.get_num_threads(), "git": metrics.git_info(),
              "created_at": metrics.utc_now(),
              "data": {"seconds_per_batch": data["seconds"], "seconds_per_sample_median": per_sample,
                       "samples_per_s_one_worker": 1.0 / per_sample,
                       "points_per_frame_mean": sum(int(p.shape[0]) for bt in data["batches"] for p in bt.points)
                       / sum(len(bt) for bt in data["batches"])},
              **res, "memory": {"train_all_variants": mem.as_dict()},
              "config": OmegaConf.to_container(cfg, resolve=True)}
    atomic_write_json(Path(out_dir) / "train_speed.json", record)
    return record


def format_record(rec: Mapping[str, Any]) -> str:
    """One line per variant: samples/s, step split and speed-up over the baseline."""
    lines = [f"{rec['model']} on {rec['dataset']}, {rec.get('device_name', 'cpu')} (batch {rec['batch_size']}, {rec['threads']} threads, "
             f"{rec['rounds']} rounds x {rec['steps_per_round']} steps interleaved): data loading "
             f"{rec['data']['seconds_per_sample_median'] * 1e3:.1f} ms/sample in one process"]
    for name, v in rec["variants"].items():
        s = v["speedup_vs_baseline"]
        lines.append(f"  {name:>12}: {v['samples_per_s']:.2f} samples/s (step {v['step_s_median'] * 1e3:.0f} ms: "
                     f"fwd {v['forward_s_median'] * 1e3:.0f}, bwd {v['backward_s_median'] * 1e3:.0f}, "
                     f"opt {v['optimizer_s_median'] * 1e3:.0f}); x{s['median']:.2f} "
                     f"[{s['min']:.2f}-{s['max']:.2f}] vs {rec['baseline']}")
    return "\n".join(lines)
