"""Inference speed at batch 1: end-to-end latency, per-stage breakdown, parameters and FLOPs.

Protocol (:func:`measure_speed`): the detector in eval mode under ``torch.inference_mode``; frames
are fed one at a time (batch 1), cycling through the given clouds; ``warmup`` frames first are
not timed; each timed frame is bracketed by a device synchronisation (``torch.cuda.synchronize``
on CUDA; a no-op on CPU) so the clock measures finished work. Two passes:

* end to end: ``detector.predict([points])`` per frame -> ``latency_ms`` median / p90 / mean and
  ``fps = 1000 / median``;
* by stage: voxelize (``detector.voxelizer``), encode (``encoder``), backbone, head (``head``
  forward) and postprocess (``head.decode`` + ``postprocess``: top-K, NMS), each closed by a
  synchronisation -> ``stages_ms`` medians. A detector of another topology (two-stage: PV-RCNN++)
  names its own stages with ``profile_stages()`` ((name, fn) pairs run as a chain). A :class:`models.inference.InferenceDetector` (BN
  folding, channels-last, optional bf16) is timed through its own stage methods
  (``fast_path: true`` in the block). The stage medians add up to about the end-to-end
  median (the extra synchronisations cost a little on CUDA).
* a segmentation network (``task = "segmentation"``,
  :class:`models.segmentation.pillar_seg.PillarSegmenter`): voxelize, encode, backbone, classify
  (the per-point head and the argmax);
* a :class:`models.segmentation.painted.PaintedDetector` (SeSame with predicted painting):
  ``segment`` (the segmentation network's predict and the painting) before its detector's stages,
  so its end-to-end latency includes the segmentation.

FLOPs (:func:`count_flops`) come from ``torch.utils.flop_counter.FlopCounterMode`` over one
forward up to the head. It counts aten matmul/conv ops; it does not see spconv's sparse
convolutions (custom kernels), so for a detector with an spconv middle the figure is a lower
bound and ``flops_note`` says so.
"""
from __future__ import annotations

import contextlib
import platform
import statistics
import time
from typing import Any, Callable, ContextManager, Sequence

import psutil
import torch
from torch import Tensor, nn
from torch.utils.flop_counter import FlopCounterMode


def sync_device(device: str) -> None:
    """Wait for ``device``'s queued work (CUDA runs asynchronously), so that a clock reading
    after it includes that work; nothing to wait for on the CPU."""
    if device.startswith("cuda"):
        torch.cuda.synchronize(torch.device(device))


def _percentile(values: Sequence[float], q: float) -> float:
    ordered = sorted(values)
    k = (len(ordered) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (k - lo)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def uses_spconv(model: nn.Module) -> bool:
    """True when any submodule comes from the spconv package (its FLOPs are not counted)."""
    return any(type(m).__module__.startswith("spconv") for m in model.modules())


def count_flops(detector: nn.Module, points: Tensor, autocast: Callable[[], ContextManager] | None = None) -> dict[str, Any]:
    """FLOPs of one forward (voxelize -> head) on ``points`` (N, 4), batch 1."""
    autocast = autocast or contextlib.nullcontext
    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), autocast(), counter:
        detector([points])
    note = "FlopCounterMode over voxelize->head (aten ops; a multiply-add counts 2)"
    if uses_spconv(detector):
        note += "; spconv sparse convolutions are NOT counted, so this is a lower bound"
    return {"flops_per_frame": int(counter.get_total_flops()), "flops_note": note}


def _stages(detector: nn.Module) -> tuple[Callable, Callable, Callable, Callable, nn.Module, Callable]:
    """(voxelize, encode, backbone, head, inner detector, autocast) of a
    :class:`models.detector.Detector` or of a :class:`models.inference.InferenceDetector`
    (whose stage methods apply its layout changes and its precision)."""
    if hasattr(detector, "voxelize") and hasattr(detector, "detector"):
        inner = detector.detector
        return (detector.voxelize, detector.encode, detector.backbone, detector.head, inner, contextlib.nullcontext)
    return (detector.voxelizer, detector.encoder, detector.backbone, detector.head, detector, contextlib.nullcontext)


def _pipeline_times(stages: Sequence[tuple[str, Callable[[Any], Any]]], points: Tensor,
                    device: str) -> dict[str, float]:
    """Times of a detector's own ``profile_stages()`` (name, fn) chain: the first fn takes the
    batch ``[points]``, each next one the previous output (a two-stage detector's stages)."""
    x: Any = [points]
    times = {}
    for name, fn in stages:
        t0 = time.perf_counter()
        x = fn(x)
        sync_device(device)
        times[name] = (time.perf_counter() - t0) * 1e3
    return times


def _stage_times(detector: nn.Module, points: Tensor, device: str) -> dict[str, float]:
    if hasattr(detector, "profile_stages"):
        return _pipeline_times(detector.profile_stages(), points, device)
    marks = [time.perf_counter()]

    def mark() -> None:
        sync_device(device)
        marks.append(time.perf_counter())

    if hasattr(detector, "segmenter") and hasattr(detector, "paint"):   # PaintedDetector
        painted = detector.paint([points]); mark()
        return {"segment": (marks[1] - marks[0]) * 1e3, **_stage_times(detector.detector, painted[0], device)}
    if getattr(detector, "task", None) == "segmentation":
        voxels = detector.voxelizer([points]); mark()
        feats = detector.encoder(voxels); mark()
        bev = detector.backbone(feats); mark()
        detector.decode([points], *detector.classify([points], bev)); mark()
        names = ("voxelize", "encode", "backbone", "classify")
        return {n: (marks[i + 1] - marks[i]) * 1e3 for i, n in enumerate(names)}
    voxelize, encode, backbone, head, inner, autocast = _stages(detector)

    voxels = voxelize([points]); mark()
    with autocast():
        feats = encode(voxels); mark()
        bev = backbone(feats); mark()
        out = head(bev); mark()
    inner.postprocess(inner.head.decode(out, inner.postprocess.pre_nms_top_k)); mark()
    names = ("voxelize", "encode", "backbone", "head", "postprocess")
    return {n: (marks[i + 1] - marks[i]) * 1e3 for i, n in enumerate(names)}


