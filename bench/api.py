"""The Python API of the harness; the command lines are thin wrappers over it.

    from bench import api

    run = api.train(["model=pillarbin_cpu", "train=smoke", "dataset=synth_tiny"])   # python -m bench.train ...
    run.status, run.ap["Car"]["3d"]["R40"]["moderate"], run.checkpoint

    loaded = api.load(run.run_dir)                  # or a checkpoint file
    report = api.evaluate(loaded.model, loaded.val_dataset(), loaded.cfg, out_dir="/tmp/eval")
    report = api.evaluate_checkpoint(run.checkpoint, precision="bf16")   # python -m bench.eval checkpoint=...
    report = api.evaluate_checkpoint(run.checkpoint, runtime="openvino", precision="bf16")   # ... runtime=openvino
    record = api.profile(["model=second_lite_cpu"])                      # python -m bench.profile ...

Each takes either a composed config or the command line's overrides (composed here exactly as the
command composes them, run name included), so a script and a command give the same run folder.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from bench.configs import compose as compose_config
from bench.deploy.profile import deployed_runner
from bench.deploy.runtimes import check_choice
from bench.io_atomic import atomic_write_json
from bench.loop import checkpoint as ckpt
from bench.loop import engine
from bench.loop.config import register_resolvers
from bench.loop.evaluate import evaluate_detector
from bench.loop.profiling import profile as profile_detector
from bench.loop.run import train_and_evaluate
from bench.loop.train_speed import profile_train
from models.build import build_detector
from models.inference import DEFAULT_BF16_STAGES
from models.two_stage.proposals import ProposalLayer

log = logging.getLogger("bench.api")
register_resolvers()

Config = DictConfig | Sequence[str]


def compose(config_name: str = "train", overrides: Sequence[str] = ()) -> DictConfig:
    """The config ``python -m bench.<app> OVERRIDES`` would run with (``configs/<config_name>.yaml``).

    Interpolations of Hydra's own node (the run name's ``${hydra:job.override_dirname}``) are
    resolved as under the command line, then that node is dropped.
    """
    cfg = compose_config(config_name, overrides, return_hydra_config=True)
    job = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])
    previous = HydraConfig.instance().cfg
    HydraConfig.instance().set_config(cfg)   # what ${hydra:...} reads
    try:
        OmegaConf.resolve(job)
    finally:
        HydraConfig.instance().cfg = previous
    OmegaConf.set_struct(job, True)
    return job


def _experiment(overrides: Sequence[str]) -> str | None:
    """The ``experiment=NAME`` group choice among the overrides (recorded in metrics.json)."""
    found = [o.split("=", 1)[1] for o in overrides if o.lstrip("+").split("=", 1)[0] == "experiment"]
    return found[-1] if found else None


def _config(cfg: Config, config_name: str) -> tuple[DictConfig, list[str]]:
    if isinstance(cfg, DictConfig):
        return cfg, []
    overrides = [str(o) for o in cfg]
    return compose(config_name, overrides), overrides


@dataclass
class Run:
    """A finished (or failed) training run: its folder and its ``metrics.json`` record."""

    run_dir: Path
    record: dict[str, Any]

    @property
    def status(self) -> str:
        return str(self.record.get("status"))

    @property
    def ap(self) -> dict[str, Any]:
        return self.record.get("ap") or {}

    @property
    def checkpoint(self) -> Path | None:
        return ckpt.latest(self.run_dir / "checkpoints")


def train(cfg: Config = (), run_dir: str | Path | None = None, reuse_completed: bool = False) -> Run:
    """Train and evaluate one configuration, as ``python -m bench.train`` does.

    Args:
        cfg: a config from :func:`compose`, or the command line's overrides.
        run_dir: where the run writes; default ``<results_dir>/runs/<run_name>`` as the command.
        reuse_completed: return the run already in ``run_dir`` if its record says completed.
    """
    cfg, overrides = _config(cfg, "train")
    run_dir = Path(run_dir) if run_dir is not None else Path(cfg.results_dir) / "runs" / str(cfg.run_name)
    record_file = run_dir / "metrics.json"
    if reuse_completed and record_file.is_file():
        record = json.loads(record_file.read_text())
        if record.get("status") == "completed":
            log.info("reusing completed run %s", run_dir)
            return Run(run_dir, record)
    run_dir.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(run_dir / "train.log")
    handler.setFormatter(logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"))
    handler.setLevel(logging.INFO)
    bench_log = logging.getLogger("bench")   # the harness's own loggers, as the command's log holds
    level = bench_log.level
    bench_log.setLevel(min(level or logging.INFO, logging.INFO))
    bench_log.addHandler(handler)
    try:
        record = train_and_evaluate(cfg, run_dir, overrides=overrides,
                                    experiment=_experiment(overrides),
                                    command=["python", "-m", "bench.train", *overrides])
    finally:
        bench_log.removeHandler(handler)
        bench_log.setLevel(level)
        handler.close()
    return Run(run_dir, record)


@dataclass
class Loaded:
    """A trained detector with the config of the run that trained it."""

    model: torch.nn.Module
    cfg: DictConfig
    run_dir: Path
    checkpoint: str

    def val_dataset(self) -> Any:
        """The run's val split, as its evaluation read it."""
        c = self.cfg
        return engine.build_dataset(c.dataset, c.dataset.val_split, c.model.point_cloud_range, train=False)


