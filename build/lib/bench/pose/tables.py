"""The pose study's tables: gather every ``pose_metrics.json`` under ``<results_dir>/runs/`` into
pandas DataFrames and write them as Markdown, CSV and LaTeX.

``pose_tables(results_dir) -> dict[str, DataFrame]`` with keys

* ``summary``: the headline figures per model x path (filtered pose errors, jitter P95, ECE,
  re-lock, end-to-end frame rate) and whether the paper's target (x, y < 5 cm, heading < 5 deg,
  mean errors) is met;
* ``error``: per model x path x frame (local: follower frame; global: world), mean / P95 / P99 of
  |x|, |y|, position (m) and heading (deg) errors of the filtered pose, plus the raw detections'
  (``raw_local``);
* ``jitter``: P95 / P99 of the frame-to-frame position (m) and heading (deg) deviation, filtered
  and raw;
* ``calibration``: ECE of the vehicle-class confidence and the number of detections;
* ``gating``: per tau: AP (devkit, R40 moderate, BEV and 3D), % of visible frames with the
  leader's confidence below tau, false-positive rate;
* ``relock``: occlusion events, success rate, mean and max time to re-lock (s);
* ``latency``: ms per stage (LiDAR I/O, detector, pose decode, controller), end to end, its FPS
  and the loop's frame rate;
* ``failed``: runs whose status is not ``completed`` (listed apart, never mixed into rows).

``write_pose_tables(tables, out_dir, formats=("md", "csv", "latex"))`` writes
``pose_<name>.{md,csv,tex}`` atomically. The leaderboard calls both (see the README section).
Undefined values (e.g. errors of a sequence where the leader was never tracked) are empty cells.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pandas as pd

from bench.io_atomic import atomic_write_text

METRICS_FILE = "pose_metrics.json"


def find_pose_runs(results_dir: str | Path) -> list[tuple[Path, dict[str, Any]]]:
    """(run dir, parsed pose_metrics.json) for every run under ``results_dir/runs``, sorted.
    A file that is not valid JSON is reported as a failed run naming the file."""
    runs = []
    for path in sorted(Path(results_dir).glob(f"runs/*/{METRICS_FILE}")):
        try:
            runs.append((path.parent, json.loads(path.read_text())))
        except json.JSONDecodeError as err:
            runs.append((path.parent, {"status": "failed", "error": f"{path}: invalid JSON ({err})",
                                       "model": path.parent.name}))
    return runs


def _g(d: dict | None, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def _rows(runs: Iterable[tuple[Path, dict[str, Any]]]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {k: [] for k in ("summary", "error", "jitter", "calibration", "gating",
                                                            "relock", "latency", "failed")}
    for run_dir, m in runs:
        if m.get("status") != "completed":
            out["failed"].append({"run": run_dir.name, "model": m.get("model"), "status": m.get("status"),
                                  "error": m.get("error")})
            continue
        for path, p in m.get("paths", {}).items():
            key = {"model": m.get("model"), "seed": m.get("seed"), "path": path}
            out["summary"].append(_summary_row(key, p))
            for frame in ("local", "global", "raw_local"):
                e = _g(p, "error", frame) or {}
                row = {**key, "frame": frame, "frames_with_estimate": e.get("frames_with_estimate"),
                       "frames": e.get("frames")}
                for q, unit in (("x_m", "x_m"), ("y_m", "y_m"), ("position_m", "pos_m"),
                                ("heading_deg", "heading_deg")):
                    for s in ("mean", "p95", "p99"):
                        row[f"{unit}_{s}"] = _g(e, q, s)
                out["error"].append(row)
            for kind in ("local", "raw_local"):
                j = _g(p, "jitter", kind) or {}
                out["jitter"].append({**key, "estimate": "filtered" if kind == "local" else "raw",
                                      "pos_m_p95": _g(j, "position_m", "p95"), "pos_m_p99": _g(j, "position_m", "p99"),
                                      "heading_deg_p95": _g(j, "heading_deg", "p95"),
                                      "heading_deg_p99": _g(j, "heading_deg", "p99")})
            c = p.get("calibration", {})
            out["calibration"].append({**key, "ece": c.get("ece"), "detections": c.get("n")})
            for r in _g(p, "gating", "rows") or []:
                out["gating"].append({**key, **r})
            r = p.get("relock", {})
            out["relock"].append({**key, "events": r.get("events"), "success_rate": r.get("success_rate"),
                                  "mean_s": r.get("mean_s"), "max_s": r.get("max_s")})
            lat = p.get("latency", {})
            out["latency"].append({**key, **{f"{s}_ms": _g(lat, s, "mean_ms") for s in
                                             ("lidar_io", "detector", "pose_decode", "controller", "end_to_end")},
                                   "end_to_end_fps": _g(lat, "end_to_end", "fps"),
                                   "frame_rate_fps": lat.get("frame_rate_fps"), "device": m.get("device")})
    return out


PAPER_TARGET = {"xy_mean_m": 0.05, "heading_mean_deg": 5.0}
"""The Pillar-Bin paper's reported accuracy: x and y errors under 5 cm, heading under 5 deg."""


