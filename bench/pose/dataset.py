"""The pose study's training set as a ``dataset=`` config: find it or generate it atomically.

``configs/dataset/ugv_leader.yaml`` has a ``generate:`` block whose ``_target_`` names
:func:`bench.pose.sequences.generate_training_set`. :func:`ensure_generated` honours that
``_target_`` (the data layer's ``bench.data.default.ensure_dataset`` calls the hdl64 simulator
for blocks without one); it writes into a temporary sibling folder renamed onto the root when
complete, and returns the root.
"""
from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path
from typing import Any

from hydra.utils import call, to_absolute_path
from omegaconf import DictConfig, OmegaConf


def ensure_generated(dataset_cfg: DictConfig) -> Path:
    """The dataset's root; generated with ``generate._target_`` when it does not exist yet."""
    from bench.data.generated import check_generated, write_record

    root = Path(to_absolute_path(str(dataset_cfg.root)))
    gen: Any = dataset_cfg.get("generate")
    if (root / "ImageSets" / "train.txt").is_file():
        if gen:  # a cached root made with other parameters is an error, not reused silently
            check_generated(root, OmegaConf.to_container(gen, resolve=True))
        return root
    if not gen or "_target_" not in gen:
        from bench.data.default import ensure_dataset

        return ensure_dataset(dataset_cfg)
    if root.exists():
        raise FileExistsError(f"dataset root {root} exists but has no ImageSets/train.txt; "
                              f"remove it to regenerate it")
    from bench.data.default import check_generation_asked

    check_generation_asked(dataset_cfg, root)
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.parent / f".{root.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        call(OmegaConf.to_container(gen, resolve=True), out_dir=str(tmp))
        write_record(tmp, OmegaConf.to_container(gen, resolve=True))
        try:
            os.rename(tmp, root)
        except OSError:
            if not (root / "ImageSets" / "train.txt").is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return root
