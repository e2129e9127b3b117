"""OpenPCDet PointPillars checkpoint -> :class:`models.detector.Detector`.

OpenPCDet checkpoints (``tools/train.py``) are ``{'model_state': state_dict, 'optimizer_state':
..., 'epoch': ..., 'it': ..., 'version': ...}``. Its PointPillars module names map to ours by
prefix (the modules below the prefix are laid out as OpenPCDet lays them out):

    vfe.pfn_layers.*        -> encoder.pfn_layers.*   (PillarVFE -> PillarEncoder)
    backbone_2d.blocks.*    -> backbone.blocks.*      (BaseBEVBackbone -> RPN)
    backbone_2d.deblocks.*  -> backbone.deblocks.*
    dense_head.conv_cls.*   -> head.conv_cls.*        (AnchorHeadSingle -> AnchorHead)
    dense_head.conv_box.*   -> head.conv_box.*
    dense_head.conv_dir_cls.* -> head.conv_dir_cls.*

``global_step`` (a training counter OpenPCDet registers as a buffer) carries no weights and is
dropped. Any other key that does not map, and any of our keys left without a value, is an error
that lists them.
"""
from __future__ import annotations

import os
from typing import Any, Mapping

import torch
from torch import Tensor, nn

from models.build import build_detector, compose_model
from models.detector import Detector

PREFIX_MAP = (
    ("vfe.pfn_layers.", "encoder.pfn_layers."),
    ("backbone_2d.blocks.", "backbone.blocks."),
    ("backbone_2d.deblocks.", "backbone.deblocks."),
    ("dense_head.conv_cls.", "head.conv_cls."),
    ("dense_head.conv_box.", "head.conv_box."),
    ("dense_head.conv_dir_cls.", "head.conv_dir_cls."),
)
OPENPCDET_IGNORED_KEYS = frozenset({"global_step"})
"""OpenPCDet keys that hold no weights and are dropped on purpose."""


class CheckpointMismatchError(KeyError):
    """The checkpoint's keys or shapes do not match the model; the message lists them."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


def map_openpcdet_state_dict(state: Mapping[str, Tensor]) -> tuple[dict[str, Tensor], list[str]]:
    """Rename OpenPCDet keys to ours -> (mapped state dict, OpenPCDet keys that map to nothing)."""
    mapped: dict[str, Tensor] = {}
    unknown: list[str] = []
    for key, value in state.items():
        if key in OPENPCDET_IGNORED_KEYS:
            continue
        for theirs, ours in PREFIX_MAP:
            if key.startswith(theirs):
                mapped[ours + key[len(theirs):]] = value
                break
        else:
            unknown.append(key)
    return mapped, unknown


def _read_state(path_or_state: str | os.PathLike | Mapping[str, Any], weights_only: bool) -> Mapping[str, Tensor]:
    if isinstance(path_or_state, (str, os.PathLike)):
        try:
            ckpt = torch.load(path_or_state, map_location="cpu", weights_only=weights_only)
        except Exception as err:  # pickle of a non-tensor type under weights_only
            raise RuntimeError(f"{os.fspath(path_or_state)}: cannot read the checkpoint ({err}). If it comes from "
                               f"a source you trust, pass weights_only=False") from err
        where = os.fspath(path_or_state)
    else:
        ckpt, where = path_or_state, "state dict"
    state = ckpt.get("model_state", ckpt) if isinstance(ckpt, Mapping) else None
    if not isinstance(state, Mapping):
        raise CheckpointMismatchError(f"{where}: expected an OpenPCDet checkpoint {{'model_state': ...}} or a "
                                      f"state dict, got {type(ckpt).__name__}")
    return state


def check_against(model: nn.Module, mapped: Mapping[str, Tensor], unknown: list[str]) -> None:
    """Raise :class:`CheckpointMismatchError` listing the unexpected, missing and mis-shaped keys
    of a mapped OpenPCDet state dict against ``model`` (``unknown``: keys the mapping could not place)."""
    ours = model.state_dict()
    missing = sorted(k for k in ours if k not in mapped)
    unknown = list(unknown) + sorted(k for k in mapped if k not in ours)
    shapes = sorted(f"{k}: checkpoint {tuple(v.shape)} vs model {tuple(ours[k].shape)}"
                    for k, v in mapped.items() if k in ours and tuple(v.shape) != tuple(ours[k].shape))
    parts = []
    if unknown:
        parts.append(f"unexpected keys ({len(unknown)}): {', '.join(unknown)}")
    if missing:
        parts.append(f"missing keys ({len(missing)}): {', '.join(missing)}")
    if shapes:
        parts.append(f"shape mismatches ({len(shapes)}): {'; '.join(shapes)}")
    if parts:
        raise CheckpointMismatchError(f"OpenPCDet checkpoint does not match model={model.name}: " + " | ".join(parts))


def load_openpcdet(path_or_state_dict: str | os.PathLike | Mapping[str, Any], weights_only: bool = True,
                   overrides: list[str] | None = None) -> Detector:
    """Build the KITTI PointPillars (``model=pointpillars``) from an OpenPCDet checkpoint of
    ``tools/cfgs/kitti_models/pointpillar.yaml``, in eval mode.

    Args:
        path_or_state_dict: a checkpoint file, the dict ``torch.load`` gives, or its ``model_state``.
        weights_only: passed to ``torch.load`` (keep True unless you trust the file).
        overrides: Hydra overrides of the model config (e.g. ``["model.class_names=[Car]"]``).
    Raises:
        CheckpointMismatchError: listing unexpected, missing and mis-shaped keys.
    """
    state = _read_state(path_or_state_dict, weights_only)
    model = build_detector(compose_model("pointpillars", overrides))
    mapped, unknown = map_openpcdet_state_dict(state)
    check_against(model, mapped, unknown)
    model.load_state_dict(mapped, strict=True)
    return model.eval()


@torch.no_grad()
def openpcdet_head_maps(model: Detector, points: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
    """Raw anchor-head maps for one cloud (N, 4), in OpenPCDet's layout (its ``forward_ret_dict``):

    * class logits (1, H, W, A * C), channel ``a * C + c`` = class c of anchor a;
    * box residuals (1, H, W, A * 7) (x, y, z, l, w, h, yaw codes of ResidualCoder);
    * direction logits (1, H, W, A * 2), or None without a direction classifier.

    For KITTI PointPillars H, W = 248, 216 and A = 6 (3 classes x 2 rotations).
    """
    model.eval()
    out = model([points])
    return model.head.openpcdet_layout(out)
