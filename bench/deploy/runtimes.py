"""Deployment runtimes behind one interface, for ``python -m bench.profile runtime=...`` and
``python -m bench.eval checkpoint=... runtime=...``.

``build_runner(detector, runtime, precision, graphs, threads)`` returns what
:func:`bench.loop.timing.measure_speed` times, with the stage methods it reads (``voxelize``,
``encode``, ``backbone``, ``head``; ``detector`` the torch model for decode / post-processing):

* ``torch``: :class:`models.inference.InferenceDetector` (BN folded, channels-last, bf16 autocast);
* ``onnxruntime``: the graphs of :func:`bench.deploy.export.export_detector` in ONNX Runtime's CPU
  execution provider (all graph optimisations, ``threads`` intra-op threads);
* ``openvino``: the same ONNX graphs compiled by OpenVINO's CPU plugin (latency hint, ``threads``
  inference threads). Its default precision on a CPU with AMX / AVX512-BF16 is bf16, so fp32 is
  asked for explicitly (``INFERENCE_PRECISION_HINT=f32``), or the fp32 row would be a bf16 one.

End to end (``predict``) runs the one-graph ``network`` export; the stage methods run the stage
graphs, so the stage breakdown adds two graph boundaries the end-to-end time does not have.
The voxelizer and post-processing (and spconv middles) run in torch for every runtime
(:data:`bench.deploy.export.NOT_EXPORTED`).

Precisions: ``fp32`` everywhere; ``bf16`` in torch (autocast of ``bf16_stages``) and OpenVINO
(``INFERENCE_PRECISION_HINT=bf16`` for the stage graphs in ``bf16_stages``, default the backbone
as torch's, the others compiled f32: a bf16 pillar net rounds raw coordinates, see
``models/inference.py``); ``int8`` in ONNX Runtime (the backbone graph quantised statically,
calibrated on the ``calibration`` clouds, :mod:`bench.deploy.quantize`). ONNX Runtime's CPU
provider has no bf16 convolution kernels and OpenVINO's int8 needs NNCF: those combinations
raise :class:`UnsupportedPrecision` naming them.
"""
from __future__ import annotations

import importlib.util
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from bench.deploy.export import (
    SECOND_STAGE_REASON,
    VOXEL_INPUTS,
    encoder_exports,
    example_inputs,
    has_second_stage,
    head_signature,
    load_manifest,
    torch_reference,
)
from bench.deploy.quantize import quantize_graph
from models.inference import DEFAULT_BF16_STAGES, InferenceDetector
from models.types import FramePredictions, Voxels

RUNTIMES = ("torch", "onnxruntime", "openvino")
PRECISIONS = {"torch": ("fp32", "bf16"), "onnxruntime": ("fp32", "int8"), "openvino": ("fp32", "bf16")}
INT8_STAGES = ("backbone",)   # bench.deploy.quantize: only the backbone is quantised
EXTRAS = {"onnxruntime": "onnx", "openvino": "openvino"}

Graph = Callable[[dict[str, np.ndarray]], list[np.ndarray]]


class UnsupportedPrecision(ValueError):
    """A runtime / precision pair this harness does not run (the message says why)."""


def check_choice(runtime: str, precision: str) -> None:
    """Raise ``ValueError`` naming the valid choices for an unknown runtime or an unsupported precision."""
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime={runtime!r}: valid choices are {', '.join(RUNTIMES)}")
    if precision not in PRECISIONS[runtime]:
        why = {"onnxruntime": "ONNX Runtime's CPU provider has no bf16 conv kernels",
               "openvino": "int8 needs NNCF post-training quantisation, not made here",
               "torch": "int8 is made for onnxruntime only"}[runtime]
        raise UnsupportedPrecision(f"precision={precision!r} with runtime={runtime}: supported here are "
                                   f"{', '.join(PRECISIONS[runtime])} ({why})")


def _import(runtime: str) -> Any:
    try:
        if runtime == "onnxruntime":
            import onnxruntime
            return onnxruntime
        import openvino
        return openvino
    except ImportError as err:
        raise ImportError(f"runtime={runtime} needs the '{runtime}' package: pip install "
                          f"'lidar-bench[{EXTRAS[runtime]}]' ({err})") from None


def onnxruntime_graph(path: Path, threads: int) -> Graph:
    """An ONNX Runtime CPU session of ``path`` as ``feeds -> outputs``."""
    ort = _import("onnxruntime")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3     # the dynamic pillar axis makes ORT warn about declared shapes
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    return lambda feeds: sess.run(None, feeds)


