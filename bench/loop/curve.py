"""Learning curves: the val split scored during training, the best checkpoint, the plateau rule.

With ``eval.every=N`` the loop (:func:`bench.loop.run.fit`) scores the val split after every N-th
epoch exactly as the final evaluation does (same predictor, frames, bootstrap seed), and the
final evaluation adds the last point. Each point (:func:`make_point`) holds the epoch, the
optimizer step, the training wall and CPU time so far, the epoch's mean losses, AP of every class
(BEV and 3D, R11 and R40, with bootstrap intervals) and the pre-NMS RoI recall. The points go
into ``metrics.json`` (``curve``), ``curve.csv`` (:func:`write_csv`) and ``curve.png``
(:func:`plot`: the AP against epoch, training wall time and training CPU time).

One figure, ``eval.metric`` (e.g. ``Car.3d.R40.moderate``), ranks the points: the best one's
weights are kept as ``checkpoints/best.pt``, and the plateau rule (:func:`plateau`) reads it:

    with k = ``train.patience`` and n > k evaluations, let b be the best value among the first
    n - k (h its bootstrap 95 % half-width) and r the best of the last k; the curve is at a
    plateau when r - b <= max(h, ``train.plateau_min_delta``): the last k evaluations did not
    improve on the earlier best by more than its noise.

Only evaluations in the annealed half of the one-cycle schedule are judged: after epoch
(1 + ``train.pct_start``) / 2 x ``train.max_epochs`` (epoch 14 of 20, 28 of 40 at the default
0.4), where the cosine decay has brought the learning rate to about half its peak. Before that,
AP swings between evaluations by more than its bootstrap noise: near zero while the rate rises
(VoxelNet seed 2 of the 20-epoch leaderboard recipe: 3.90, 0.42, 4.61, 0.85 at epochs 2-8), and
up and down at the peak (Pillar-Bin with a 40-epoch cap: 14.59, 21.73, 38.42, 21.62, 15.88 at
epochs 18-26); judging those points stopped both runs long before their schedules annealed.

``train.until_plateau=true`` stops training at the first plateau (or at ``train.max_epochs``).

Training time excludes the evaluations; CPU time is the process's user + system time plus that
of its finished children (the DataLoader workers of each epoch), summed over ranks under torchrun.
"""
from __future__ import annotations

import csv
import io
import logging
import resource
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import matplotlib
import matplotlib.pyplot as plt

from bench.io_atomic import atomic_path, atomic_write_text

log = logging.getLogger(__name__)

AP_METRICS = ("bev", "3d")
AP_SETS = ("R11", "R40")
DIFFICULTIES = ("easy", "moderate", "hard")
METRIC_CHOICES = ("bbox", "aos", "bev", "3d")


# ----------------------------------------------------------------------------- the chosen figure

@dataclass(frozen=True)
class MetricKey:
    """One AP figure of the evaluation JSON: class, metric, AP set and difficulty."""

    cls: str
    metric: str
    ap_set: str
    difficulty: str

    @property
    def name(self) -> str:
        return f"{self.cls}.{self.metric}.{self.ap_set}.{self.difficulty}"

    def value(self, ap: Mapping[str, Any]) -> tuple[float | None, list[float] | None]:
        """(AP, bootstrap [low, high] or None) of this figure in a ``bench.eval.kitti_ap`` result."""
        v = _dig(ap, self.cls, self.metric, self.ap_set, self.difficulty)
        iv = _dig(ap, "intervals", self.cls, self.metric, self.ap_set, self.difficulty)
        return (None if v is None else float(v)), (list(iv) if iv else None)


def parse_metric(text: str, class_names: Sequence[str]) -> MetricKey:
    """``"Car.3d.R40.moderate"`` -> :class:`MetricKey`; a bad part is named with the valid choices."""
    parts = str(text).split(".")
    if len(parts) != 4:
        raise ValueError(f"eval.metric={text!r}: expected CLASS.METRIC.SET.DIFFICULTY, e.g. Car.3d.R40.moderate")
    cls, metric, ap_set, diff = parts
    for what, got, valid in (("class", cls, tuple(class_names)), ("metric", metric, METRIC_CHOICES),
                             ("AP set", ap_set, AP_SETS), ("difficulty", diff, DIFFICULTIES)):
        if got not in valid:
            raise ValueError(f"eval.metric={text!r}: {what} {got!r} is not one of {', '.join(valid)}")
    return MetricKey(cls, metric, ap_set, diff)


