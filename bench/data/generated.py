"""Generated datasets: is this cached root what the config's ``generate:`` block asks for?

A generated root is reused as long as it exists, so a root made with other parameters (another
sensor, scene, override, split share) would silently train and evaluate on the wrong data. Before
reusing one, :func:`check_generated` compares the block with the record the root carries:

* the data layer records the block it called the generator (the block's ``_target_``, e.g.
  :func:`bench.synth.generate`) with in ``generate.json`` (:func:`write_record`), and a later run
  compares its block with that record, key by key;
* roots made before that record existed (or by ``python -m bench.synth`` directly) are compared
  on the keys their ``*_meta.json`` shares with the block.

A difference is a :class:`GeneratedDatasetMismatch` that lists each differing key with both values.
"""
from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from bench.io_atomic import atomic_write_json

log = logging.getLogger(__name__)

RECORD = "generate.json"
"""Where the data layer records the ``generate:`` block a ``_target_`` generator was called with."""

# Keys that change how a dataset is made, not what it holds.
_NOT_CONTENT = ("workers", "progress")


class GeneratedDatasetMismatch(ValueError):
    """A cached generated root made with other parameters than the config asks for."""


def content_params(generate: Mapping[str, Any]) -> dict[str, Any]:
    """The block without the keys that do not change the data (workers, progress), JSON-plain."""
    return json.loads(json.dumps({k: v for k, v in generate.items() if k not in _NOT_CONTENT}, default=str))


def describe(generate: Mapping[str, Any]) -> str:
    """'800 hdl64 frames, seed 0' (what a generation is about to write)."""
    what = f"{generate.get('num_frames', '?')} {generate.get('sensor', '')} frames".replace("  ", " ")
    extra = {k: v for k, v in content_params(generate).items() if k not in ("num_frames", "sensor", "_target_")}
    return what + (", " + ", ".join(f"{k}={v}" for k, v in extra.items()) if extra else "")


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, Mapping):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def differences(expected: Mapping[str, Any], recorded: Mapping[str, Any]) -> list[str]:
    """'key: recorded there, asked here' for every key both sides have (nested keys dotted).

    A key absent from the record (older roots record fewer) cannot be compared and is skipped.
    """
    want, have = _flat(expected), _flat(recorded)
    return [f"{k}: {have[k]!r} there, {want[k]!r} asked" for k in sorted(want) if k in have and have[k] != want[k]]


def write_record(root: Path, generate: Mapping[str, Any]) -> None:
    """Record the block a generator was called with (``root/generate.json``), atomically."""
    atomic_write_json(Path(root) / RECORD, content_params(generate))


def check_generated(root: Path, generate: Mapping[str, Any]) -> None:
    """Raise :class:`GeneratedDatasetMismatch` when ``root`` was generated with other parameters.

    Args:
        root: an existing dataset root.
        generate: the config's ``generate:`` block (plain mapping).
    """
    root = Path(root)
    source = root / RECORD
    if source.is_file():
        recorded = json.loads(source.read_text())
        want = content_params(generate)
        diffs = [f"{k}: {recorded.get(k)!r} there, {want.get(k)!r} asked"
                 for k in sorted(set(want) | set(recorded)) if recorded.get(k) != want.get(k)]
    else:
        metas = sorted(root.glob("*_meta.json"))
        if not metas:
            log.info("dataset root %s has no generation record: read as it is", root)
            return
        source = metas[0]
        meta = json.loads(source.read_text())
        want = content_params(generate)
        want["frames"] = want.pop("num_frames", meta.get("frames"))
        diffs = differences({k: v for k, v in want.items() if k != "_target_"}, meta)
    if diffs:
        raise GeneratedDatasetMismatch(
            f"dataset root {root} was generated with other parameters than dataset.generate asks for "
            f"({source.name}): {'; '.join(diffs)}. Generate these into a new folder (dataset.cache_root=<new "
            f"folder>, or another data_dir=...), or delete {root} to regenerate it")
