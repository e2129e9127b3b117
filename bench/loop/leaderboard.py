"""The paper's tables from run records (``python -m bench.leaderboard`` writes them).

Reads every ``<results_dir>/runs/*/metrics.json`` (schema: :mod:`bench.loop.metrics`). Runs whose
status is ``completed`` become rows; failed, interrupted, still-running or unreadable runs are
listed apart and never mixed into the rows. Completed runs sharing a ``config_key`` (the same
resolved configuration except seed and paths) form one row: the mean over seeds, the standard
deviation over seeds (``sd``) and the mean of the runs' bootstrap 95 % intervals over val frames
(``[lo, hi]``).

Tables (Markdown ``leaderboard.md``, LaTeX ``leaderboard.tex``, one CSV per table under
``tables/`` plus ``leaderboard.csv`` with all of them in long form), in ``out_dir``
(default ``<results_dir>/leaderboard``):

* ``ap_<metric>``: 3D and BEV AP (``ap_set`` R40 by default) per class: easy, moderate, hard and
  their mean;
* ``efficiency``: parameters, FLOPs a frame, batch-1 latency (median, p90) and FPS, peak CPU RSS
  in inference and training, peak CUDA memory - each with the device it was measured on; and
  one ``<runtime>_ms`` column per deployment runtime from the profiles (bench.deploy.leaderboard);
* ``recall``: RoI recall vs number of candidates K (pre-NMS by default, 3D IoU 0.7);
* ``recall_rois``: for two-stage detectors only (runs with a ``recall.rois`` block), recall among
  the first K RoIs the first stage keeps (the PV-RCNN++ paper's recall against RoIs);
* ``ap_vs_rois``: for two-stage runs evaluated with ``bench.eval num_rois=K`` (their
  ``eval_fp32_rois<K>/eval.json``), the main figure when only K RoIs are refined;
* ``ablation_<experiment>``: runs launched with ``experiment=...``, one column per swept key;
* ``noise``: every pair of rows compared on the main figure (Car 3D moderate by default): a
  difference is called real only when it exceeds the sum of both rows' noise half-widths (the
  larger of the bootstrap half-width and 1.96 standard errors over seeds);
* ``curves``: each row's learning curve (runs with ``eval.every``; :mod:`bench.loop.curve`): the
  main figure (mean over seeds) at each evaluated epoch, evaluations, training time, why the runs
  stopped and whether they had reached a plateau; the AP tables' ``plateau`` column marks the
  rows that had not (``no``) or never measured one (``no curve``);
* ``profiles``: every ``<results_dir>/profile/*/profile.json`` (``python -m bench.profile``), e.g.
  GPU timings of models trained elsewhere;
* ``not_completed``: the runs left out, with status and error; a record still saying ``running``
  when no process holds its folder's lock (:mod:`bench.loop.run_lock`) is listed as
  ``abandoned``.

Plots: ``recall_vs_k.png`` (recall against K per row), ``ap_vs_fps.png`` (main figure
against FPS, with interval bars; the device is in the axis label) and ``curves.png`` (main
figure against epoch and against training CPU time, one line per run, coloured by row).
"""
from __future__ import annotations

import json
import logging
import math
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import matplotlib
import matplotlib.pyplot as plt
import pandas as pd

from bench.deploy.leaderboard import add_runtime_columns, row_key
from bench.io_atomic import atomic_path, atomic_write_text
from bench.loop.config import IDENTITY_KEYS, config_group_key
from bench.loop.run_lock import is_held

log = logging.getLogger("bench.leaderboard")

DIFFS = ("easy", "moderate", "hard")


# ----------------------------------------------------------------------------- loading

