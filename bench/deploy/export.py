"""ONNX export of a detector's network, as the graphs a deployment runtime runs.

What exports (batch 1; the number of pillars / voxels ``V`` is a dynamic axis):

* ``encoder`` (pillar detectors: PointPillars, Pillar-Bin): ``features (V, P, C), num_points (V,),
  coords (V, 4)`` -> ``bev (1, C_enc, ny, nx)``: the pillar feature net (the same
  ``PillarEncoder.pillar_features`` the torch model runs, real-points path included: NonZero,
  Gather, ScatterElements-max) and the scatter to the BEV canvas, written straight into NCHW
  (:func:`scatter_nchw`) so the graph has no transpose of the 14M-value canvas;
* ``backbone``: ``bev`` -> ``features (1, C_bb, H, W)`` (the RPN);
* ``head``: ``features`` -> the head's maps, one graph output per non-empty field of its output
  NamedTuple (``cls, box, dir`` / ``heatmap, center, ...`` / the bin head's maps);
* ``network``: everything above in one graph (voxels -> head maps; for spconv detectors
  BEV -> head maps), the file a user deploys (``out=model.onnx``).

What does not export, and runs in torch in every runtime's pipeline (so all runtimes share it):

* the voxelizer: its output size is data-dependent Python ints (voxel count, per-frame cap) and
  large 3D grids sort keys with numpy (``stable_argsort``);
* spconv's sparse middle (SECOND-lite, CenterPoint): ``SubMConv3d`` / ``SparseConv3d`` are
  custom C++ kernels with rule generation (hash tables over active sites) and have no ONNX
  symbolic; the dense part after it (RPN + head) exports;
* a two-stage detector's second stage (PV-RCNN++: keypoint sampling, VectorPool, RoI-grid
  pooling, the RoI head): the graphs end at the first stage's proposal maps, and
  :mod:`bench.deploy.runtimes` refuses to run such a detector in ONNX Runtime or OpenVINO;
* post-processing (top-K decode, NMS, the detection cap): data-dependent loops over score
  thresholds and rotated-IoU NMS; it is a few ms of the frame and stays in torch.

Export uses torch's TorchScript-based exporter (``dynamo=False``, deprecated since torch 2.9 but
present in 2.13): torch's default ``torch.export``-based exporter needs the ``onnxscript``
package, which the project does not install.
"""
from __future__ import annotations

import json
import logging
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from bench.io_atomic import atomic_path, atomic_write_json
from models.encoders.pillar import PillarEncoder
from models.types import Voxels

log = logging.getLogger(__name__)

OPSET = 17
VOXEL_INPUTS = ("features", "num_points", "coords")
NOT_EXPORTED = {
    "voxelize": "data-dependent output sizes (voxel count, per-frame cap) and a numpy radix sort for 3D "
                "grids; runs in torch before the graphs",
    "postprocess": "top-K decode and rotated-IoU NMS with data-dependent sizes; runs in torch after the graphs",
}
SECOND_STAGE_REASON = ("the second stage (sectorized farthest-point keypoint sampling, VectorPool and RoI-grid "
                       "pooling, whose neighbour counts are data-dependent, and the RoI head on the kept RoIs); "
                       "the graphs hold the first stage only (its proposal maps)")
SPCONV_REASON = ("spconv's sparse convolutions (SubMConv3d / SparseConv3d) are custom C++ kernels with "
                 "hash-table rule generation and no ONNX symbolic; the encoder runs in torch (spconv)")


def scatter_nchw(features: Tensor, coords: Tensor, ny: int, nx: int) -> Tensor:
    """Pillar features (V, C) at coords (V, 4) (batch 0, z, y, x) -> (1, C, ny, nx), zeros elsewhere.

    One ScatterElements over the flat NCHW canvas (index ``c * ny * nx + y * nx + x``); equal to
    :func:`models.encoders.pillar.scatter_to_bev` at batch 1.
    """
    c = features.shape[1]
    cell = coords[:, 2] * nx + coords[:, 3]                                            # (V,)
    index = cell[:, None] + torch.arange(c, device=features.device)[None, :] * (ny * nx)  # (V, C)
    canvas = features.new_zeros((c * ny * nx,))
    canvas = canvas.scatter(0, index.reshape(-1), features.reshape(-1))
    return canvas.view(1, c, ny, nx)


