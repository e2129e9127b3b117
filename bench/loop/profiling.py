"""Memory and speed of a detector without training (``python -m bench.profile``, :func:`bench.api.profile`): random weights (seeded) or a checkpoint,
synthetic frames (simulated with :mod:`bench.synth`, hdl64) or real ``.bin`` clouds. Writes
``<results_dir>/profile/<run_name>/profile.json`` (atomically)::

    {"schema_version": 1, "model", "device", "precision", "checkpoint", "frames": {"source",
     "count", "points_per_frame"}, "git", "config",
     "memory": {"inference": PeakMemory block},  "speed": speed block}

with the same ``memory`` and ``speed`` blocks as a training run's metrics.json
(:mod:`bench.loop.metrics`; protocol in :mod:`bench.loop.timing`). ``precision=bf16`` and
``fast_path`` use :class:`models.inference.InferenceDetector` (BN folding, channels-last,
bf16 autocast). ``runtime=onnxruntime|openvino`` exports the network to ONNX in a temporary folder
(or reads ``onnx=PATH``, a ``python -m bench.export`` output) and times it in that runtime
(:mod:`bench.deploy.runtimes`; the speed block gains ``runtime``, ``runtime_version``).
SeSame with predicted painting (a painted model and ``dataset=synth_painted_pred``, whose
``paint.segmenter`` / ``paint.checkpoint`` name the segmentation network): plain clouds go
through the segmentation network first (:class:`models.segmentation.painted.PaintedDetector`,
stage ``segment``), so latency, FPS, parameters and memory are those of the whole pipeline
(torch runtime only; the record's ``segmenter`` names the network and its weights; with
``fast_path`` the network is prepared as the detector is, :func:`models.inference.prepare_segmenter`).
The default, ``runtime=auto``, is the fastest fp32 deploy path measured on the development CPU
(``results/runtimes/NOTES.md``): OpenVINO for pillar detectors on the CPU when it is installed,
else torch's fast path (and the plain torch model with ``fast_path=false``).
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Sequence

import torch
from hydra.utils import to_absolute_path
from omegaconf import DictConfig, ListConfig, OmegaConf

from bench.data.kitti import read_points
from bench.data.painting import PAINTED_FEATURES, load_segmenter, paint
from bench.deploy.profile import runtime_block, runtime_runner
from bench.deploy.runtimes import check_choice, resolve_runtime
from bench.io_atomic import atomic_write_json
from bench.loop import engine, metrics, seeding
from bench.loop.checkpoint import load_weights
from bench.loop.memory import PeakMemory
from bench.loop.timing import count_parameters, measure_speed
from bench.synth.generate import simulate_frame
from bench.synth.semantic import detection_classes, semantic_labels
from bench.synth.sensors import get_sensor
from models.build import build_detector, compose_model
from models.detector import Detector
from models.inference import DEFAULT_BF16_STAGES, InferenceDetector, prepare_segmenter
from models.segmentation.painted import PaintedDetector

log = logging.getLogger("bench.profile")


def load_clouds(points: str | Sequence[str] | None, synthetic: DictConfig | dict,
                point_cloud_range: Sequence[float], num_features: int = 4) -> tuple[list[torch.Tensor], str]:
    """The clouds to time, each (N, num_features) float32, and where they come from.

    ``num_features`` 8 (painted models, SeSame): files are read as painted clouds; synthetic frames
    are painted with the simulator's own semantics (so no segmentation cost is included).

    Real files are read with :func:`bench.data.kitti.read_points` (errors name the file); no
    cropping is applied (the voxelizer drops what is out of range, as in deployment).
    """
    if points:
        paths = [points] if isinstance(points, str) else list(points)
        clouds = []
        for p in paths:
            path = Path(to_absolute_path(str(p)))
            if not path.is_file():
                raise FileNotFoundError(f"points={p}: {path} does not exist (give a KITTI velodyne .bin)")
            clouds.append(torch.from_numpy(read_points(path, num_features)))
        return clouds, "files: " + ", ".join(map(str, paths))
    sensor = get_sensor(str(synthetic["sensor"]))
    frames = [simulate_frame(i, sensor, seed=int(synthetic["seed"])) for i in range(int(synthetic["frames"]))]
    clouds = [torch.from_numpy(f.scan.points[:, :4].copy()) for f in frames]
    if num_features != 4:
        if num_features != PAINTED_FEATURES:
            raise ValueError(f"model.num_point_features={num_features}: synthetic frames have 4 or, painted, "
                             f"{PAINTED_FEATURES} features")
        clouds = [torch.from_numpy(paint(c.numpy(), detection_classes(semantic_labels(f.scene, f.scan.hit))))
                  for c, f in zip(clouds, frames)]
    return clouds, f"synthetic: bench.synth {synthetic['sensor']} seed {synthetic['seed']}"


def profile(cfg: DictConfig, out_dir: Path) -> dict[str, Any]:
    """Build, optionally load, time and measure the detector; returns the profile record."""
    device = engine.resolve_device(cfg.device)
    if cfg.precision not in ("fp32", "bf16", "int8"):
        raise ValueError(f"precision={cfg.precision!r}: valid choices are fp32, bf16, int8 (int8: runtime=onnxruntime)")
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    seeding.seed_everything(int(cfg.seed))
    model = build_detector(cfg.model)
    segmenter, seg_source = _segmenter(cfg)
    asked = str(cfg.get("runtime", "torch"))
    if segmenter is not None:
        if asked not in ("auto", "torch"):
            raise ValueError(f"runtime={asked}: SeSame with predicted painting (dataset.paint.segmenter) is "
                             f"profiled in torch only (runtime=torch)")
        asked = "torch"
    if asked == "auto" and (not cfg.fast_path or cfg.precision == "int8"):
        asked = "onnxruntime" if cfg.precision == "int8" else "torch"   # int8 exists in onnxruntime only
    runtime = resolve_runtime(asked, device, model)
    check_choice(runtime, str(cfg.precision))
    if runtime != "torch" and device != "cpu":
        raise ValueError(f"runtime={runtime} runs on the CPU here; use device=cpu (got device={device})")
    source_ckpt = load_weights(model, to_absolute_path(str(cfg.checkpoint))) if cfg.checkpoint else "random weights (seed %d)" % cfg.seed
    model = model.to(device).eval()
    params = count_parameters(model)
    points = OmegaConf.to_container(cfg.points) if isinstance(cfg.points, ListConfig) else cfg.points
    features = 4 if segmenter is not None else int(cfg.model.get("num_point_features", 4))   # it paints them
    clouds, source = load_clouds(points, cfg.synthetic, list(cfg.model.point_cloud_range), features)
    clouds = [c.to(device) for c in clouds]
    runner: torch.nn.Module = model
    if runtime != "torch":
        runner = runtime_runner(cfg, runtime, model, clouds[0], out_dir, calibration=clouds)
    elif cfg.precision != "fp32" or (cfg.fast_path and isinstance(model, Detector)):
        # The fast path folds a one-stage Detector's stages; another topology (PV-RCNN++) is timed as built.
        runner = InferenceDetector(model, precision=cfg.precision,
                                   bf16_stages=tuple(cfg.get("bf16_stages", DEFAULT_BF16_STAGES)))
    if segmenter is not None:
        segmenter = segmenter.to(device).eval()
        if cfg.fast_path:
            segmenter = prepare_segmenter(segmenter)
        runner = PaintedDetector(segmenter, runner)
        params += count_parameters(segmenter)
    with PeakMemory(device) as mem:
        speed = measure_speed(runner, clouds, device, warmup=int(cfg.warmup), iterations=int(cfg.iterations),
                              precision=str(cfg.precision), params=params,
                              flops_model=model if runtime != "torch" else None)
    speed.update(runtime_block(runtime, runner))
    record = {"schema_version": metrics.SCHEMA_VERSION, "model": cfg.model.name, "device": device,
              "precision": cfg.precision, "checkpoint": source_ckpt, "segmenter": seg_source,
              "frames": {"source": source, "count": len(clouds), "points_per_frame": [int(c.shape[0]) for c in clouds]},
              "git": metrics.git_info(), "created_at": metrics.utc_now(),
              "config": OmegaConf.to_container(cfg, resolve=True),
              "memory": {"inference": mem.as_dict()}, "speed": speed}
    atomic_write_json(out_dir / "profile.json", record)
    return record


def _segmenter(cfg: DictConfig) -> tuple[torch.nn.Module | None, dict[str, Any] | None]:
    """The segmentation network that paints the clouds when the dataset is painted with its
    predictions (``dataset.paint.segmenter``), with ``dataset.paint.checkpoint``'s weights or
    random ones (seeded; the cost does not depend on them) - and its description; else (None, None)."""
    paint_cfg = (cfg.get("dataset") or {}).get("paint") or {}
    if "segmenter" not in paint_cfg:
        return None, None
    if int(cfg.model.get("num_point_features", 4)) != PAINTED_FEATURES:
        raise ValueError(f"dataset {cfg.dataset.name} paints clouds with a segmentation network, but model "
                         f"{cfg.model.name} reads {cfg.model.get('num_point_features', 4)} features, not "
                         f"{PAINTED_FEATURES}; use a SeSame model (model=sesame_pillar_cpu, ...)")
    name, ckpt = str(paint_cfg.segmenter), paint_cfg.get("checkpoint")
    if ckpt:
        return load_segmenter(name, Path(to_absolute_path(str(ckpt)))), {"model": name, "checkpoint": str(ckpt)}
    return build_detector(compose_model(name)), {"model": name, "checkpoint": f"random weights (seed {cfg.seed})"}