def load_runs(results_dir: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(completed records, other records) under ``results_dir/runs``; unreadable files count as
    others with status ``unreadable``."""
    done, others = [], []
    for path in sorted((Path(results_dir) / "runs").glob("*/metrics.json")):
        try:
            rec = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            others.append({"run_name": path.parent.name, "status": "unreadable", "error": {"message": str(e)}})
            continue
        rec.setdefault("run_name", path.parent.name)
        rec["_dir"] = str(path.parent)          # where its other evaluations (eval_*/eval.json) lie
        if rec.get("status") == "completed" and rec.get("ap"):
            done.append(rec)
        else:
            others.append(_mark_abandoned(rec, path.parent))
    return done, others


def _mark_abandoned(rec: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    """A record that says ``running`` while no process holds its folder is reported as
    ``abandoned``: the run ended without recording why (killed, or its machine went down).
    The file itself is left as it is."""
    if rec.get("status") != "running" or is_held(run_dir):
        return rec
    return {**rec, "status": "abandoned", "error": {
        "message": "metrics.json says running, but no process holds the run folder: it ended unrecorded "
                   "(killed, or its machine went down); resume=true continues from its last checkpoint, if any"}}


@dataclass
class Group:
    """Completed runs of one configuration (differing only in seed)."""

    key: str
    label: str
    runs: list[dict[str, Any]] = field(default_factory=list)

    @property
    def seeds(self) -> list[int]:
        return sorted(int(r.get("seed", 0)) for r in self.runs)

    @property
    def experiment(self) -> str | None:
        return self.runs[0].get("experiment")


def _config_key(record: dict[str, Any]) -> str:
    """The record's configuration key under today's rule (``bench.loop.config.config_group_key``,
    recomputed from its resolved config, so runs recorded before a new key with a neutral default
    still group with later ones), else the stored key, else the run name."""
    if isinstance(record.get("config"), dict) and record["config"]:
        return config_group_key(record["config"])
    return record.get("config_key") or record.get("run_name")


def _label(record: dict[str, Any]) -> str:
    """The record's group label, with the generated data's point order when its config names one
    (``dataset.generate.beam_order``, recorded since 2026-12-22): the same label over data listed
    top beam first and over the older bottom-first roots would be two rows that read alike."""
    label = record.get("group") or record.get("model", "?")
    config = record.get("config") if isinstance(record.get("config"), dict) else {}
    generate = (config.get("dataset") or {}).get("generate") or {}
    order = generate.get("beam_order") if isinstance(generate, dict) else None
    return f"{label} [{order}]" if order else label


def group_runs(records: Iterable[dict[str, Any]]) -> list[Group]:
    groups: dict[str, Group] = {}
    for r in records:
        key = _config_key(r)
        groups.setdefault(key, Group(key, _label(r))).runs.append(r)
    return sorted(groups.values(), key=lambda g: g.label)


# ----------------------------------------------------------------------------- statistics

@dataclass
class Stat:
    """A figure over the seeds of a group: mean, sd over seeds, n, mean bootstrap interval."""

    mean: float | None
    sd: float | None
    n: int
    lo: float | None = None
    hi: float | None = None

    @property
    def noise(self) -> float:
        """Half-width of the noise band: the larger of the bootstrap half-width and 1.96 SE."""
        boot = (self.hi - self.lo) / 2 if self.lo is not None and self.hi is not None else 0.0
        se = 1.96 * self.sd / math.sqrt(self.n) if self.sd is not None and self.n > 1 else 0.0
        return max(boot, se)

    def text(self, digits: int = 2) -> str:
        if self.mean is None:
            return "-"
        s = f"{self.mean:.{digits}f}"
        if self.n > 1 and self.sd is not None:
            s += f" ± {self.sd:.{digits}f}"
        if self.lo is not None and self.hi is not None:
            s += f" [{self.lo:.{digits - 1}f}, {self.hi:.{digits - 1}f}]"
        return s


def _dig(obj: Any, *keys: Any) -> Any:
    for k in keys:
        if not isinstance(obj, dict) or k not in obj:
            return None
        obj = obj[k]
    return obj


def stat(values: Sequence[float | None], intervals: Sequence[Sequence[float] | None] = ()) -> Stat:
    vals = [float(v) for v in values if v is not None]
    if not vals:
        return Stat(None, None, 0)
    ivs = [iv for iv in intervals if iv is not None and None not in iv]
    lo = statistics.fmean(iv[0] for iv in ivs) if ivs else None
    hi = statistics.fmean(iv[1] for iv in ivs) if ivs else None
    return Stat(statistics.fmean(vals), statistics.stdev(vals) if len(vals) > 1 else None, len(vals), lo, hi)


def ap_stat(group: Group, cls: str, metric: str, ap_set: str, diff: str) -> Stat:
    """AP of a class/metric/difficulty over a group's seeds; ``diff='mean'`` averages the three
    difficulties per run first (its interval is then the mean of the three intervals)."""
    diffs = DIFFS if diff == "mean" else (diff,)
    values, ivs = [], []
    for r in group.runs:
        v = [_dig(r["ap"], cls, metric, ap_set, d) for d in diffs]
        iv = [_dig(r["ap"], "intervals", cls, metric, ap_set, d) for d in diffs]
        values.append(statistics.fmean(v) if None not in v else None)
        ivs.append([statistics.fmean(i[0] for i in iv), statistics.fmean(i[1] for i in iv)]
                   if all(i is not None and None not in i for i in iv) else None)
    return stat(values, ivs)


def classes_of(groups: Sequence[Group]) -> list[str]:
    seen: dict[str, None] = {}
    for g in groups:
        for r in g.runs:
            for k, v in r["ap"].items():
                if isinstance(v, dict) and ("3d" in v or "bev" in v):
                    seen.setdefault(k)
    return list(seen)


# ----------------------------------------------------------------------------- tables

def ap_table(groups: Sequence[Group], metric: str, ap_set: str, classes: Sequence[str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(display table, numeric long table) of ``metric`` AP per configuration and class."""
    rows, longs = [], []
    for g in groups:
        for cls in classes:
            row = {"configuration": g.label, "seeds": len(g.runs), "class": cls}
            for d in (*DIFFS, "mean"):
                s = ap_stat(g, cls, metric, ap_set, d)
                row[d] = s.text()
                longs.append({"table": f"ap_{metric}", "configuration": g.label, "class": cls, "metric": metric,
                              "ap_set": ap_set, "difficulty": d, "mean": s.mean, "sd": s.sd, "n": s.n,
                              "ci_lo": s.lo, "ci_hi": s.hi})
            row["plateau"] = plateau_mark(g)
            rows.append(row)
    return pd.DataFrame(rows), pd.DataFrame(longs)


def _speed_stat(g: Group, *path: str) -> Stat:
    return stat([_dig(r, *path) for r in g.runs])


def _devices(g: Group) -> str:
    """The distinct machines a row's runs were timed on (``device (name, precision)``, ``; ``-joined)."""
    return "; ".join(sorted({f"{_dig(r, 'speed', 'device')} ({_dig(r, 'speed', 'device_name')}, "
                             f"{_dig(r, 'speed', 'precision') or 'fp32'})" for r in g.runs}))


def efficiency_table(groups: Sequence[Group]) -> tuple[pd.DataFrame, pd.DataFrame]:
    rows, longs = [], []
    fields = {"params_M": ("speed", "params"), "GFLOPs": ("speed", "flops_per_frame"),
              "latency_ms": ("speed", "latency_ms", "median"), "p90_ms": ("speed", "latency_ms", "p90"),
              "FPS": ("speed", "fps"), "infer_RSS_MB": ("memory", "inference", "cpu_rss_peak_mb"),
              "train_RSS_MB": ("memory", "train", "cpu_rss_peak_mb"),
              "CUDA_alloc_MB": ("memory", "inference", "cuda_allocated_peak_mb"),
              "CUDA_reserved_MB": ("memory", "inference", "cuda_reserved_peak_mb")}
    scale = {"params_M": 1e-6, "GFLOPs": 1e-9}
    for g in groups:
        row = {"configuration": g.label, "seeds": len(g.runs), "device": _devices(g)}
        for name, path in fields.items():
            s = _speed_stat(g, *path)
            if s.mean is not None and name in scale:
                s = Stat(s.mean * scale[name], s.sd * scale[name] if s.sd is not None else None, s.n)
            row[name] = "-" if s.mean is None else (f"{s.mean:.2f}" if s.n == 1 or s.sd is None
                                                      else f"{s.mean:.2f} ± {s.sd:.2f}")
            longs.append({"table": "efficiency", "configuration": g.label, "quantity": name, "mean": s.mean,
                          "sd": s.sd, "n": s.n, "device": row["device"]})
        notes = {_dig(r, "speed", "flops_note") for r in g.runs} - {None}
        row["FLOPs_note"] = "spconv not counted" if any("NOT counted" in n for n in notes) else ""
        rows.append(row)
    return pd.DataFrame(rows), pd.DataFrame(longs)


def recall_table(groups: Sequence[Group], stage: str, metric: str, iou: float) -> tuple[pd.DataFrame, pd.DataFrame]:
    rows, longs = [], []
    key = f"{float(iou):g}"
    for g in groups:
        ks = _dig(g.runs[0], "recall", "ks") or []
        row: dict[str, Any] = {"configuration": g.label, "seeds": len(g.runs)}
        for j, k in enumerate(ks):
            vals = [(_dig(r, "recall", stage, metric, key) or [None] * len(ks))[j] for r in g.runs]
            s = stat([None if v is None else 100 * v for v in vals])
            row[f"K={k}"] = "-" if s.mean is None else (f"{s.mean:.1f}" if s.sd is None else f"{s.mean:.1f} ± {s.sd:.1f}")
            longs.append({"table": "recall", "configuration": g.label, "stage": stage, "metric": metric, "iou": iou,
                          "k": k, "mean": s.mean, "sd": s.sd, "n": s.n})
        rows.append(row)
    return pd.DataFrame(rows), pd.DataFrame(longs)


def plateau_mark(group: Group) -> str:
    """'yes' when every seed's run ended at a plateau of its learning curve, 'no (k of n seeds)'
    when some did not (or had too few evaluations to tell), 'no curve' without eval.every."""
    reached = [_dig(r, "stop", "plateau_reached") if r.get("curve") else None for r in group.runs]
    if not any(r.get("curve") for r in group.runs):
        return "no curve"
    missing = sum(v is not True for v in reached)
    return "yes" if missing == 0 else f"no ({missing} of {len(reached)} seeds)"


def _curve_values(run: dict[str, Any], main: dict[str, str], ap_set: str) -> dict[int, float]:
    """{epoch: main figure} of one run's curve."""
    out = {}
    for p in run.get("curve") or []:
        v = _dig(p, "ap", main["cls"], main["metric"], ap_set, main["difficulty"])
        if v is not None:
            out[int(p["epoch"])] = float(v)
    return out


def curves_table(groups: Sequence[Group], main: dict[str, str], ap_set: str) -> pd.DataFrame:
    """One row per configuration: its learning curve (main figure averaged over the seeds at the
    epochs they all evaluated), how long and how far it trained, and whether it plateaued."""
    rows = []
    for g in groups:
        per_run = [_curve_values(r, main, ap_set) for r in g.runs]
        common = sorted(set.intersection(*(set(c) for c in per_run))) if all(per_run) else []
        points = " · ".join(f"{e}: {statistics.fmean(c[e] for c in per_run):.1f}" for e in common)
        best = stat([max(c.values()) if c else None for c in per_run])
        reasons: dict[str, int] = {}
        for r in g.runs:
            reason = _dig(r, "stop", "reason") or "-"
            reasons[reason] = reasons.get(reason, 0) + 1
        wall, cpu = (stat([None if _dig(r, "train", k) is None else _dig(r, "train", k) / 60 for r in g.runs])
                     for k in ("train_wall_s", "train_cpu_s"))
        rows.append({"configuration": g.label, "seeds": len(g.runs),
                     "evaluations": "/".join(str(len(r.get("curve") or [])) for r in g.runs),
                     "epochs": "/".join(str(_dig(r, "train", "epochs")) for r in g.runs),
                     "train_min": "-" if wall.mean is None else f"{wall.mean:.1f}",
                     "train_CPU_min": "-" if cpu.mean is None else f"{cpu.mean:.1f}",
                     "stopped": ", ".join(f"{k} x{v}" for k, v in sorted(reasons.items())),
                     "plateau": plateau_mark(g), f"best {main['metric']} {main['difficulty']}": best.text(),
                     f"curve (epoch: {main['cls']} {main['metric']} {main['difficulty']})": points or "-"})
    return pd.DataFrame(rows)


def _ap_within_budget(run: dict[str, Any], main: dict[str, str], ap_set: str, cpu_min: float) -> float | None:
    """The main figure of the last evaluation whose training CPU time was within ``cpu_min``
    (what stopping there would have given); None when the run's first evaluation came later or
    the run stopped before the budget (it cannot say what the budget would have given)."""
    curve = [p for p in run.get("curve") or [] if p.get("train_cpu_s") is not None]
    within = [p for p in curve if p["train_cpu_s"] <= 60 * cpu_min]
    if not within or max(p["train_cpu_s"] for p in curve) < 60 * cpu_min:
        return None
    v = _dig(within[-1], "ap", main["cls"], main["metric"], ap_set, main["difficulty"])
    return None if v is None else float(v)


def equal_budget_table(groups: Sequence[Group], main: dict[str, str], ap_set: str,
                       budgets_cpu_min: Sequence[float]) -> pd.DataFrame:
    """AP at equal training compute: per configuration and budget B (training CPU-minutes, all
    cores, evaluations excluded), the main figure of its last evaluation within B, mean ± sd
    over seeds; '-' when the runs trained less than B or had no evaluation within it."""
    rows = []
    for g in groups:
        row: dict[str, Any] = {"configuration": g.label, "seeds": len(g.runs)}
        for b in budgets_cpu_min:
            values = [_ap_within_budget(r, main, ap_set, b) for r in g.runs]
            row[f"{b:g} CPU-min"] = "-" if None in values else stat(values).text()
        row["device"] = _devices(g)  # CPU-minutes buy more steps on a faster CPU: say whose they are
        rows.append(row)
    return pd.DataFrame(rows)


def _segmented(run: dict[str, Any]) -> bool:
    """True for a run whose points a segmentation network painted (``dataset.paint.segmenter``)."""
    return bool(_dig(run, "config", "dataset", "paint", "segmenter"))


def _rois_evaluations(run: dict[str, Any]) -> dict[int, dict[str, Any]]:
    """{K: eval.json} of a run's ``bench.eval num_rois=K`` evaluations (``<run>/eval_fp32_rois<K>/``)."""
    out = {}
    for path in sorted(Path(run.get("_dir", "")).glob("eval_fp32_rois*/eval.json")) if run.get("_dir") else []:
        k = path.parent.name.removeprefix("eval_fp32_rois")
        if not k.isdigit():
            continue
        try:
            out[int(k)] = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: unreadable evaluation ({e}); rerun python -m bench.eval ... num_rois={k}") from e
    return out


def rois_ap_table(groups: Sequence[Group], main: dict[str, str], ap_set: str) -> pd.DataFrame:
    """Two-stage configurations: the main figure when the second stage refines only the first K
    RoIs (``python -m bench.eval checkpoint=... num_rois=K``), mean ± sd over the seeds evaluated
    at K, beside the run's own figure (its test-time RoI count); '-' where no seed was."""
    rows = []
    for g in groups:
        per_run = [_rois_evaluations(r) for r in g.runs]
        ks = sorted(set().union(*per_run))
        if not ks:
            continue
        row: dict[str, Any] = {"configuration": g.label, "seeds": len(g.runs)}
        for k in ks:
            recs = [e[k] for e in per_run if k in e]
            keys = (main["cls"], main["metric"], ap_set, main["difficulty"])
            row[f"K={k}"] = stat([_dig(r, "ap", *keys) for r in recs],
                                 [_dig(r, "ap", "intervals", *keys) for r in recs]).text()
        row["run's own"] = ap_stat(g, main["cls"], main["metric"], ap_set, main["difficulty"]).text()
        rows.append(row)
    return pd.DataFrame(rows).fillna("-")


def _swept(overrides: Sequence[str]) -> dict[str, str]:
    out = {}
    for o in overrides:
        if "=" in o:
            k, v = o.split("=", 1)
            if k.lstrip("+~") not in IDENTITY_KEYS + ("experiment",):
                out[k.lstrip("+~")] = v
    return out


def ablation_tables(groups: Sequence[Group], main: dict[str, str], ap_set: str) -> dict[str, pd.DataFrame]:
    """One table per experiment: a column per override that varies inside it, then the main
    figure and FPS."""
    by_exp: dict[str, list[Group]] = {}
    for g in groups:
        if g.experiment:
            by_exp.setdefault(g.experiment, []).append(g)
    tables = {}
    for exp, gs in by_exp.items():
        swept = [_swept(g.runs[0].get("overrides", [])) for g in gs]
        keys = sorted({k for s in swept for k in s if len({x.get(k) for x in swept}) > 1})
        rows = []
        for g, s in zip(gs, swept):
            row = {k.split(".")[-1]: s.get(k, "") for k in keys}
            row["seeds"] = len(g.runs)
            for metric in ("3d", "bev"):
                row[f"{main['cls']} {metric} {main['difficulty']}"] = ap_stat(g, main["cls"], metric, ap_set,
                                                                              main["difficulty"]).text()
            fps = _speed_stat(g, "speed", "fps")
            row["FPS"] = "-" if fps.mean is None else f"{fps.mean:.1f}"
            rows.append(row)
        tables[f"ablation_{exp}"] = pd.DataFrame(rows)
    return tables


def noise_table(groups: Sequence[Group], main: dict[str, str], ap_set: str) -> pd.DataFrame:
    """Pairwise differences of the main figure, each called real or inside the noise."""
    rows = []
    stats = [(g, ap_stat(g, main["cls"], main["metric"], ap_set, main["difficulty"])) for g in groups]
    for i, (ga, a) in enumerate(stats):
        for gb, b in stats[i + 1:]:
            if a.mean is None or b.mean is None:
                continue
            diff, band = a.mean - b.mean, a.noise + b.noise
            rows.append({"A": ga.label, "B": gb.label, "A - B": f"{diff:+.2f}", "noise band": f"±{band:.2f}",
                         "verdict": "real" if abs(diff) > band else "inside the noise"})
    return pd.DataFrame(rows)


def profile_table(results_dir: Path) -> pd.DataFrame:
    """One row per ``<results_dir>/profile/*/profile.json`` (python -m bench.profile): speed and
    memory without training, e.g. the GPU figures of models trained elsewhere."""
    rows = []
    for path in sorted((Path(results_dir) / "profile").glob("*/profile.json")):
        try:
            rec = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        s, m = rec.get("speed") or {}, _dig(rec, "memory", "inference") or {}
        num = lambda v, f=1.0: "-" if v is None else f"{v * f:.2f}"  # noqa: E731
        rows.append({"profile": path.parent.name, "model": rec.get("model"),
                     "device": f"{s.get('device')} ({s.get('device_name')})", "precision": s.get("precision"),
                     "fast_path": s.get("fast_path"), "weights": rec.get("checkpoint"),
                     "frames": _dig(rec, "frames", "source"), "latency_ms": num(_dig(s, "latency_ms", "median")),
                     "p90_ms": num(_dig(s, "latency_ms", "p90")), "FPS": num(s.get("fps")),
                     "params_M": num(s.get("params"), 1e-6), "GFLOPs": num(s.get("flops_per_frame"), 1e-9),
                     "RSS_MB": num(m.get("cpu_rss_peak_mb")), "CUDA_alloc_MB": num(m.get("cuda_allocated_peak_mb")),
                     "CUDA_reserved_MB": num(m.get("cuda_reserved_peak_mb"))})
    return pd.DataFrame(rows)


def not_completed_table(others: Sequence[dict[str, Any]]) -> pd.DataFrame:
    rows = []
    for r in others:
        err = r.get("error") or {}
        msg = (err.get("message") or "").strip().splitlines()
        rows.append({"run": r.get("run_name"), "status": r.get("status"), "model": r.get("model"),
                     "seed": r.get("seed"), "error": (f"{err.get('type', '')}: " if err.get("type") else "")
                     + (msg[0][:160] if msg else ""), "finished_at": r.get("finished_at")})
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------- rendering

def _md(df: pd.DataFrame) -> str:
    if df.empty:
        return "_none_\n"
    cols = [str(c) for c in df.columns]
    esc = lambda v: str(v).replace("|", "\\|").replace("\n", " ")  # noqa: E731
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join(esc(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines) + "\n"


def _tex(df: pd.DataFrame, caption: str) -> str:
    if df.empty:
        return f"% {caption}: none\n"
    tex_esc = lambda v: (str(v).replace("\\", "\\textbackslash{}").replace("&", "\\&").replace("%", "\\%")  # noqa: E731
                         .replace("_", "\\_").replace("#", "\\#").replace("±", "$\\pm$").replace("@", "@"))
    cols = "l" * len(df.columns)
    lines = ["\\begin{table}[t]", "\\centering", f"\\caption{{{tex_esc(caption)}}}", f"\\begin{{tabular}}{{{cols}}}",
             "\\hline", " & ".join(tex_esc(c) for c in df.columns) + " \\\\", "\\hline"]
    lines += [" & ".join(tex_esc(v) for v in row) + " \\\\" for row in df.itertuples(index=False)]
    lines += ["\\hline", "\\end{tabular}", "\\end{table}", ""]
    return "\n".join(lines)


@dataclass
class Leaderboard:
    tables: dict[str, tuple[str, pd.DataFrame]]   # name -> (caption, display table)
    long: pd.DataFrame                             # every number, one per row
    groups: list[Group]
    others: list[dict[str, Any]]


def build(results_dir: Path, ap_set: str = "R40", metrics: Sequence[str] = ("3d", "bev"),
          classes: Sequence[str] | None = None, main: dict[str, str] | None = None,
          recall: dict[str, Any] | None = None, budgets_cpu_min: Sequence[float] = (10, 20, 30)) -> Leaderboard:
    main = main or {"cls": "Car", "metric": "3d", "difficulty": "moderate"}
    recall = recall or {"stage": "pre_nms", "metric": "3d", "iou": 0.7}
    done, others = load_runs(results_dir)
    groups = group_runs(done)
    classes = list(classes) if classes else classes_of(groups)
    tables: dict[str, tuple[str, pd.DataFrame]] = {}
    longs = []
    for metric in metrics:
        disp, lng = ap_table(groups, metric, ap_set, classes)
        tables[f"ap_{metric}"] = (f"{metric.upper()} AP ({ap_set}, %): mean ± sd over seeds [mean bootstrap 95 % "
                                  f"interval over val frames]", disp)
        longs.append(lng)
    disp, lng = efficiency_table(groups)
    disp = add_runtime_columns(disp, [row_key(str(g.runs[0].get("model")), _segmented(g.runs[0])) for g in groups],
                               results_dir)
    tables["efficiency"] = ("Efficiency at batch 1 (device as measured; FLOPs via FlopCounterMode)", disp)
    longs.append(lng)
    disp, lng = recall_table(groups, recall["stage"], recall["metric"], recall["iou"])
    tables["recall"] = (f"RoI recall (%) vs number of RoIs K ({recall['stage']}, {recall['metric']} IoU "
                        f"{recall['iou']})", disp)
    longs.append(lng)
    two_stage = [g for g in groups if any(_dig(r, "recall", "rois") for r in g.runs)]
    if two_stage:   # the paper's recall against RoIs: the first K RoIs of two-stage detectors
        disp, lng = recall_table(two_stage, "rois", recall["metric"], recall["iou"])
        tables["recall_rois"] = (f"Recall (%) among a two-stage detector's first K RoIs ({recall['metric']} IoU "
                                 f"{recall['iou']})", disp)
        longs.append(lng)
    rois_ap = rois_ap_table(groups, main, ap_set)
    if not rois_ap.empty:
        tables["ap_vs_rois"] = (f"{main['cls']} {main['metric']} {main['difficulty']} ({ap_set}) when the second stage "
                                f"refines only the first K RoIs (python -m bench.eval ... num_rois=K)", rois_ap)
    for name, df in ablation_tables(groups, main, ap_set).items():
        tables[name] = (f"Ablation {name.removeprefix('ablation_')} ({ap_set}, %)", df)
    tables["noise"] = (f"Which differences are real: {main['cls']} {main['metric']} {main['difficulty']} "
                       f"({ap_set}); real only when |A - B| exceeds both rows' noise half-widths combined",
                       noise_table(groups, main, ap_set))
    tables["curves"] = (f"Learning curves: {main['cls']} {main['metric']} {main['difficulty']} ({ap_set}) on the val "
                        f"split during training, mean over seeds; plateau: every seed's curve had stopped improving "
                        f"beyond its bootstrap noise (bench.loop.curve)", curves_table(groups, main, ap_set))
    tables["equal_budget"] = (f"{main['cls']} {main['metric']} {main['difficulty']} ({ap_set}) at equal training "
                              f"compute: the last evaluation within B CPU-minutes of training (all cores, "
                              f"evaluations excluded); '-': a run trained less than B",
                              equal_budget_table(groups, main, ap_set, budgets_cpu_min))
    profiles = profile_table(results_dir)
    if not profiles.empty:
        tables["profiles"] = ("Profiles without training (python -m bench.profile; device as measured)", profiles)
    tables["not_completed"] = ("Runs not completed (left out of every table above)", not_completed_table(others))
    long = pd.concat([x for x in longs if not x.empty], ignore_index=True) if any(not x.empty for x in longs) \
        else pd.DataFrame()
    return Leaderboard(tables, long, groups, others)


def commands_of(lb: Leaderboard) -> list[str]:
    """The distinct training commands behind the rows (from each run's metrics.json), each with
    the commits its runs recorded: a command that names no preset means the defaults of its
    commit (the main job's defaults changed on 2026-12-22, configs/train.yaml)."""
    seen: dict[str, dict[str, None]] = {}
    for g in lb.groups:
        for r in g.runs:
            cmd = r.get("command")
            key = " ".join(cmd) if cmd else "python -m bench.train " + " ".join(r.get("overrides", []))
            git = r.get("git") or {}
            commit = (git.get("commit") or "unknown")[:7] + (" (dirty)" if git.get("dirty") else "")
            seen.setdefault(key, {})[commit] = None
    return [f"{c}   # at {', '.join(commits)}" for c, commits in seen.items()]


def render_markdown(lb: Leaderboard, title: str, command: str) -> str:
    parts = [f"# {title}\n", f"Regenerate this file: `{command}`\n",
             f"{sum(len(g.runs) for g in lb.groups)} completed run(s) in {len(lb.groups)} configuration(s); "
             f"{len(lb.others)} run(s) not completed (listed at the end).\n"]
    cmds = commands_of(lb)
    if cmds:
        parts.append("Training commands behind the rows:\n\n"
                     + "\n".join(f"    {c}" for c in cmds) + "\n")
    for name, (caption, df) in lb.tables.items():
        parts.append(f"## {name}\n\n{caption}\n\n{_md(df)}")
    return "\n".join(parts)


def render_latex(lb: Leaderboard, title: str, command: str) -> str:
    head = f"% {title} - generated by: {command}\n"
    return head + "\n".join(_tex(df, f"{name}: {caption}") for name, (caption, df) in lb.tables.items())


def render_csv(lb: Leaderboard) -> str:
    return lb.long.to_csv(index=False)


# ----------------------------------------------------------------------------- plots

_MARKERS = "osD^v<>ph*"


def _style(i: int) -> dict[str, Any]:
    """Colour and marker of the i-th row: ten colours, then the next marker, so that up to 100
    rows stay apart in a legend."""
    return {"color": f"C{i % 10}", "marker": _MARKERS[(i // 10) % len(_MARKERS)]}


def plot_labels(groups: Sequence[Group]) -> dict[str, str]:
    """Legend labels by group key: each label without the overrides that every row shares and
    without display-only ones (``train.progress``), so that a legend of forty rows stays
    readable; the tables keep the full labels. Labels that would then read alike stay whole."""
    words = {g.key: g.label.split(" ") for g in groups}
    shared = set.intersection(*(set(w[1:]) for w in words.values())) if len(words) > 1 else set()
    short = {k: " ".join([w[0]] + [x for x in w[1:] if x not in shared and not x.startswith("train.progress=")])
             for k, w in words.items()}
    clashes = {v for v in short.values() if list(short.values()).count(v) > 1}
    return {g.key: g.label if short[g.key] in clashes else short[g.key] for g in groups}


def plot_recall(lb: Leaderboard, path: Path, stage: str, metric: str, iou: float) -> Path | None:
    matplotlib.use("Agg", force=False)

    key = f"{float(iou):g}"
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    drawn, names = 0, plot_labels(lb.groups)
    for i, g in enumerate(lb.groups):
        ks = _dig(g.runs[0], "recall", "ks")
        curves = [_dig(r, "recall", stage, metric, key) for r in g.runs]
        curves = [c for c in curves if c]
        if not ks or not curves:
            continue
        mean = [100 * statistics.fmean(c[j] for c in curves) for j in range(len(ks))]
        ax.plot(ks, mean, ms=3, label=f"{names[g.key]} (n={len(curves)})", **_style(i))
        drawn += 1
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xscale("log")
    ax.set_xlabel("number of RoIs K")
    ax.set_ylabel(f"recall (%) at {metric} IoU {iou}")
    ax.set_title(f"RoI recall ({stage})", fontsize=9)
    return _save_figure(fig, ax, path)


def _save_figure(fig: Any, ax: Any, path: Path) -> Path:
    """Grid, legend and layout shared by the leaderboard's plots, then an atomic PNG write. The
    legend goes below the axes, one row a line: inside them, a leaderboard of forty rows hid its
    data (and its labels ran off the figure) until 2026-12-25."""
    ax.grid(alpha=0.3)
    fig.tight_layout()
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="upper left", bbox_to_anchor=(0.0, 0.0), fontsize=6, frameon=False)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)
    return path


def plot_ap_fps(lb: Leaderboard, path: Path, main: dict[str, str], ap_set: str) -> Path | None:
    matplotlib.use("Agg", force=False)

    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    devices, drawn, names = set(), 0, plot_labels(lb.groups)
    for i, g in enumerate(lb.groups):
        s = ap_stat(g, main["cls"], main["metric"], ap_set, main["difficulty"])
        fps = _speed_stat(g, "speed", "fps")
        if s.mean is None or fps.mean is None:
            continue
        devices |= {str(_dig(r, "speed", "device")) for r in g.runs}
        yerr = [[s.mean - s.lo], [s.hi - s.mean]] if s.lo is not None else None
        ax.errorbar([fps.mean], [s.mean], yerr=yerr, xerr=[[fps.sd or 0], [fps.sd or 0]], linestyle="none",
                    capsize=3, label=names[g.key], **_style(i))
        drawn += 1
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel(f"FPS at batch 1 on {', '.join(sorted(devices))}")
    ax.set_ylabel(f"{main['cls']} {main['metric']} AP {main['difficulty']} ({ap_set}, %)")
    return _save_figure(fig, ax, path)


def plot_curves(lb: Leaderboard, path: Path, main: dict[str, str], ap_set: str) -> Path | None:
    """The main figure against epoch and against training CPU minutes, one line per run (a row's
    seeds share a colour; dashed: that run had not reached a plateau)."""
    matplotlib.use("Agg", force=False)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), dpi=110, sharey=True)
    drawn, names = 0, plot_labels(lb.groups)
    for i, g in enumerate(lb.groups):
        for j, r in enumerate(g.runs):
            pts = [p for p in r.get("curve") or []
                   if _dig(p, "ap", main["cls"], main["metric"], ap_set, main["difficulty"]) is not None]
            if not pts:
                continue
            y = [_dig(p, "ap", main["cls"], main["metric"], ap_set, main["difficulty"]) for p in pts]
            style = "-" if _dig(r, "stop", "plateau_reached") is True else "--"
            label = f"{names[g.key]} ({plateau_mark(g)})" if j == 0 else None
            for ax, key, scale in ((axes[0], "epoch", 1.0), (axes[1], "train_cpu_s", 1 / 60)):
                ax.plot([p[key] * scale for p in pts], y, style, ms=2, label=label, **_style(i))
            drawn += 1
    if not drawn:
        plt.close(fig)
        return None
    axes[0].set_xlabel("epoch")
    axes[1].set_xlabel("training CPU time (min, all cores)")
    axes[0].set_ylabel(f"{main['cls']} {main['metric']} AP {main['difficulty']} ({ap_set}, %)")
    axes[1].grid(alpha=0.3)
    return _save_figure(fig, axes[0], path)


# ----------------------------------------------------------------------------- outputs

def write_all(lb: Leaderboard, out_dir: Path, title: str, command: str, main: dict[str, str], ap_set: str,
              recall: dict[str, Any]) -> dict[str, Path]:
    """Write leaderboard.{md,tex,csv}, tables/<name>.csv and the plots; returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"md": out_dir / "leaderboard.md", "latex": out_dir / "leaderboard.tex", "csv": out_dir / "leaderboard.csv"}
    atomic_write_text(paths["md"], render_markdown(lb, title, command))
    atomic_write_text(paths["latex"], render_latex(lb, title, command))
    atomic_write_text(paths["csv"], render_csv(lb))
    for name, (_, df) in lb.tables.items():
        atomic_write_text(out_dir / "tables" / f"{name}.csv", df.to_csv(index=False))
    for key, p in (("recall_png", plot_recall(lb, out_dir / "recall_vs_k.png", recall["stage"], recall["metric"],
                                              recall["iou"])),
                   ("ap_fps_png", plot_ap_fps(lb, out_dir / "ap_vs_fps.png", main, ap_set)),
                   ("curves_png", plot_curves(lb, out_dir / "curves.png", main, ap_set))):
        if p is not None:
            paths[key] = p
    return paths


def run_row_markdown(record: dict[str, Any], ap_set: str = "R40") -> str:
    """The leaderboard row of one run (printed at the end of ``python -m bench.train``); a
    segmentation run's row has its per-class IoU and mIoU instead of AP."""
    if record.get("segmentation"):
        seg = record["segmentation"]
        cells = {"run": record.get("run_name"), "status": record.get("status"),
                 **{f"IoU {c}": "-" if v is None else f"{v:.1f}" for c, v in seg["iou"].items()},
                 "mIoU": "-" if seg["miou"] is None else f"{seg['miou']:.1f}",
                 "FPS": f"{_dig(record, 'speed', 'fps'):.1f}" if _dig(record, "speed", "fps") else "-",
                 "device": str(_dig(record, "speed", "device"))}
        return "Segmentation row (val points, %):\n" + _md(pd.DataFrame([cells]))
    g = Group(record.get("config_key", ""), record.get("group") or record.get("model", "?"), [record])
    cells = {"run": record.get("run_name"), "status": record.get("status")}
    for metric in ("3d", "bev"):
        for d in DIFFS:
            cells[f"Car {metric.upper()} {d}"] = ap_stat(g, "Car", metric, ap_set, d).text()
    cells["FPS"] = f"{_dig(record, 'speed', 'fps'):.1f}" if _dig(record, "speed", "fps") else "-"
    cells["device"] = str(_dig(record, "speed", "device"))
    return f"Leaderboard row ({ap_set}, %):\n" + _md(pd.DataFrame([cells]))