def openvino_graph(path: Path, threads: int, precision: str) -> Graph:
    """An OpenVINO CPU compilation of ``path`` as ``feeds -> outputs`` (outputs share OpenVINO's
    buffers until that graph's next call, which saves copying the 80 MB backbone map)."""
    ov = _import("openvino")
    core = ov.Core()
    compiled = core.compile_model(str(path), "CPU", {
        "INFERENCE_PRECISION_HINT": {"fp32": "f32", "bf16": "bf16"}[precision],
        "PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": threads})
    if precision == "bf16" and compiled.get_property("INFERENCE_PRECISION_HINT") != ov.Type.bf16:
        # A CPU without AVX512-BF16 / AMX compiles the bf16 hint as f32, silently: a "bf16" row
        # would be an fp32 one.
        raise UnsupportedPrecision(
            f"precision=bf16 with runtime=openvino: this CPU ({core.get_property('CPU', 'FULL_DEVICE_NAME')}, "
            f"capabilities {core.get_property('CPU', 'OPTIMIZATION_CAPABILITIES')}) has no bf16; OpenVINO compiled "
            f"{path.name} as {compiled.get_property('INFERENCE_PRECISION_HINT')} instead")
    request = compiled.create_infer_request()
    outputs = list(compiled.outputs)

    def run(feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        res = request.infer(feeds, share_inputs=True, share_outputs=True)
        return [res[o] for o in outputs]
    return run


def openvino_device_name() -> str:
    """OpenVINO's name of its CPU device."""
    return str(_import("openvino").Core().get_property("CPU", "FULL_DEVICE_NAME"))


class RuntimeDetector(nn.Module):
    """A detector whose network runs in an ONNX runtime; voxelizer, spconv encoder (if any) and
    post-processing stay in torch. Call -> raw head output (the torch head's NamedTuple)."""

    def __init__(self, detector: nn.Module, runtime: str, onnx_path: str | Path, precision: str = "fp32",
                 threads: int | None = None, bf16_stages: Sequence[str] = ("backbone",),
                 calibration: Sequence[Tensor] = ()) -> None:
        super().__init__()
        check_choice(runtime, precision)
        if runtime == "torch":
            raise ValueError("RuntimeDetector runs exported graphs; runtime=torch is models.inference.InferenceDetector")
        if has_second_stage(detector):   # its graphs end at the proposals: their boxes are not its detections
            raise ValueError(f"runtime={runtime}: {getattr(detector, 'name', type(detector).__name__)} is a two-stage "
                             f"detector; not exported is {SECOND_STAGE_REASON}; use runtime=torch")
        self.detector = detector.eval()
        self.runtime, self.precision = runtime, precision
        self.threads = int(threads or torch.get_num_threads())
        path = Path(onnx_path)
        self.manifest = load_manifest(path)
        self.signature = head_signature(self.detector)
        if list(self.signature.exported) != self.manifest["head"]["exported"]:
            raise ValueError(f"{path}: exported head outputs {self.manifest['head']['exported']} do not match this "
                             f"detector's {list(self.signature.exported)} (exported from another model?)")
        stages = [st for st in self.manifest["graphs"] if st != "network"]
        low = INT8_STAGES if precision == "int8" else bf16_stages
        self.stage_precision = {st: precision if precision == "fp32" or st in low else "fp32" for st in stages}
        self._calibration = list(calibration)
        # One precision for every stage: the one-graph network runs end to end; mixed (bf16 in
        # some stages only, as torch's bf16_stages) chains the stage graphs.
        self.use_network = len(set(self.stage_precision.values())) == 1
        self.graphs = {st: self._load(path.parent / g["file"], self.stage_precision.get(st, precision))
                       for st, g in self.manifest["graphs"].items() if st != "network" or self.use_network}
        self.encoder_in_graph = "encoder" in self.graphs
        g = self.detector.encoder.grid
        self._bev_shape = (1, self.detector.encoder.out_channels, g.height, g.width)

    def _load(self, path: Path, precision: str) -> Graph:
        if self.runtime == "onnxruntime" and precision == "int8":
            return self._int8_backbone(path)
        if self.runtime == "onnxruntime":
            return onnxruntime_graph(path, self.threads)
        return openvino_graph(path, self.threads, precision)

    def _int8_backbone(self, path: Path) -> Graph:
        """The backbone graph quantised on the BEV maps of the calibration clouds (torch encoder)."""
        if not self._calibration:
            raise ValueError("precision=int8 needs calibration clouds (the profile passes its frames)")
        with torch.no_grad():
            feeds = [{"bev": self.detector.encoder(self.detector.voxelizer([c])).contiguous().numpy()}
                     for c in self._calibration]
        with tempfile.TemporaryDirectory(prefix="bench_int8_") as tmp:
            return onnxruntime_graph(quantize_graph(path, Path(tmp) / "backbone.int8.onnx", feeds), self.threads)

    @staticmethod
    def _voxel_feeds(voxels: Voxels) -> dict[str, np.ndarray]:
        if voxels.batch_size != 1:
            raise ValueError(f"exported graphs run batch 1; got {voxels.batch_size} clouds")
        return dict(zip(VOXEL_INPUTS, (voxels.features.float().numpy(), voxels.num_points.numpy(),
                                       voxels.coords.numpy())))

    @torch.inference_mode()
    def voxelize(self, points: Sequence[Tensor]) -> Voxels:
        return self.detector.voxelizer(points)

    @torch.inference_mode()
    def encode(self, voxels: Voxels) -> Tensor:
        """Voxels -> (1, C, ny, nx) BEV: the encoder graph, or torch (spconv) when it did not export."""
        if not self.encoder_in_graph:
            return self.detector.encoder(voxels).contiguous()
        if len(voxels.coords) == 0:                     # an empty frame: nothing to scatter
            return torch.zeros(self._bev_shape)
        return torch.from_numpy(self.graphs["encoder"](self._voxel_feeds(voxels))[0])

    @torch.inference_mode()
    def backbone(self, bev: Tensor) -> Tensor:
        return torch.from_numpy(self.graphs["backbone"]({"bev": bev.float().contiguous().numpy()})[0])

    @torch.inference_mode()
    def head(self, features: Tensor) -> Any:
        outs = self.graphs["head"]({"features": features.contiguous().numpy()})
        return self.signature.rebuild([torch.from_numpy(np.asarray(o)) for o in outs])

    @torch.inference_mode()
    def forward(self, points: Sequence[Tensor]) -> Any:
        """End to end through the one-graph ``network`` export (the stage graphs when their
        precisions differ)."""
        voxels = self.voxelize(points)
        if not self.use_network:
            return self.head(self.backbone(self.encode(voxels)))
        if not self.encoder_in_graph:
            feeds = {"bev": self.encode(voxels).numpy()}
        elif len(voxels.coords) == 0:
            feeds = None
        else:
            feeds = self._voxel_feeds(voxels)
        if feeds is None:
            return self.head(self.backbone(torch.zeros(self._bev_shape)))
        return self.signature.rebuild([torch.from_numpy(np.asarray(o)) for o in self.graphs["network"](feeds)])

    @torch.inference_mode()
    def predict(self, points: Sequence[Tensor]) -> list[FramePredictions]:
        """Detections of each cloud (N_i, 4); the graphs run batch 1, so a batch (an evaluation's
        val loader) is run a cloud at a time."""
        det = self.detector
        return [p for cloud in points
                for p in det.postprocess(det.head.decode(self([cloud]), det.postprocess.pre_nms_top_k))]


def build_runner(detector: nn.Module, runtime: str, precision: str = "fp32", onnx_path: str | Path | None = None,
                 bf16_stages: Sequence[str] | None = None, threads: int | None = None,
                 calibration: Sequence[Tensor] = ()) -> nn.Module:
    """The object the profile times for ``runtime`` (see the module doc); ``onnx_path`` is an
    export of ``detector`` (:func:`bench.deploy.export.export_detector`) for the ONNX runtimes."""
    check_choice(runtime, precision)
    if runtime == "torch":
        return InferenceDetector(detector, precision=precision, bf16_stages=tuple(bf16_stages or DEFAULT_BF16_STAGES))
    if onnx_path is None:
        raise ValueError(f"runtime={runtime} needs an ONNX export of the detector (onnx_path)")
    return RuntimeDetector(detector, runtime, onnx_path, precision=precision, threads=threads,
                           bf16_stages=tuple(bf16_stages or ("backbone",)), calibration=calibration)


def resolve_runtime(runtime: str, device: str, detector: nn.Module | None = None) -> str:
    """``auto`` -> the profile's default deploy path, the fastest at fp32 in
    ``results/runtimes/README.md`` on the development CPU: OpenVINO for detectors whose encoder
    exports (pillar detectors: 0.64-0.71x the torch fast path's latency) when it is installed and
    the device is the CPU; torch's fast path otherwise - spconv detectors included, where only the
    dense part runs in OpenVINO and it was not faster (1.06x, 1.24x in two runs)."""
    if runtime != "auto":
        return runtime

    pillar = detector is None or encoder_exports(detector)
    return "openvino" if device == "cpu" and pillar and importlib.util.find_spec("openvino") is not None else "torch"


def runtime_version(runtime: str) -> str:
    """The runtime package's version string."""
    if runtime == "torch":
        return torch.__version__
    return str(_import(runtime).__version__)


def compare_with_onnxruntime(detector: nn.Module, onnx_path: str | Path, points: Tensor,
                             return_reference: bool = False) -> Any:
    """Run every exported graph in ONNX Runtime on ``points``; max |graph - torch| per graph output
    (``{graph: {output: diff}}``), with ``return_reference`` also the torch outputs compared."""
    path = Path(onnx_path)
    manifest = load_manifest(path)
    inputs = example_inputs(detector, points)
    ref = torch_reference(detector, inputs)
    feeds = {"features": inputs["encoder"][0], "num_points": inputs["encoder"][1], "coords": inputs["encoder"][2],
             "bev": inputs["backbone"][0]}
    diffs: dict[str, dict[str, float]] = {}
    for stage, g in manifest["graphs"].items():
        run = onnxruntime_graph(path.parent / g["file"], threads=torch.get_num_threads())
        src = {"backbone": {"bev": inputs["backbone"][0]}, "head": {"features": inputs["head"][0]}}.get(stage, feeds)
        outs = run({n: src[n].numpy() for n in g["inputs"]})
        diffs[stage] = {n: float(np.abs(o - ref[stage][n].numpy()).max()) for n, o in zip(g["outputs"], outs)}
    return (diffs, ref) if return_reference else diffs