def _summary_row(key: dict[str, Any], p: dict[str, Any]) -> dict[str, Any]:
    """The headline figures of one model on one path (filtered pose, follower frame)."""
    e = _g(p, "error", "local") or {}
    x, y, h = _g(e, "x_m", "mean"), _g(e, "y_m", "mean"), _g(e, "heading_deg", "mean")
    meets = None if None in (x, y, h) else bool(x < PAPER_TARGET["xy_mean_m"] and y < PAPER_TARGET["xy_mean_m"]
                                                 and h < PAPER_TARGET["heading_mean_deg"])
    return {**key, "x_mean_m": x, "y_mean_m": y, "pos_p95_m": _g(e, "position_m", "p95"), "heading_mean_deg": h,
            "heading_p95_deg": _g(e, "heading_deg", "p95"),
            "jitter_pos_p95_m": _g(p, "jitter", "local", "position_m", "p95"),
            "jitter_heading_p95_deg": _g(p, "jitter", "local", "heading_deg", "p95"),
            "ece": _g(p, "calibration", "ece"), "relock_success": _g(p, "relock", "success_rate"),
            "relock_mean_s": _g(p, "relock", "mean_s"), "relock_max_s": _g(p, "relock", "max_s"),
            "end_to_end_fps": _g(p, "latency", "frame_rate_fps"), "meets_paper_target": meets}


def pose_tables(results_dir: str | Path) -> dict[str, pd.DataFrame]:
    """All pose tables of the runs under ``results_dir`` (module docstring)."""
    return {k: pd.DataFrame(v) for k, v in _rows(find_pose_runs(results_dir)).items()}


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return ""
    if isinstance(v, (float, np.floating)):
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


def to_markdown(df: pd.DataFrame) -> str:
    """A GitHub Markdown table (no extra dependency); empty cells for undefined values."""
    if df.empty:
        return "_(no rows)_\n"
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for row in df.itertuples(index=False):
        lines.append("| " + " | ".join(_fmt(v) for v in row) + " |")
    return "\n".join(lines) + "\n"


def write_pose_tables(tables: dict[str, pd.DataFrame], out_dir: str | Path,
                      formats: Iterable[str] = ("md", "csv", "latex")) -> list[Path]:
    """Write each table as ``pose_<name>.<ext>`` in ``out_dir`` (atomically); returns the paths."""
    out_dir = Path(out_dir)
    written = []
    for fmt in formats:
        if fmt not in ("md", "csv", "latex"):
            raise ValueError(f"format {fmt!r}: choose md, csv or latex")
    for name, df in tables.items():
        for fmt in formats:
            ext = {"md": "md", "csv": "csv", "latex": "tex"}[fmt]
            path = out_dir / f"pose_{name}.{ext}"
            if fmt == "md":
                text = f"### Pose study: {name}\n\n" + to_markdown(df)
            elif fmt == "csv":
                text = df.to_csv(index=False)
            else:
                text = df.to_latex(index=False, na_rep="", float_format=lambda v: f"{v:.4g}") if not df.empty \
                    else "% no rows\n"
            atomic_write_text(path, text)
            written.append(path)
    return written
