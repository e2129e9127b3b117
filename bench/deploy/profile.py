"""Building a runtime's predictor of a detector and describing it: what ``bench.profile
runtime=...`` times and what ``bench.eval checkpoint=... runtime=...`` predicts the val split with.

Kept apart from :mod:`bench.profile` so that the torch-only path imports nothing of ONNX.
"""
from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from hydra.utils import to_absolute_path
from omegaconf import DictConfig
from torch import nn

from bench.deploy.export import export_detector
from bench.deploy.runtimes import (
    RuntimeDetector,
    build_runner,
    openvino_device_name,
    runtime_version,
)


def deployed_runner(model: nn.Module, runtime: str, example: torch.Tensor, precision: str = "fp32",
                    onnx: Path | None = None, threads: int | None = None,
                    bf16_stages: Sequence[str] | None = None,
                    calibration: Sequence[torch.Tensor] = ()) -> nn.Module:
    """The runner of ``model`` in ``runtime`` (:func:`bench.deploy.runtimes.build_runner`).

    For the ONNX runtimes: the graphs of ``onnx`` (a ``python -m bench.export`` output, checked
    against ``model``'s weights on ``example`` at fp32) or, when None, an export made now into a
    temporary folder, traced on ``example`` (N, 4), and removed once the runtime has loaded it
    (tens of MB that a results folder should not keep). ``calibration``: the clouds int8 is
    calibrated on (default ``[example]``).
    """
    def build(path: Path | None) -> nn.Module:
        return build_runner(model, runtime, precision=precision, onnx_path=path, threads=threads,
                            bf16_stages=list(bf16_stages) if bf16_stages else None,
                            calibration=list(calibration) or [example])

    if runtime == "torch":
        return build(None)
    if onnx is not None:
        if not onnx.is_file():
            raise FileNotFoundError(f"onnx={onnx}: the file does not exist (python -m bench.export writes it)")
        runner = build(onnx)
        diff = head_difference(runner, model, example)
        if precision == "fp32" and diff > WEIGHTS_TOLERANCE:
            raise ValueError(f"onnx={onnx}: its head maps differ from this model's by {diff:.3g} on the first frame "
                             f"(> {WEIGHTS_TOLERANCE}); was it exported from other weights? Give the same "
                             f"checkpoint= to bench.export and to this command")
        return runner
    with tempfile.TemporaryDirectory(prefix="bench_export_") as tmp:
        path = Path(tmp) / f"{type(model).__name__}.onnx"
        export_detector(model.eval(), example, path)
        return build(path)


def runtime_runner(cfg: DictConfig, runtime: str, model: nn.Module, example: torch.Tensor,
                   out_dir: Path, calibration: list[torch.Tensor] | None = None) -> nn.Module:
    """:func:`deployed_runner` under the profile's config (``precision``, ``threads``,
    ``bf16_stages``, ``onnx``: a path relative to where the command was started)."""
    onnx = cfg.get("onnx")
    return deployed_runner(model, runtime, example, precision=str(cfg.precision),
                           onnx=Path(to_absolute_path(str(onnx))) if onnx else None,
                           threads=int(cfg.threads) if cfg.threads else None, bf16_stages=list(cfg.bf16_stages),
                           calibration=calibration or [example])


WEIGHTS_TOLERANCE = 1e-3   # fp32 graphs reproduce torch within 1e-4 (tests/test_deploy.py); far above: other weights


def head_difference(runner: nn.Module, model: nn.Module, points: torch.Tensor) -> float:
    """Largest |runner - model| over the head maps of one frame (N, 4)."""
    with torch.no_grad():
        a, b = runner([points]), model([points])
    return max(float((x - y).abs().max()) for x, y in zip(a, b) if x is not None and x.numel())


def runtime_block(runtime: str, runner: nn.Module) -> dict[str, Any]:
    """Keys the speed block gains: the runtime, its version, what ran outside it and, for
    OpenVINO, the device name its CPU plugin reports."""
    block: dict[str, Any] = {"runtime": runtime, "runtime_version": runtime_version(runtime)}
    if isinstance(runner, RuntimeDetector):
        block["runtime_threads"] = runner.threads
        block["outside_runtime"] = sorted(runner.manifest["torch_stages"])
        if runtime == "openvino":
            block["runtime_device"] = openvino_device_name()
    return block