def _dig(obj: Any, *keys: str) -> Any:
    for k in keys:
        if not isinstance(obj, Mapping) or k not in obj:
            return None
        obj = obj[k]
    return obj


# ----------------------------------------------------------------------------- clock

def cpu_seconds() -> float:
    """User + system CPU seconds of this process (all threads) and of its finished children."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


@dataclass
class Clock:
    """Cumulative seconds of a run, carried through checkpoints so a resumed run keeps counting."""

    train_wall_s: float = 0.0   # wall time of the training epochs (evaluations excluded)
    train_cpu_s: float = 0.0    # CPU time of the training epochs (all ranks)
    eval_wall_s: float = 0.0    # wall time of the evaluations during training

    def as_dict(self) -> dict[str, float]:
        return {"train_wall_s": self.train_wall_s, "train_cpu_s": self.train_cpu_s, "eval_wall_s": self.eval_wall_s}


# ----------------------------------------------------------------------------- settings and state

@dataclass
class Settings:
    """The learning-curve keys of a run's config (``eval.every``, ``eval.metric``, ``train.*``)."""

    every: int | None
    key: MetricKey
    until_plateau: bool
    max_epochs: int           # the epochs the schedule spans (train.epochs unless until_plateau)
    patience: int
    min_delta: float
    judged_after: float = 0.0  # the plateau rule judges only evaluations after this epoch

    @classmethod
    def from_config(cls, cfg: Any) -> Settings:
        """Read and check the keys; a bad value fails at start naming its key."""
        t, e = cfg.train, cfg.eval
        every = e.get("every")
        if every is not None and (int(every) != every or int(every) < 1):
            raise ValueError(f"eval.every={every}: a number of epochs >= 1, or null for no evaluation during training")
        until = bool(t.get("until_plateau", False))
        if until and every is None:
            raise ValueError("train.until_plateau=true needs eval.every=N: the plateau is read off the evaluations")
        cap = t.get("max_epochs") if until else None
        cap = int(t.epochs) if cap is None else int(cap)
        if cap < 1:
            raise ValueError(f"train.max_epochs={cap}: at least 1")
        patience = int(t.get("patience", 3))
        if patience < 1:
            raise ValueError(f"train.patience={patience}: at least 1 evaluation")
        key = parse_metric(e.get("metric", "Car.3d.R40.moderate"), list(cfg.dataset.class_names))
        # Half-way through the one-cycle decay (bench.loop.engine): the peak is at pct_start.
        judged_after = (1.0 + float(t.get("pct_start", 0.0))) / 2.0 * cap
        return cls(None if every is None else int(every), key, until, cap, patience,
                   float(t.get("plateau_min_delta", 0.0)), judged_after)

    def due(self, epochs_done: int) -> bool:
        """Whether the loop evaluates after ``epochs_done`` epochs (the last one is left to the
        final evaluation, which adds the last point)."""
        return self.every is not None and epochs_done % self.every == 0 and epochs_done < self.max_epochs


@dataclass
class Verdict:
    """What :func:`plateau` found."""

    reached: bool | None      # None: fewer than patience + 1 evaluations, too few to judge
    detail: str
    best_epoch: int | None = None


@dataclass
class LearningCurve:
    """The points so far, each epoch's mean loss terms and the clock (all saved in checkpoints)."""

    settings: Settings
    points: list[dict[str, Any]] = field(default_factory=list)
    parts_history: list[dict[str, float]] = field(default_factory=list)
    clock: Clock = field(default_factory=Clock)

    def state(self) -> dict[str, Any]:
        return {"points": list(self.points), "parts_history": list(self.parts_history), "clock": self.clock.as_dict()}

    def load_state(self, state: Mapping[str, Any] | None) -> None:
        """Restore from a checkpoint's ``curve`` entry (absent in checkpoints of older runs)."""
        state = state or {}
        self.points = list(state.get("points", []))
        self.parts_history = list(state.get("parts_history", []))
        self.clock = Clock(**state.get("clock", {}))

    def evaluated(self, epoch: int) -> bool:
        return any(p["epoch"] == epoch for p in self.points)

    def best(self) -> dict[str, Any] | None:
        """The point with the highest ``eval.metric`` (the earliest among equals)."""
        ranked = [p for p in self.points if p.get("metric") is not None]
        return max(ranked, key=lambda p: (p["metric"], -p["epoch"])) if ranked else None

    def add(self, point: dict[str, Any]) -> bool:
        """Append ``point``; True when it is the new best (strictly above the previous best)."""
        previous = self.best()
        self.points.append(point)
        return previous is None or point["metric"] > previous["metric"]

    def verdict(self) -> Verdict:
        s = self.settings
        return plateau(self.points, s.patience, s.min_delta, s.key.name, s.judged_after)