class PillarEncoderGraph(nn.Module):
    """``PillarEncoder`` as an exportable graph: (features, num_points, coords) -> (1, C, ny, nx)."""

    def __init__(self, encoder: PillarEncoder) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, features: Tensor, num_points: Tensor, coords: Tensor) -> Tensor:
        e = self.encoder
        voxels = Voxels(features, num_points, coords, 1, (1, e.ny, e.nx))
        return scatter_nchw(e.pillar_features(voxels), coords, e.ny, e.nx)


class HeadSignature(NamedTuple):
    """How a head's output NamedTuple maps to graph outputs.

    output_type: the NamedTuple class; exported: fields that are graph outputs, in order;
    torch_side: the other fields and what they are (None, or the channel count 0 of an empty map,
    rebuilt without the graph).
    """

    output_type: type
    exported: tuple[str, ...]
    torch_side: dict[str, int | None]

    def rebuild(self, outputs: Sequence[Tensor]) -> Any:
        """Graph outputs (in ``exported`` order) -> the head's NamedTuple."""
        values = dict(zip(self.exported, outputs))
        like = outputs[0]
        for name, channels in self.torch_side.items():
            values[name] = None if channels is None else like.new_zeros((like.shape[0], channels, *like.shape[2:]))
        return self.output_type(**values)


def head_signature(detector: nn.Module) -> HeadSignature:
    """The :class:`HeadSignature` of ``detector.head``, from one forward on a zero feature map."""
    g = detector.grid
    with torch.no_grad():
        out = detector.head.eval()(torch.zeros(1, detector.backbone.out_channels, g.height, g.width))
    if not hasattr(out, "_fields"):
        raise TypeError(f"{type(detector.head).__name__} returns {type(out).__name__}; export expects a NamedTuple")
    exported, side = [], {}
    for name in out._fields:
        v = getattr(out, name)
        if v is None:
            side[name] = None
        elif v.numel() == 0:
            side[name] = int(v.shape[1])
        else:
            exported.append(name)
    return HeadSignature(type(out), tuple(exported), side)


class HeadGraph(nn.Module):
    """A head as an exportable graph: features -> one tensor per exported field."""

    def __init__(self, head: nn.Module, signature: HeadSignature) -> None:
        super().__init__()
        self.head, self.fields = head, signature.exported

    def forward(self, features: Tensor) -> tuple[Tensor, ...]:
        out = self.head(features)
        return tuple(getattr(out, f) for f in self.fields)


class NetworkGraph(nn.Module):
    """Encoder (when exportable) -> backbone -> head in one graph."""

    def __init__(self, encoder: nn.Module | None, backbone: nn.Module, head: HeadGraph) -> None:
        super().__init__()
        self.encoder, self.backbone, self.head = encoder, backbone, head

    def forward(self, *inputs: Tensor) -> tuple[Tensor, ...]:
        x = self.encoder(*inputs) if self.encoder is not None else inputs[0]
        return self.head(self.backbone(x))


def encoder_exports(detector: nn.Module) -> bool:
    """True when the detector's encoder exports (pillar encoders); False for spconv middles."""
    return isinstance(detector.encoder, PillarEncoder)


def has_second_stage(detector: nn.Module) -> bool:
    """True for two-stage detectors (PV-RCNN++): their exported graphs end at the proposals."""
    return callable(getattr(detector, "second_stage", None))


def example_inputs(detector: nn.Module, points: Tensor) -> dict[str, tuple[Tensor, ...]]:
    """Each stage graph's example inputs on ``points`` (N, 4), from the torch stages themselves."""
    with torch.no_grad():
        voxels = detector.voxelizer([points])
        bev = detector.encoder(voxels).contiguous()
        feats = detector.backbone(bev).contiguous()
    return {"encoder": (voxels.features, voxels.num_points, voxels.coords), "backbone": (bev,), "head": (feats,)}


def _export(module: nn.Module, args: tuple[Tensor, ...], path: Path, input_names: Sequence[str],
            output_names: Sequence[str], dynamic_voxels: bool, opset: int) -> None:
    axes = {n: {0: "V"} for n in VOXEL_INPUTS} if dynamic_voxels else None
    with atomic_path(path) as tmp, torch.no_grad(), warnings.catch_warnings():
        # The legacy exporter's deprecation and tracer notes (len() of the voxel count, which the
        # dynamic axis covers) are not the user's to act on.
        warnings.simplefilter("ignore")
        torch.onnx.export(module.eval(), args, str(tmp), dynamo=False, opset_version=opset,
                          input_names=list(input_names), output_names=list(output_names), dynamic_axes=axes,
                          do_constant_folding=True)