def run_config(path: str | Path) -> tuple[Path, Path, DictConfig]:
    """(checkpoint file, run folder, the run's resolved config) of a run folder or checkpoint."""
    file = ckpt.resolve(path)
    run_dir = file.resolve().parent.parent
    record = run_dir / "metrics.json"
    if not record.is_file():
        raise FileNotFoundError(f"checkpoint={path}: no {record}; a checkpoint is evaluated with the config "
                                f"of the bench.train run that wrote it (<run>/checkpoints/ beside <run>/metrics.json)")
    config = json.loads(record.read_text()).get("config")
    if not config:
        raise ValueError(f"{record} holds no 'config' block")
    return file, run_dir, OmegaConf.create(config)


def load(path: str | Path, device: str = "cpu") -> Loaded:
    """The detector of a run folder or checkpoint file, weights loaded strictly, in eval mode."""
    file, run_dir, cfg = run_config(path)
    model = build_detector(cfg.model)
    source = ckpt.load_weights(model, file)
    return Loaded(model.to(engine.resolve_device(device)).eval(), cfg, run_dir, source)


@dataclass
class Report:
    """What one evaluation measured: the ``ap``, ``recall``, ``speed`` and ``memory`` blocks of
    metrics.json (schema in :mod:`bench.loop.metrics`) and the files it wrote."""

    ap: dict[str, Any]
    recall: dict[str, Any]
    val_frames: int
    speed: dict[str, Any]
    memory: dict[str, Any]
    artifacts: dict[str, Any]
    fov_dropped_detections: int
    skipped_frames: dict[str, Any]


def evaluate(model: torch.nn.Module, dataset: Any, cfg: DictConfig, out_dir: str | Path,
             device: str = "cpu", predictor: torch.nn.Module | None = None) -> Report:
    """Predict, score (devkit AP with intervals, RoI recall) and time ``dataset`` with ``model``,
    under ``cfg.eval`` (a composed train config or a run's), writing files into ``out_dir``.
    ``predictor``: a deployed form of ``model`` that predicts and is timed instead (a runtime's,
    :func:`bench.deploy.profile.deployed_runner`)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    block = evaluate_detector(cfg, model, dataset, engine.resolve_device(device), out_dir, predictor=predictor)
    assert block is not None  # a single process is always the main rank
    return Report(ap=block["ap"], recall=block["recall"], val_frames=block["val_frames"], speed=block["speed"],
                  memory={"inference": block["inference_memory"]}, artifacts=block["artifacts"],
                  fov_dropped_detections=block["fov_dropped_detections"],
                  skipped_frames={"val": block["val_skipped_frames"]})


def eval_dir_name(runtime: str, precision: str, num_rois: int | None = None) -> str:
    """Default folder of an evaluation in its run: ``eval_<precision>`` (torch), ``eval_<runtime>_<precision>``,
    with ``_rois<K>`` when only K RoIs were refined."""
    name = f"eval_{precision}" if runtime == "torch" else f"eval_{runtime}_{precision}"
    return name if num_rois is None else f"{name}_rois{int(num_rois)}"


def limit_rois(model: torch.nn.Module, num_rois: int, model_name: str) -> None:
    """Make a two-stage ``model`` refine only its first ``num_rois`` RoIs at test time."""
    layer = getattr(model, "proposals", None)
    if not isinstance(layer, ProposalLayer):
        raise ValueError(f"num_rois={num_rois}: model {model_name!r} has no proposal layer; "
                         "only two-stage detectors (e.g. pv_rcnn_pp) refine RoIs")
    layer.set_test_rois(num_rois)


def _runtime_predictor(loaded: Loaded, runtime: str, precision: str, stages: Sequence[str], onnx: Path | None,
                       threads: int | None, calibration_frames: int) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The run's model in an ONNX runtime (:func:`bench.deploy.profile.deployed_runner`, as the
    profile builds it) and what the record says of it. The export is traced on the first train
    frame; int8 is calibrated on the first ``calibration_frames`` train frames (never on the val
    split it is scored on)."""
    c = loaded.cfg
    train_ds = engine.build_dataset(c.dataset, c.dataset.train_split, c.model.point_cloud_range, train=False)
    if calibration_frames < 1 or len(train_ds) == 0:
        raise ValueError(f"runtime={runtime}: needs calibration_frames >= 1 (got {calibration_frames}) and a "
                         f"non-empty train split ({len(train_ds)} frames) to trace the export on")
    clouds = [train_ds[i].points for i in range(min(calibration_frames, len(train_ds)))]
    predictor = deployed_runner(loaded.model, runtime, clouds[0], precision=precision, onnx=onnx, threads=threads,
                                bf16_stages=stages, calibration=clouds)
    info = {"onnx": str(onnx) if onnx else "exported at evaluation, traced on the first train frame",
            "stage_precision": dict(predictor.stage_precision),
            "calibration": {"split": str(c.dataset.train_split), "frames": len(clouds)} if precision == "int8" else None}
    return predictor, info