def plateau(points: Sequence[Mapping[str, Any]], patience: int, min_delta: float = 0.0,
            name: str = "the metric", judged_after: float = 0.0) -> Verdict:
    """The plateau rule of the module docstring over the ``points`` (each with ``epoch``,
    ``metric`` and ``metric_interval``) taken after epoch ``judged_after``."""
    points = [p for p in points if p["epoch"] > judged_after]
    n = len(points)
    if n <= patience:
        after = f" after epoch {judged_after:g} (the annealed half of the schedule)" if judged_after > 0 else ""
        return Verdict(None, f"{n} evaluation(s){after}: a plateau needs more than train.patience={patience}")
    earlier, recent = points[: n - patience], points[n - patience:]
    ref = max(earlier, key=lambda p: (p["metric"], -p["epoch"]))
    top = max(recent, key=lambda p: (p["metric"], -p["epoch"]))
    iv = ref.get("metric_interval")
    half = (iv[1] - iv[0]) / 2 if iv else 0.0
    band = max(half, float(min_delta))
    gain = top["metric"] - ref["metric"]
    best = ref if gain <= 0 else top
    what = (f"{name}: best of the last {patience} evaluations {top['metric']:.2f} (epoch {top['epoch']}) vs "
            f"{ref['metric']:.2f} before (epoch {ref['epoch']}, noise ±{band:.2f})")
    if gain <= band:
        return Verdict(True, f"plateau - {what}: no improvement beyond the noise", best["epoch"])
    return Verdict(False, f"still improving - {what}: +{gain:.2f}", best["epoch"])


# ----------------------------------------------------------------------------- points

def _ap_subset(ap: Mapping[str, Any]) -> dict[str, Any]:
    """BEV and 3D AP (R11, R40) of every class, with their intervals: what a point keeps."""
    out: dict[str, Any] = {}
    classes = [c for c, v in ap.items() if isinstance(v, Mapping) and any(m in v for m in AP_METRICS)
               and c not in ("intervals", "relaxed", "meta")]
    for cls in classes:
        out[cls] = {m: ap[cls][m] for m in AP_METRICS if m in ap[cls]}
    if "intervals" in ap:
        out["intervals"] = {c: {m: ap["intervals"][c][m] for m in AP_METRICS if m in ap["intervals"].get(c, {})}
                            for c in classes if c in ap["intervals"]}
    return out


def make_point(epoch: int, step: int, clock: Clock, losses: Mapping[str, float], scored: Mapping[str, Any],
               key: MetricKey, eval_s: float) -> dict[str, Any]:
    """One curve point (the ``curve`` entries of metrics.json; see bench.loop.metrics).

    Raises:
        ValueError: when ``key`` is null in the evaluation (no ground truth of that class and
            difficulty in the val split), naming ``eval.metric``.
    """
    value, interval = key.value(scored["ap"])
    if value is None:
        raise ValueError(f"eval.metric={key.name} is null in the evaluation at epoch {epoch}: the val split has no "
                         f"ground truth of {key.cls} at {key.difficulty}; choose another eval.metric")
    return {"epoch": int(epoch), "step": int(step), **clock.as_dict(),
            "wall_s": clock.train_wall_s + clock.eval_wall_s, "eval_s": float(eval_s),
            "loss": losses.get("loss"), "losses": dict(losses), "metric": value, "metric_interval": interval,
            "ap": _ap_subset(scored["ap"]), "recall": {"ks": scored["recall"].get("ks"),
                                                        "pre_nms": scored["recall"].get("pre_nms")}}


# ----------------------------------------------------------------------------- files

