"""OpenPCDet PV-RCNN++ checkpoint -> :class:`~models.pv_rcnn_pp.detector.PVRCNNPlusPlus`.

For ``tools/cfgs/kitti_models/pv_rcnn_plusplus_reproduced_by_community.yaml`` (``model=pv_rcnn_pp``).
OpenPCDet's module names (``Detector3DTemplate.module_topology``) map to ours by prefix; below
each prefix the layout is OpenPCDet's (same sub-module names and indices), except where noted:

    backbone_3d.*                      -> encoder.*            (VoxelBackBone8x -> SparseVoxelEncoder)
    backbone_2d.blocks/deblocks.*      -> backbone.*           (BaseBEVBackbone -> RPN)
    dense_head.shared_conv.*           -> head.shared_conv.*   (CenterHead, one class group)
    dense_head.heads_list.0.<b>.k.j.*  -> head.<b>.(3k+j).*    (SeparateHead nests conv/BN/ReLU in a
    dense_head.heads_list.0.<b>.L.*    -> head.<b>.(3L).*       Sequential per layer; ours is flat)
    pfe.SA_rawpoints.*                 -> pfe.sa_layers.raw_points.*
    pfe.SA_layers.<i>.*                -> pfe.sa_layers.<source i>.*   (i over FEATURES_SOURCE minus bev, raw_points)
    pfe.vsa_point_feature_fusion.*     -> pfe.fusion.*
    point_head.cls_layers.*            -> point_head.cls_layers.*
    roi_head.roi_grid_pool_layer.*     -> roi_pool.roi_grid_pool_layer.*
    roi_head.shared_fc_layer/cls_layers/reg_layers.* -> roi_head.*

``global_step`` is dropped (a counter, no weights). Any other key that does not map, any of ours
left without a value and any shape that differs is an error listing them
(:class:`~models.pointpillars.openpcdet.CheckpointMismatchError`).
"""
from __future__ import annotations

import os
import re
from typing import Any, Mapping, Sequence

from torch import Tensor

from models.build import build_detector, compose_model
from models.pointpillars.openpcdet import OPENPCDET_IGNORED_KEYS, _read_state, check_against
from models.pv_rcnn_pp.detector import PVRCNNPlusPlus

OPENPCDET_SA_LAYERS = ("x_conv3", "x_conv4")
"""OpenPCDet's ``SA_layers`` order for the KITTI config (FEATURES_SOURCE without bev, raw_points)."""

PREFIX_MAP = (
    ("backbone_3d.", "encoder."),
    ("backbone_2d.blocks.", "backbone.blocks."),
    ("backbone_2d.deblocks.", "backbone.deblocks."),
    ("dense_head.shared_conv.", "head.shared_conv."),
    ("pfe.SA_rawpoints.", "pfe.sa_layers.raw_points."),
    ("pfe.vsa_point_feature_fusion.", "pfe.fusion."),
    ("point_head.cls_layers.", "point_head.cls_layers."),
    ("roi_head.roi_grid_pool_layer.", "roi_pool.roi_grid_pool_layer."),
    ("roi_head.shared_fc_layer.", "roi_head.shared_fc_layer."),
    ("roi_head.cls_layers.", "roi_head.cls_layers."),
    ("roi_head.reg_layers.", "roi_head.reg_layers."),
)
_SEPARATE_HEAD = re.compile(r"^dense_head\.heads_list\.0\.(\w+)\.(\d+)\.(?:(\d+)\.)?(.+)$")
_SA_LAYER = re.compile(r"^pfe\.SA_layers\.(\d+)\.(.+)$")


def _center_branch(key: str) -> str | None:
    """``dense_head.heads_list.0.hm.0.1.weight`` -> ``head.hm.1.weight``; ``...hm.1.bias`` -> ``head.hm.3.bias``."""
    m = _SEPARATE_HEAD.match(key)
    if m is None:
        return None
    branch, layer, inner, rest = m.group(1), int(m.group(2)), m.group(3), m.group(4)
    index = 3 * layer + (int(inner) if inner is not None else 0)
    return f"head.{branch}.{index}.{rest}"


def map_openpcdet_state_dict(state: Mapping[str, Tensor], sa_layers: Sequence[str] = OPENPCDET_SA_LAYERS
                             ) -> tuple[dict[str, Tensor], list[str]]:
    """Rename OpenPCDet keys to ours -> (mapped state dict, OpenPCDet keys that map to nothing)."""
    mapped: dict[str, Tensor] = {}
    unknown: list[str] = []
    for key, value in state.items():
        if key in OPENPCDET_IGNORED_KEYS:
            continue
        ours = _center_branch(key)
        sa = _SA_LAYER.match(key)
        if ours is None and sa is not None and int(sa.group(1)) < len(sa_layers):
            ours = f"pfe.sa_layers.{sa_layers[int(sa.group(1))]}.{sa.group(2)}"
        if ours is None:
            ours = next((new + key[len(old):] for old, new in PREFIX_MAP if key.startswith(old)), None)
        if ours is None:
            unknown.append(key)
        else:
            mapped[ours] = value
    return mapped, unknown


def load_openpcdet_into(model: PVRCNNPlusPlus, path_or_state_dict: str | os.PathLike | Mapping[str, Any],
                        weights_only: bool = True) -> PVRCNNPlusPlus:
    """Load an OpenPCDet PV-RCNN++ checkpoint into an already built ``model`` (strict, after
    :func:`check_against`); returns it."""
    mapped, unknown = map_openpcdet_state_dict(_read_state(path_or_state_dict, weights_only))
    check_against(model, mapped, unknown)
    model.load_state_dict(mapped, strict=True)
    return model


def load_openpcdet(path_or_state_dict: str | os.PathLike | Mapping[str, Any], weights_only: bool = True,
                   overrides: list[str] | None = None) -> PVRCNNPlusPlus:
    """Build ``model=pv_rcnn_pp`` from an OpenPCDet PV-RCNN++ checkpoint (KITTI config), in eval mode.

    The model keeps a crowded cube's first 1000 support points in storage order, as OpenPCDet's
    kernel (``neighbor_order=first``; the config's default keeps the nearest), so that it computes
    what OpenPCDet does (results/openpcdet_equivalence/). ``overrides`` come after and may change it.

    Args:
        path_or_state_dict: a checkpoint file, the dict ``torch.load`` gives, or its ``model_state``.
        weights_only: passed to ``torch.load`` (keep True unless you trust the file).
        overrides: Hydra overrides of the model config.
    Raises:
        CheckpointMismatchError: listing unexpected, missing and mis-shaped keys.
    """
    model = build_detector(compose_model("pv_rcnn_pp", ["model.neighbor_order=first", *(overrides or [])]))
    return load_openpcdet_into(model, path_or_state_dict, weights_only).eval()
