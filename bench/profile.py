"""``python -m bench.profile model=NAME [checkpoint=PATH] [points=FILE.bin] [device=cpu|cuda] [precision=fp32|bf16]
[runtime=torch|onnxruntime|openvino]``

Memory and speed of a detector without training: random weights (seeded) or a checkpoint,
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
The default, ``runtime=auto``, is the fastest fp32 deploy path measured on the development CPU
(``results/runtimes/NOTES.md``): OpenVINO for pillar detectors on the CPU when it is installed,
else torch's fast path (and the plain torch model with ``fast_path=false``).
"""
from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Any, Sequence

import hydra
import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

from bench.io_atomic import atomic_write_json
from bench.loop import engine, metrics, seeding
from bench.loop.checkpoint import model_state_dict
from bench.loop.config import register_resolvers
from bench.loop.memory import PeakMemory
from bench.loop.timing import count_parameters, measure_speed

log = logging.getLogger("bench.profile")
register_resolvers()


def load_clouds(points: str | Sequence[str] | None, synthetic: DictConfig | dict,
                point_cloud_range: Sequence[float]) -> tuple[list[torch.Tensor], str]:
    """The clouds to time, each (N, 4) float32, and where they come from.

    Real files are read with :func:`bench.data.kitti.read_points` (errors name the file); no
    cropping is applied (the voxelizer drops what is out of range, as in deployment).
    """
    from hydra.utils import to_absolute_path

    if points:
        from bench.data.kitti import read_points

        paths = [points] if isinstance(points, str) else list(points)
        clouds = []
        for p in paths:
            path = Path(to_absolute_path(str(p)))
            if not path.is_file():
                raise FileNotFoundError(f"points={p}: {path} does not exist (give a KITTI velodyne .bin)")
            clouds.append(torch.from_numpy(read_points(path)))
        return clouds, "files: " + ", ".join(map(str, paths))
    from bench.synth.generate import simulate_frame
    from bench.synth.sensors import get_sensor

    sensor = get_sensor(str(synthetic["sensor"]))
    clouds = [torch.from_numpy(simulate_frame(i, sensor, seed=int(synthetic["seed"])).scan.points[:, :4].copy())
              for i in range(int(synthetic["frames"]))]
    return clouds, f"synthetic: bench.synth {synthetic['sensor']} seed {synthetic['seed']}"


def load_weights(model: torch.nn.Module, checkpoint: str) -> str:
    """Load ``checkpoint`` into ``model`` strictly; OpenPCDet checkpoints of PointPillars go
    through ``models.pointpillars.load_openpcdet``'s key mapping."""
    from hydra.utils import to_absolute_path

    path = Path(to_absolute_path(checkpoint))
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint={checkpoint}: {path} does not exist")
    obj = torch.load(path, map_location="cpu", weights_only=False)
    if isinstance(obj, dict) and "model_state" in obj:
        from models.pointpillars import load_openpcdet

        loaded = load_openpcdet(obj)
        model.load_state_dict(loaded.state_dict())
        return f"{path} (OpenPCDet)"
    result = model.load_state_dict(model_state_dict(obj), strict=True)
    del result
    return str(path)


def profile(cfg: DictConfig, out_dir: Path) -> dict[str, Any]:
    """Build, optionally load, time and measure the detector; returns the profile record."""
    device = engine.resolve_device(cfg.device)
    if cfg.precision not in ("fp32", "bf16", "int8"):
        raise ValueError(f"precision={cfg.precision!r}: valid choices are fp32, bf16, int8 (int8: runtime=onnxruntime)")
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    seeding.seed_everything(int(cfg.seed))
    model = engine.build_detector(cfg.model)
    from bench.deploy.runtimes import check_choice, resolve_runtime

    asked = str(cfg.get("runtime", "torch"))
    if asked == "auto" and (not cfg.fast_path or cfg.precision == "int8"):
        asked = "onnxruntime" if cfg.precision == "int8" else "torch"   # int8 exists in onnxruntime only
    runtime = resolve_runtime(asked, device, model)
    check_choice(runtime, str(cfg.precision))
    if runtime != "torch" and device != "cpu":
        raise ValueError(f"runtime={runtime} runs on the CPU here; use device=cpu (got device={device})")
    source_ckpt = load_weights(model, str(cfg.checkpoint)) if cfg.checkpoint else "random weights (seed %d)" % cfg.seed
    model = model.to(device).eval()
    params = count_parameters(model)
    points = OmegaConf.to_container(cfg.points) if isinstance(cfg.points, ListConfig) else cfg.points
    clouds, source = load_clouds(points, cfg.synthetic, list(cfg.model.point_cloud_range))
    clouds = [c.to(device) for c in clouds]
    runner: torch.nn.Module = model
    if runtime != "torch":
        from bench.deploy.profile import runtime_runner

        runner = runtime_runner(cfg, runtime, model, clouds[0], out_dir, calibration=clouds)
    elif cfg.fast_path or cfg.precision != "fp32":
        from models.inference import DEFAULT_BF16_STAGES, InferenceDetector

        runner = InferenceDetector(model, precision=cfg.precision,
                                   bf16_stages=tuple(cfg.get("bf16_stages", DEFAULT_BF16_STAGES)))
    with PeakMemory(device) as mem:
        speed = measure_speed(runner, clouds, device, warmup=int(cfg.warmup), iterations=int(cfg.iterations),
                              precision=str(cfg.precision), params=params,
                              flops_model=model if runtime != "torch" else None)
    from bench.deploy.profile import runtime_block

    speed.update(runtime_block(runtime, runner))
    record = {"schema_version": metrics.SCHEMA_VERSION, "model": cfg.model.name, "device": device,
              "precision": cfg.precision, "checkpoint": source_ckpt,
              "frames": {"source": source, "count": len(clouds), "points_per_frame": [int(c.shape[0]) for c in clouds]},
              "git": metrics.git_info(), "created_at": metrics.utc_now(),
              "config": OmegaConf.to_container(cfg, resolve=True),
              "memory": {"inference": mem.as_dict()}, "speed": speed}
    atomic_write_json(out_dir / "profile.json", record)
    return record


@hydra.main(version_base="1.3", config_path="../configs", config_name="profile")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    out_dir = Path(HydraConfig.get().runtime.output_dir)
    rec = profile(cfg, out_dir)
    s = rec["speed"]
    stages = ", ".join(f"{k} {v:.1f}" for k, v in s["stages_ms"].items())
    print(f"{rec['model']} on {s['device_name']} ({rec['precision']}): median {s['latency_ms']['median']:.1f} ms, "
          f"p90 {s['latency_ms']['p90']:.1f} ms, {s['fps']:.1f} FPS; stages (ms): {stages}; "
          f"{s['params'] / 1e6:.2f} M params, {s['flops_per_frame'] / 1e9:.1f} GFLOP/frame; "
          f"peak RSS {rec['memory']['inference']['cpu_rss_peak_mb']:.0f} MiB -> {out_dir / 'profile.json'}")


def cli() -> None:
    from bench.loop.config import check_overrides
    from bench.train import CONFIG_DIR

    problem = check_overrides(str(CONFIG_DIR), "profile", sys.argv[1:])
    if problem:
        print(f"Error in the command line: {problem}", file=sys.stderr)
        sys.exit(2)
    main()


if __name__ == "__main__":
    cli()