def _columns(points: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[str], list[str]]:
    """(loss terms, classes, recall series 'metric@iou') present in any point."""
    losses: dict[str, None] = {}
    classes: dict[str, None] = {}
    recall: dict[str, None] = {}
    for p in points:
        losses.update(dict.fromkeys(k for k in p.get("losses", {}) if k != "loss"))
        classes.update(dict.fromkeys(c for c in p.get("ap", {}) if c != "intervals"))
        for metric, per_iou in (_dig(p, "recall", "pre_nms") or {}).items():
            recall.update(dict.fromkeys(f"{metric}@{iou}" for iou in per_iou))
    return list(losses), list(classes), list(recall)


def to_csv(points: Sequence[Mapping[str, Any]]) -> str:
    """One row per point: times, losses, the chosen figure, every class's BEV/3D AP R40 (with
    interval) and R11 moderate, and the pre-NMS recall at each K."""
    losses, classes, recall = _columns(points)
    rows = []
    for p in points:
        row: dict[str, Any] = {k: p.get(k) for k in ("epoch", "step", "train_wall_s", "train_cpu_s", "eval_wall_s",
                                                     "wall_s", "eval_s", "loss")}
        row.update({f"loss.{k}": p.get("losses", {}).get(k) for k in losses})
        iv = p.get("metric_interval") or [None, None]
        row.update({"metric": p.get("metric"), "metric_lo": iv[0], "metric_hi": iv[1]})
        for cls in classes:
            for m in AP_METRICS:
                for d in DIFFICULTIES:
                    civ = _dig(p, "ap", "intervals", cls, m, "R40", d) or [None, None]
                    row[f"{cls}.{m}.R40.{d}"] = _dig(p, "ap", cls, m, "R40", d)
                    row[f"{cls}.{m}.R40.{d}.lo"], row[f"{cls}.{m}.R40.{d}.hi"] = civ
                row[f"{cls}.{m}.R11.moderate"] = _dig(p, "ap", cls, m, "R11", "moderate")
        ks = _dig(p, "recall", "ks") or []
        for series in recall:
            metric, iou = series.split("@")
            vals = _dig(p, "recall", "pre_nms", metric, iou) or []
            row.update({f"recall_pre_nms.{series}.k{k}": v for k, v in zip(ks, vals)})
        rows.append(row)
    header: dict[str, None] = {}
    for r in rows:
        header.update(dict.fromkeys(r))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(header), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def write_csv(path: Path, points: Sequence[Mapping[str, Any]]) -> Path:
    atomic_write_text(path, to_csv(points))
    return path


def plot(path: Path, points: Sequence[Mapping[str, Any]], key: MetricKey, title: str = "",
         best_epoch: int | None = None) -> Path | None:
    """AP against epoch, training wall minutes and training CPU minutes: BEV and 3D R40 at
    ``key``'s difficulty for every class, the chosen figure with its bootstrap band, the best
    point starred. None when there are no points."""
    if not points:
        return None

    matplotlib.use("Agg", force=False)

    _, classes, _ = _columns(points)
    axes_x = (("epoch", 1.0, "epoch"), ("train_wall_s", 1 / 60, "training wall time (min)"),
              ("train_cpu_s", 1 / 60, "training CPU time (min, all cores)"))
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), dpi=110, sharey=True)
    for ax, (xk, scale, xlabel) in zip(axes, axes_x):
        x = [p[xk] * scale for p in points]
        for i, cls in enumerate(classes):
            for m, style in (("3d", "-"), ("bev", "--")):
                y = [_dig(p, "ap", cls, m, "R40", key.difficulty) for p in points]
                if all(v is None for v in y):
                    continue
                ax.plot(x, [float("nan") if v is None else v for v in y], style, marker="o", ms=3, color=f"C{i}",
                        label=f"{cls} {m.upper()} R40 {key.difficulty}")
        ivs = [p.get("metric_interval") for p in points]
        if all(ivs):
            ax.fill_between(x, [iv[0] for iv in ivs], [iv[1] for iv in ivs], color="0.5", alpha=0.2,
                            label=f"{key.name} 95 % bootstrap")
        for p, xv in zip(points, x):
            if p["epoch"] == best_epoch:
                ax.plot([xv], [p["metric"]], "*", ms=12, color="k", label=f"best ({key.name})")
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("AP (%)")
    axes[0].legend(fontsize=6)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path
