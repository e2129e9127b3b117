"""The leaderboard's runtime columns: each detector's latency in every deployment runtime.

Training runs time the torch fast path only; ``python -m bench.profile runtime=...`` records
(``<results_dir>/profile/*/profile.json``) hold the other runtimes. :func:`add_runtime_columns`
gives the efficiency table one column per runtime, ``<runtime>_ms``: the median latency (fp32) of
the newest profile of that row's model in that runtime, with the profiled frames' source, or
``-`` when there is none. A row painted by a segmentation network (SeSame on predicted semantics:
its dataset has ``paint.segmenter``) takes the profiles that ran that network in front
(``segmenter`` in the record), the other rows those without one. Profiles of one model on the same frames compare with each other; the
table's own ``latency_ms`` is the training run's val-split timing and may be on other frames.
"""
from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from bench.deploy.runtimes import RUNTIMES


def row_key(model: str, segmented: bool) -> str:
    """The model a row's latency is looked up under: ``<model>+segmenter`` when a segmentation
    network paints its input at inference time."""
    return f"{model}+segmenter" if segmented else model


def latest_profiles(results_dir: Path, precision: str = "fp32") -> dict[tuple[str, str], dict[str, Any]]:
    """``{(row key, runtime): profile record}``, the newest ``precision`` profile of each pair
    (records from before the runtime key are torch's)."""
    best: dict[tuple[str, str], dict[str, Any]] = {}
    for path in sorted((Path(results_dir) / "profile").glob("*/profile.json")):
        try:
            rec = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        speed = rec.get("speed") or {}
        if (speed.get("precision") or rec.get("precision")) != precision:
            continue
        key = (row_key(str(rec.get("model")), bool(rec.get("segmenter"))), str(speed.get("runtime") or "torch"))
        if key not in best or str(rec.get("created_at", "")) > str(best[key].get("created_at", "")):
            best[key] = rec
    return best


def add_runtime_columns(table: pd.DataFrame, models: Sequence[str], results_dir: Path) -> pd.DataFrame:
    """``table`` (one row per configuration; ``models[i]`` the :func:`row_key` of row i) with a
    ``<runtime>_ms`` column per runtime; unchanged when no profile names a runtime."""
    profiles = latest_profiles(results_dir)
    if table.empty or not profiles:
        return table
    out = table.copy()
    for rt in RUNTIMES:
        cells = []
        for model in models:
            rec = profiles.get((model, rt))
            med = ((rec or {}).get("speed") or {}).get("latency_ms", {}).get("median")
            src = str(((rec or {}).get("frames") or {}).get("source", "")).split(":")[0]
            cells.append("-" if med is None else f"{med:.1f} ({src})")
        out[f"{rt}_ms"] = cells
    return out