def export_detector(detector: nn.Module, points: Tensor, out: str | Path, stages: bool = True,
                    opset: int = OPSET) -> dict[str, Any]:
    """Export ``detector`` (eval mode; copied state is not changed) traced on ``points`` (N, 4).

    Writes ``out`` (the network graph), with ``stages`` also ``<stem>.encoder.onnx`` (pillar
    detectors), ``<stem>.backbone.onnx`` and ``<stem>.head.onnx``, and ``<stem>.json``, the
    manifest returned here: graphs with their input / output names, what runs in torch and why.
    """
    out = Path(out)
    if out.suffix != ".onnx":
        raise ValueError(f"out={out}: the exported file must end in .onnx")
    detector = detector.eval()
    sig = head_signature(detector)
    inputs = example_inputs(detector, points)
    if len(inputs["encoder"][0]) == 0:
        raise ValueError("export needs a cloud with points inside the detector's range (its voxels trace the graph)")
    pillar = encoder_exports(detector)
    enc = PillarEncoderGraph(detector.encoder) if pillar else None
    head = HeadGraph(detector.head, sig)
    in_net = VOXEL_INPUTS if pillar else ("bev",)
    graphs: dict[str, dict[str, Any]] = {}

    def add(stage: str, module: nn.Module, args: tuple[Tensor, ...], path: Path, names_in: Sequence[str],
            names_out: Sequence[str], dynamic: bool) -> None:
        _export(module, args, path, names_in, names_out, dynamic, opset)
        graphs[stage] = {"file": path.name, "inputs": list(names_in), "outputs": list(names_out),
                         "dynamic_axes": {n: {"0": "V"} for n in VOXEL_INPUTS} if dynamic else {}}

    add("network", NetworkGraph(enc, detector.backbone, head), inputs["encoder"] if pillar else inputs["backbone"],
        out, in_net, sig.exported, pillar)
    if stages:
        stem = out.with_suffix("")
        if pillar:
            add("encoder", enc, inputs["encoder"], Path(f"{stem}.encoder.onnx"), VOXEL_INPUTS, ("bev",), True)
        add("backbone", detector.backbone, inputs["backbone"], Path(f"{stem}.backbone.onnx"), ("bev",),
            ("features",), False)
        add("head", head, inputs["head"], Path(f"{stem}.head.onnx"), ("features",), sig.exported, False)
    torch_stages = {**NOT_EXPORTED, **({} if pillar else {"encode": SPCONV_REASON}),
                    **({"second_stage": SECOND_STAGE_REASON} if has_second_stage(detector) else {})}
    manifest = {"model": getattr(detector, "name", type(detector).__name__), "opset": opset, "batch_size": 1,
                "graphs": graphs, "head": {"output_type": sig.output_type.__name__, "exported": list(sig.exported),
                                           "torch_side": sig.torch_side},
                "torch_stages": torch_stages}
    atomic_write_json(out.with_suffix(".json"), manifest)
    return manifest


def load_manifest(path: str | Path) -> dict[str, Any]:
    """The manifest beside an exported ``.onnx`` (``<stem>.json``); errors name the file."""
    p = Path(path)
    m = p if p.suffix == ".json" else p.with_suffix(".json")
    if not m.is_file():
        raise FileNotFoundError(f"{m}: no export manifest (python -m bench.export writes it beside the .onnx)")
    manifest = json.loads(m.read_text())
    for stage, g in manifest.get("graphs", {}).items():
        if not (m.parent / g["file"]).is_file():
            raise FileNotFoundError(f"{m}: graph '{stage}' names {g['file']}, which is not in {m.parent}")
    return manifest


def torch_reference(detector: nn.Module, inputs: dict[str, tuple[Tensor, ...]]) -> dict[str, dict[str, Tensor]]:
    """The torch outputs each graph must reproduce, by graph and output name, from one
    :func:`example_inputs` (reused, not recomputed: spconv's CPU kernels are not bitwise
    deterministic from run to run, so a second encoder pass would feed a slightly different map)."""
    sig = head_signature(detector)
    with torch.no_grad():
        head = HeadGraph(detector.head, sig)(inputs["head"][0])
    heads = dict(zip(sig.exported, head))
    return {"network": heads, "encoder": {"bev": inputs["backbone"][0]}, "backbone": {"features": inputs["head"][0]},
            "head": heads}
