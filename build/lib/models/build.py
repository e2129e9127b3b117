"""Build a detector from its Hydra model config (``cfg.model``)."""
from __future__ import annotations

from typing import Any

from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from bench.configs import compose
from models.detector import Detector


def build_detector(model_cfg: DictConfig | dict[str, Any]) -> Detector:
    """``model_cfg`` is the ``model`` node of a composed config (it holds ``detector`` and ``head``).

    Interpolations such as ``${model.head}`` refer to the root, so a bare ``model`` node is
    wrapped as ``{model: model_cfg}`` before it is resolved.
    """
    cfg = model_cfg if isinstance(model_cfg, DictConfig) else OmegaConf.create(model_cfg)
    if "detector" not in cfg:
        raise KeyError(f"model config has no 'detector' node (keys: {sorted(cfg.keys())})")
    if cfg._get_parent() is None:
        cfg = OmegaConf.create({"model": cfg}).model
    try:
        return instantiate(cfg.detector)
    except InstantiationException as err:
        # Surface a stage's own check (e.g. "encoder.out_channels=64 does not match
        # backbone.in_channels=32") rather than Hydra's wrapper around it.
        if isinstance(err.__cause__, (ValueError, KeyError)):
            raise err.__cause__ from None
        raise


def compose_model(name: str, overrides: list[str] | None = None) -> DictConfig:
    """Compose ``configs/model/<name>.yaml`` (with ``model/head=...`` style overrides) -> its ``model`` node."""
    return compose(None, [f"+model={name}", *(overrides or [])]).model
