"""Build a detector (or a segmentation network) from its Hydra model config (``cfg.model``)."""
from __future__ import annotations

from typing import Any

import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from bench.configs import compose
from models.detector import Detector


def is_segmentation(model_cfg: DictConfig | dict[str, Any]) -> bool:
    """Whether a model config describes a segmentation network (a ``segmenter`` node, e.g.
    configs/model/seg_pillar.yaml) rather than a detector (a ``detector`` node)."""
    return "segmenter" in model_cfg


def build_detector(model_cfg: DictConfig | dict[str, Any]) -> Detector:
    """``model_cfg`` is the ``model`` node of a composed config (it holds ``detector`` and ``head``,
    or, for a segmentation network, ``segmenter``: :class:`models.segmentation.pillar_seg.PillarSegmenter`).

    Interpolations such as ``${model.head}`` refer to the root, so a bare ``model`` node is
    wrapped as ``{model: model_cfg}`` before it is resolved.
    """
    cfg = model_cfg if isinstance(model_cfg, DictConfig) else OmegaConf.create(model_cfg)
    node = "segmenter" if is_segmentation(cfg) else "detector"
    if node not in cfg:
        raise KeyError(f"model config has no 'detector' (or 'segmenter') node (keys: {sorted(cfg.keys())})")
    if cfg._get_parent() is None:
        cfg = OmegaConf.create({"model": cfg}).model
    try:
        return instantiate(cfg[node])
    except InstantiationException as err:
        # Surface a stage's own check (e.g. "encoder.out_channels=64 does not match
        # backbone.in_channels=32") rather than Hydra's wrapper around it.
        if isinstance(err.__cause__, (ValueError, KeyError)):
            raise err.__cause__ from None
        raise


def compose_model(name: str, overrides: list[str] | None = None) -> DictConfig:
    """Compose ``configs/model/<name>.yaml`` (with ``model/head=...`` style overrides) -> its ``model`` node."""
    return compose(None, [f"+model={name}", *(overrides or [])]).model


def model_state_dict(obj: Any) -> dict[str, torch.Tensor]:
    """The model weights inside a checkpoint of ours (``model``), OpenPCDet's (``model_state``)
    or a bare state dict."""
    if isinstance(obj, dict) and "model" in obj and isinstance(obj["model"], dict):
        return obj["model"]
    if isinstance(obj, dict) and "model_state" in obj:
        return obj["model_state"]
    if isinstance(obj, dict) and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return obj
    raise ValueError("not a checkpoint: expected a dict with 'model' (bench.train), 'model_state' "
                     "(OpenPCDet) or a plain state dict")
