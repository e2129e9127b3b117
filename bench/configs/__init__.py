"""The Hydra configs of every command, shipped inside the package (so ``pip install .`` without
``-e`` gives working commands). ``configs/`` at the repository root links here."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from hydra import compose as hydra_compose
from hydra import initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.initialize import get_gh_backup, restore_gh_from_backup
from omegaconf import DictConfig

CONFIG_DIR = Path(__file__).resolve().parent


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
