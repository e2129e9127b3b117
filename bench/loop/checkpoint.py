"""Checkpoints: written atomically, found again through a small ``latest.json`` pointer.

Layout inside a run directory::

    checkpoints/epoch_003.pt     end of epoch 3 (1-based count of finished epochs)
    checkpoints/interrupt.pt     written on SIGINT/SIGTERM in the middle of an epoch
    checkpoints/latest.json      {"file": "epoch_003.pt", "epoch": 3, "batch": 0, "step": 375}
    checkpoints/best.pt          the weights of the best learning-curve point (eval.every; see
                                 bench.loop.curve), with best.json {"epoch", "step", "metric", "value"}

A checkpoint file is a dict: ``model``, ``optimizer``, ``scheduler``, ``scaler`` (AMP, or None)
state dicts; ``epoch`` (epochs finished), ``batch`` (batches of epoch ``epoch`` already done, 0 at
an epoch boundary), ``step`` (optimizer steps so far), ``rng`` (main-process RNG states),
``loss_history`` and ``meta`` (model name, seed, config hash). Only :func:`save` moves the
pointer, and it moves it after the file is complete, so a crash or a non-finite loss always
leaves the last good checkpoint in place.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from bench.io_atomic import atomic_torch_save, atomic_write_json
from models.build import model_state_dict  # noqa: F401 - its home is models.build; re-exported here
from models.pointpillars import load_openpcdet
from models.pv_rcnn_pp.detector import PVRCNNPlusPlus
from models.pv_rcnn_pp.openpcdet import load_openpcdet_into

log = logging.getLogger(__name__)

POINTER = "latest.json"


@dataclass(frozen=True)
class Position:
    """Where training stands: ``epoch`` epochs finished plus ``batch`` batches of the next."""

    epoch: int = 0
    batch: int = 0
    step: int = 0


def save(ckpt_dir: Path, state: dict[str, Any], position: Position, keep: int = 2) -> Path:
    """Write ``state`` (+ position) atomically, move the pointer, prune old epoch files.

    Args:
        ckpt_dir: the run's ``checkpoints/`` folder.
        state: model/optimizer/... state dicts (see module docstring).
        position: where training stands.
        keep: epoch checkpoints to keep (the newest ``keep``; at least 1).
    """
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    name = f"epoch_{position.epoch:03d}.pt" if position.batch == 0 else "interrupt.pt"
    path = ckpt_dir / name
    atomic_torch_save({**state, "epoch": position.epoch, "batch": position.batch, "step": position.step}, path)
    atomic_write_json(ckpt_dir / POINTER, {"file": name, "epoch": position.epoch, "batch": position.batch,
                                           "step": position.step})
    _prune(ckpt_dir, keep=max(1, keep), current=name)
    return path


def save_best(ckpt_dir: Path, state: dict[str, Any], info: dict[str, Any]) -> Path:
    """Write ``best.pt`` (``state`` + ``info``) and ``best.json`` (``info``), atomically. Never
    pruned, and not the resume pointer: resume continues from :func:`latest`."""
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    path = ckpt_dir / "best.pt"
    atomic_torch_save({**state, **info}, path)
    atomic_write_json(ckpt_dir / "best.json", {"file": path.name, **info})
    return path


def _prune(ckpt_dir: Path, keep: int, current: str) -> None:
    epochs = sorted(ckpt_dir.glob("epoch_*.pt"))
    for old in epochs[:-keep]:
        if old.name != current:
            old.unlink(missing_ok=True)
    if current != "interrupt.pt":  # an epoch boundary supersedes an older mid-epoch save
        (ckpt_dir / "interrupt.pt").unlink(missing_ok=True)


def latest(ckpt_dir: Path) -> Path | None:
    """The checkpoint the pointer names, or None when there is none (fresh run)."""
    pointer = ckpt_dir / POINTER
    if not pointer.is_file():
        return None
    try:
        info = json.loads(pointer.read_text())
        path = ckpt_dir / info["file"]
    except (json.JSONDecodeError, KeyError) as e:
        raise RuntimeError(f"{pointer}: unreadable checkpoint pointer ({e}); delete it to start fresh") from e
    if not path.is_file():
        raise RuntimeError(f"{pointer} names {path}, which does not exist; delete the pointer to start fresh")
    return path


def load(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save` (full pickle: optimizer and RNG states)."""
    return torch.load(path, map_location=map_location, weights_only=False)


def resolve(path: str | Path) -> Path:
    """The checkpoint file ``path`` names: a ``.pt`` file itself, or a run folder (or its
    ``checkpoints/``) through its ``latest.json``."""
    path = Path(path)
    if path.is_file():
        return path
    for d in (path / "checkpoints", path):
        found = latest(d) if (d / "latest.json").is_file() else None
        if found is not None:
            return found
    raise FileNotFoundError(f"checkpoint {path}: neither a file nor a run folder with checkpoints/latest.json")


def load_weights(model: torch.nn.Module, path: str | Path) -> str:
    """Load the weights of checkpoint ``path`` (see :func:`resolve`) into ``model`` strictly.

    OpenPCDet checkpoints (``model_state``) go through a key mapping: PV-RCNN++'s
    (:func:`models.pv_rcnn_pp.openpcdet.load_openpcdet_into`) for that detector, PointPillars'
    (:func:`models.pointpillars.load_openpcdet`) otherwise. Returns a description of the source.
    """
    file = resolve(path)
    obj = torch.load(file, map_location="cpu", weights_only=False)
    if isinstance(obj, dict) and "model_state" in obj and isinstance(model, PVRCNNPlusPlus):
        load_openpcdet_into(model, obj)
        return f"{file} (OpenPCDet)"
    if isinstance(obj, dict) and "model_state" in obj:
        model.load_state_dict(load_openpcdet(obj).state_dict())
        return f"{file} (OpenPCDet)"
    model.load_state_dict(model_state_dict(obj), strict=True)
    return str(file)
