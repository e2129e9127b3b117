"""The Hydra configs of every command, shipped inside the package (so ``pip install .`` without
``-e`` gives working commands). ``configs/`` at the repository root links here."""
from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Sequence

import torch
from hydra import compose as hydra_compose
from hydra import initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.initialize import get_gh_backup, restore_gh_from_backup
from omegaconf import DictConfig, OmegaConf

CONFIG_DIR = Path(__file__).resolve().parent

# Keys that identify a run but not its configuration: seeds of one configuration share a group.
# The one list: the leaderboard's grouping (bench.loop.config.config_group_key) and the run name
# (train.yaml's override_dirname.exclude_keys, through the ``run_name_excluded`` resolver) read it.
IDENTITY_KEYS = ("seed", "run_name", "results_dir", "data_dir", "resume", "device", "threads", "log")
# Left out of the run name's suffix as well: already in its prefix, or changing no result.
RUN_NAME_EXCLUDED = IDENTITY_KEYS + ("model", "dataset", "experiment", "dist.timeout_s", "log.tensorboard")


def register_resolvers() -> None:
    """The resolvers the configs use (registered when this package is imported):
    ``${run_suffix:${hydra:job.override_dirname}}`` ('' or ``__<overrides>`` with '/' made '.',
    since ``model/head=center`` would otherwise nest directories), ``${device_kind:${device}}``
    ('auto' resolved to cpu or cuda, for folder names) and ``${run_name_excluded:}``."""
    if not OmegaConf.has_resolver("device_kind"):
        OmegaConf.register_new_resolver("device_kind", _device_kind)
    if not OmegaConf.has_resolver("run_name_excluded"):
        OmegaConf.register_new_resolver("run_name_excluded", lambda: list(RUN_NAME_EXCLUDED))
    if not OmegaConf.has_resolver("run_suffix"):
        OmegaConf.register_new_resolver("run_suffix", run_suffix)


RUN_SUFFIX_MAX = 160
"""Longest run-name suffix kept whole: a folder name may have 255 bytes, and an override naming a
file (``dataset.paint.checkpoint=results/runs/.../epoch_005.pt``) can exceed it on its own."""


def run_suffix(overrides: str) -> str:
    """'' or ``__<overrides>`` with '/' and other unsafe characters made '.'; a suffix longer than
    :data:`RUN_SUFFIX_MAX` keeps its first 140 characters and a hash of the whole (so two long
    override lists still name two folders)."""
    if not overrides:
        return ""
    s = re.sub(r"[^A-Za-z0-9=,._+-]", ".", str(overrides))
    if len(s) > RUN_SUFFIX_MAX:
        s = s[:140] + "~" + hashlib.sha1(s.encode()).hexdigest()[:12]
    return "__" + s


def _device_kind(name: str) -> str:
    if name != "auto":
        return str(name).replace(":", "")
    return "cuda" if torch.cuda.is_available() else "cpu"


register_resolvers()


def compose(config_name: str | None, overrides: Sequence[str] = (), return_hydra_config: bool = False) -> DictConfig:
    """``configs/<config_name>.yaml`` with ``overrides``, as the command line composes it.

    Works inside a running Hydra app too (the pose study composes model configs): the app's
    global Hydra state is set aside and restored.
    """
    outer = get_gh_backup() if GlobalHydra.instance().is_initialized() else None
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
            return hydra_compose(config_name=config_name, overrides=list(overrides),
                                 return_hydra_config=return_hydra_config)
    finally:
        if outer is not None:
            restore_gh_from_backup(outer)