def evaluate_checkpoint(checkpoint: str | Path, precision: str = "fp32", out_dir: str | Path | None = None,
                        max_frames: int | None = None, device: str = "cpu",
                        bf16_stages: Sequence[str] | None = None, runtime: str = "torch",
                        onnx: str | Path | None = None, threads: int | None = None,
                        calibration_frames: int = 8, num_rois: int | None = None,
                        dataset_root: str | Path | None = None) -> dict[str, Any]:
    """Evaluate a trained checkpoint on its run's val split; writes and returns ``eval.json``.

    The run's own ``eval`` settings apply (so torch fp32 reproduces its AP), with ``precision``
    and ``max_frames`` when given. ``runtime``: ``torch`` (fp32: the model itself; bf16:
    models.inference's fast path), or ``onnxruntime`` / ``openvino``: the network runs in that
    runtime as the profile runs it (fp32 / int8 / bf16 where supported, ``bench.deploy.runtimes``;
    voxelizer and post-processing stay in torch), from the graphs of ``onnx`` (a ``bench.export``
    output of this checkpoint) or exported now. ``threads``: the runtime's threads (default torch's).
    ``num_rois``: a two-stage detector refines only its first K RoIs (the AP-at-K-RoIs study).
    ``dataset_root``: score the run's val split as read from this KITTI root instead of the run's
    (e.g. the same frames regenerated with another point order); it is read as it is (never
    generated) and must hold the run's val split file.
    """
    check_choice(runtime, precision)
    if runtime != "torch" and engine.resolve_device(device) != "cpu":
        raise ValueError(f"runtime={runtime} runs on the CPU here; use device=cpu (got device={device})")
    loaded = load(checkpoint, device)
    cfg = loaded.cfg
    if dataset_root is not None:
        root = Path(dataset_root)
        if not root.is_dir():
            raise FileNotFoundError(f"dataset_root={dataset_root}: no such folder")
        cfg.dataset.root, cfg.dataset.cache_root, cfg.dataset.generate = str(root), str(root), None
    if num_rois is not None:
        limit_rois(loaded.model, num_rois, str(cfg.model.name))
    stages = list(bf16_stages or DEFAULT_BF16_STAGES)
    cfg.eval.precision, cfg.eval.bf16_stages, cfg.train.progress = precision, stages, False
    if max_frames is not None:
        cfg.eval.max_frames = max_frames
    predictor, deployed = None, None
    if runtime != "torch":
        predictor, deployed = _runtime_predictor(loaded, runtime, precision, stages,
                                                 Path(onnx) if onnx else None, threads, calibration_frames)
    out = Path(out_dir) if out_dir is not None else loaded.run_dir / eval_dir_name(runtime, precision, num_rois)
    report = evaluate(loaded.model, loaded.val_dataset(), cfg, out, device, predictor=predictor)
    record = {"checkpoint": loaded.checkpoint, "run_dir": str(loaded.run_dir), "model": cfg.model.name,
              "dataset": cfg.dataset.name, "runtime": runtime, "precision": precision,
              "bf16_stages": stages if precision == "bf16" else None, "deployed": deployed, "num_rois": num_rois,
              "dataset_root": str(cfg.dataset.root),
              "device": engine.resolve_device(device),
              "ap": report.ap, "recall": report.recall, "val_frames": report.val_frames, "memory": report.memory,
              "speed": report.speed, "artifacts": report.artifacts, "skipped_frames": report.skipped_frames}
    atomic_write_json(out / "eval.json", record)
    return record


def profile(cfg: Config = (), out_dir: str | Path | None = None) -> dict[str, Any]:
    """Memory and speed of a detector, as ``python -m bench.profile``: ``mode=infer`` writes
    ``profile.json``, ``mode=train`` (training throughput, :mod:`bench.loop.train_speed`)
    ``train_speed.json``, into ``out_dir`` (default ``<results_dir>/profile/<run_name>``)."""
    cfg, _ = _config(cfg, "profile")
    out = Path(out_dir) if out_dir is not None else Path(cfg.results_dir) / "profile" / str(cfg.run_name)
    if cfg.mode == "train":
        return profile_train(cfg, out)
    if cfg.mode != "infer":
        raise ValueError(f"mode={cfg.mode!r}: valid choices are infer, train")
    return profile_detector(cfg, out)
