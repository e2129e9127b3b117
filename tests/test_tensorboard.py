"""TensorBoard event files of the training loop (bench.loop.tensorboard), read back."""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from bench.loop import engine

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(importlib.util.find_spec("tensorboard") is None,
                                reason="tensorboard not installed (pip install tensorboard)")


def _scalars(log_dir: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


class _Batch:
    """What the loop reads of a :class:`bench.data.Batch` (no voxels prepared in a loader)."""

    def __init__(self, x: torch.Tensor, y: torch.Tensor) -> None:
        self.points, self.boxes, self.labels, self.voxels = x, y, None, None

    def to(self, device: str) -> _Batch:
        return self

    def __len__(self) -> int:
        return len(self.points)


class _Toy(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(3, 1)

    def loss(self, x: torch.Tensor, y: torch.Tensor, _labels: object) -> dict[str, torch.Tensor]:
        mse = ((self.lin(x) - y) ** 2).mean()
        l1 = (self.lin(x) - y).abs().mean()
        return {"loss": mse + l1, "mse": mse, "l1": l1}


def test_loop_writes_every_term_lr_grad_norm_and_throughput(tmp_path: Path) -> None:
    from bench.loop.tensorboard import TensorBoardLogger

    torch.manual_seed(0)
    model = _Toy()
    batches = [_Batch(torch.randn(4, 3), torch.randn(4, 1)) for _ in range(5)]
    opt, sched = engine.build_optimizer(model, lr=0.01, weight_decay=0.0, total_steps=5)
    norms: list[float] = []
    tb = TensorBoardLogger(tmp_path / "run", world_size=2)

    def on_step(step, losses, lr, grad_norm, frames, seconds):
        norms.append(grad_norm)
        tb.on_step(step, losses, lr, grad_norm, frames, seconds)

    lrs = []
    for _ in range(5):
        lrs.append(opt.param_groups[0]["lr"])
        sched.step()
    opt, sched = engine.build_optimizer(model, lr=0.01, weight_decay=0.0, total_steps=5)
    res = engine.train_one_epoch(model, batches, opt, sched, device="cpu", epoch=0, num_batches=5, grad_clip=None,
                                 progress=False, on_step=on_step)
    ap = {"Car": {"3d": {"R40": {"easy": 10.0, "moderate": 7.5, "hard": 5.0}}}, "Cyclist": None,
          "intervals": {"Car": {"3d": {"R40": {"easy": [9.0, 11.0]}}}}, "meta": {"frames": 3}}
    recall = {"ks": [10, 20], "ious": [0.5], "pre_nms": {"bev": {"0.5": [0.25, 0.5]}}}
    tb.on_evaluation(res.step, ap, recall)
    tb.close()
    s = _scalars(tmp_path / "run" / "tensorboard")
    assert [st for st, _ in s["train/loss"]] == [1, 2, 3, 4, 5]
    assert {"train/loss", "train/mse", "train/l1", "train/lr", "train/grad_norm", "train/samples_per_s"} <= set(s)
    # the sum of the logged terms is the logged total, and their mean the epoch's
    assert sum(v for _, v in s["train/loss"]) / 5 == pytest.approx(res.mean_loss, rel=1e-5)
    assert [v for _, v in s["train/lr"]] == pytest.approx(lrs, rel=1e-6)
    assert [v for _, v in s["train/grad_norm"]] == pytest.approx(norms, rel=1e-5) and all(n > 0 for n in norms)
    assert all(v > 0 for _, v in s["train/samples_per_s"])
    assert s["eval/AP_R40/Car/3d/moderate"] == [(5, 7.5)]
    assert s["eval/recall_pre_nms/bev_iou0.5/K20"] == [(5, 0.5)]
    assert not any("Cyclist" in t or "intervals" in t or "meta" in t for t in s)


def test_setting_is_checked() -> None:
    from bench.loop.tensorboard import tensorboard_enabled

    assert tensorboard_enabled("auto") is True and tensorboard_enabled(False) is False
    with pytest.raises(ValueError, match="log.tensorboard='yes'"):
        tensorboard_enabled("yes")


@pytest.mark.slow
def test_train_run_folder_holds_events_matching_metrics_json(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    results = tmp_path / "results"
    proc = subprocess.run([sys.executable, "-m", "bench.train", "model=pointpillars_cpu", "train=smoke", "dataset=synth_tiny",
                           f"data_dir={tmp_path / 'data'}", f"results_dir={results}", "threads=1",
                           "eval.bootstrap=0"], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run = results / "runs" / "pointpillars_cpu_synth_tiny_s0__eval.bootstrap=0,train=smoke"
    rec = json.loads((run / "metrics.json").read_text())
    s = _scalars(run / "tensorboard")
    n = rec["train"]["iterations"]
    assert [st for st, _ in s["train/loss"]] == list(range(1, n + 1))
    car = rec["ap"]["Car"]["3d"]["R40"]["moderate"]
    assert s["eval/AP_R40/Car/3d/moderate"] == [(n, pytest.approx(car, abs=1e-4))]
    assert {t.split("/")[0] for t in s} == {"train", "eval"} and any(t.startswith("eval/recall_") for t in s)