def measure_speed(detector: nn.Module, clouds: Sequence[Tensor], device: str, warmup: int = 5,
                  iterations: int = 20, autocast: Callable[[], ContextManager] | None = None,
                  precision: str = "fp32", params: int | None = None,
                  flops_model: nn.Module | None = None) -> dict[str, Any]:
    """Batch-1 latency of ``detector`` on ``clouds`` (each (N_i, 4), already on ``device``).

    Returns the ``speed`` block of metrics.json / profile.json (see the module docstring).
    ``params`` overrides the parameter count (pass the trained model's: BN folding removes some).
    ``flops_model``: the torch module whose FLOPs are counted when ``detector`` runs outside torch
    (an ONNX runtime, :mod:`bench.deploy.runtimes`), which the FLOP counter cannot see into.
    """
    if not clouds:
        raise ValueError("measure_speed needs at least one point cloud")
    autocast = autocast or contextlib.nullcontext
    was_training = detector.training
    detector.eval()
    timed = getattr(detector, "detector", None) if hasattr(detector, "segmenter") else detector   # PaintedDetector's
    fast_path = hasattr(timed, "voxelize") and hasattr(timed, "detector")
    frame = lambda i: clouds[i % len(clouds)]  # noqa: E731
    total: list[float] = []
    stages: dict[str, list[float]] = {}
    try:
        with torch.inference_mode(), autocast():
            for i in range(warmup):
                detector.predict([frame(i)])
            sync_device(device)
            for i in range(iterations):
                t0 = time.perf_counter()
                detector.predict([frame(i)])
                sync_device(device)
                total.append((time.perf_counter() - t0) * 1e3)
            for i in range(iterations):
                for k, v in _stage_times(detector, frame(i), device).items():
                    stages.setdefault(k, []).append(v)
    finally:
        detector.train(was_training)
    median = statistics.median(total)
    return {
        "device": device,
        "device_name": device_name(device),
        "precision": precision,
        "fast_path": fast_path,
        "batch_size": 1,
        "warmup": warmup,
        "iterations": iterations,
        "threads": torch.get_num_threads(),
        "latency_ms": {"median": median, "p90": _percentile(total, 0.9), "mean": statistics.fmean(total),
                       "min": min(total)},
        "fps": 1000.0 / median,
        "stages_ms": {k: statistics.median(v) for k, v in stages.items()},
        "params": params if params is not None else count_parameters(detector),
        **count_flops(flops_model if flops_model is not None else detector, frame(0), autocast),
    }


def device_name(device: str) -> str:
    """A human name of the device timings were taken on (GPU model, or CPU model and cores).

    A CPU is named with its family and model numbers where Linux gives them: virtual machines
    often show only "AMD EPYC", and two of them (AVX2 only, and AVX-512 with AVX512-BF16)
    stepped 3-4x apart on this project's code."""
    if device.startswith("cuda") and torch.cuda.is_available():
        return torch.cuda.get_device_name(torch.device(device))
    info = cpuinfo() or {}
    cpu = info.get("model name") or platform.processor() or platform.machine()
    if "cpu family" in info and "model" in info:
        cpu += f", family {info['cpu family']} model {info['model']}"
    return (f"{cpu} ({psutil.cpu_count(logical=True)} logical cores, {torch.get_num_threads()} torch threads, "
            f"{cpu_isa(set(info.get('flags', '').split()))})")


def cpuinfo() -> dict[str, str] | None:
    """The first processor's fields in ``/proc/cpuinfo`` (``model name``, ``cpu family``,
    ``model``, ``flags``, ...), or None where there is no such file (another OS)."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        return None
    fields = (line.split(":", 1) for line in text.split("\n\n", 1)[0].splitlines() if ":" in line)
    return {k.strip(): v.strip() for k, v in fields}


def cpu_flags() -> set[str] | None:
    """The CPU's feature flags as Linux lists them (``/proc/cpuinfo``), or None where they
    cannot be read (another OS): callers then know nothing, not that a feature is absent."""
    flags = (cpuinfo() or {}).get("flags")
    return None if flags is None else set(flags.split())


def has_bf16_units(flags: set[str]) -> bool:
    """Whether the CPU multiplies bf16 natively (AVX512-BF16 or AMX): without them bf16 matmuls
    and convolutions are emulated, and measured 5-8x slower than float32 a training step
    (results/benchmarks/train_speed/before_after_amd_epyc_avx2_2026-12-24.json)."""
    return bool({"avx512_bf16", "amx_tile"} & flags)


def cpu_isa(flags: set[str]) -> str:
    """The CPU's vector instruction set as torch uses it (``AVX2``, ``AVX512``), with the bf16
    units named (``AVX512-BF16``, ``AMX``): CPUs that share a model name ("AMD EPYC") step at
    very different speeds on the same code when these differ, and bf16 pays only with them."""
    extra = [name for flag, name in (("avx512_bf16", "AVX512-BF16"), ("amx_tile", "AMX")) if flag in flags]
    return " + ".join([torch.backends.cpu.get_cpu_capability(), *extra])
