"""The loop's parts on toy inputs: checkpoints, atomic writes, seeding, one-cycle, NaN stop,
signal handling, and the command-line checks that list valid keys and choices."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from bench.data.types import Batch
from bench.io_atomic import atomic_write_json
from bench.loop import checkpoint as ckpt
from bench.loop import engine
from bench.loop.config import check_overrides
from bench.loop.signals import StopRequest

REPO = Path(__file__).resolve().parents[1]
CONFIGS = str(REPO / "configs")


class ToyDetector(nn.Module):
    """loss = mean squared weight error; NaN from call ``nan_at`` on (1-based)."""

    def __init__(self, nan_at: int | None = None) -> None:
        super().__init__()
        self.w = nn.Parameter(torch.ones(3))
        self.calls, self.nan_at = 0, nan_at

    def loss(self, points, boxes, labels):
        self.calls += 1
        loss = ((self.w - points[0][:, :3].mean(0)) ** 2).sum()
        if self.nan_at is not None and self.calls >= self.nan_at:
            loss = loss * float("nan")
        return {"loss": loss, "loss_sq": loss.detach()}


def toy_batches(n: int) -> list[Batch]:
    g = torch.Generator().manual_seed(0)
    return [Batch([f"{i:06d}"], [torch.rand(5, 4, generator=g)], [torch.zeros(0, 7)], [torch.zeros(0, dtype=torch.long)])
            for i in range(n)]


def test_nonfinite_loss_names_iteration_and_keeps_last_good_checkpoint(tmp_path: Path) -> None:
    model = ToyDetector(nan_at=3)
    opt, sched = engine.build_optimizer(model, lr=0.01, weight_decay=0.0, total_steps=10)
    ckpt.save(tmp_path, {"model": model.state_dict()}, ckpt.Position(1, 0, 5))
    before = model.w.detach().clone()
    with pytest.raises(engine.NonFiniteLoss, match=r"iteration 8 \(epoch 2, batch 3\)"):
        engine.train_one_epoch(model, toy_batches(4), opt, sched, device="cpu", epoch=1, num_batches=4, step=5,
                               progress=False)
    assert torch.isfinite(model.w).all() and not torch.equal(model.w, before)  # 2 good steps, no NaN step
    assert ckpt.latest(tmp_path).name == "epoch_001.pt"


def test_checkpoints_prune_and_pointer(tmp_path: Path) -> None:
    for e in (1, 2, 3):
        ckpt.save(tmp_path, {"x": e}, ckpt.Position(e, 0, 10 * e), keep=2)
    assert sorted(p.name for p in tmp_path.glob("*.pt")) == ["epoch_002.pt", "epoch_003.pt"]
    ckpt.save(tmp_path, {"x": 3.5}, ckpt.Position(3, 4, 34), keep=2)
    assert ckpt.latest(tmp_path).name == "interrupt.pt"
    assert ckpt.load(ckpt.latest(tmp_path))["batch"] == 4
    ckpt.save(tmp_path, {"x": 4}, ckpt.Position(4, 0, 40), keep=2)
    assert not (tmp_path / "interrupt.pt").exists()
    assert json.loads((tmp_path / "latest.json").read_text()) == {"file": "epoch_004.pt", "epoch": 4, "batch": 0,
                                                                  "step": 40}


def test_interrupted_json_write_leaves_previous_file(tmp_path: Path) -> None:
    path = tmp_path / "metrics.json"
    atomic_write_json(path, {"status": "running"})
    with pytest.raises(TypeError):
        atomic_write_json(path, {"status": "completed", "bad": object()})  # fails mid-serialisation
    assert json.loads(path.read_text()) == {"status": "running"}
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]  # no temp file left behind
    atomic_write_json(path, {"ap": float("nan")})
    assert json.loads(path.read_text()) == {"ap": None}  # strict JSON: NaN becomes null


def test_epoch_sampler_depends_on_seed_and_epoch_and_resumes_at_offset() -> None:
    full = list(engine.EpochSampler(20, seed=3, epoch=1, shuffle=True))
    assert sorted(full) == list(range(20))
    assert full == list(engine.EpochSampler(20, seed=3, epoch=1, shuffle=True))
    assert full != list(engine.EpochSampler(20, seed=3, epoch=2, shuffle=True))
    assert full != list(engine.EpochSampler(20, seed=4, epoch=1, shuffle=True))
    assert list(engine.EpochSampler(20, seed=3, epoch=1, shuffle=True, start=6)) == full[6:]
    assert list(engine.EpochSampler(5, seed=3, epoch=1, shuffle=False)) == [0, 1, 2, 3, 4]


def test_one_cycle_adamw_schedule() -> None:
    model = ToyDetector()
    opt, sched = engine.build_optimizer(model, lr=0.003, weight_decay=0.01, total_steps=100)
    assert isinstance(opt, torch.optim.AdamW)
    lrs, betas = [], []
    for _ in range(100):
        lrs.append(opt.param_groups[0]["lr"])
        betas.append(opt.param_groups[0]["betas"][0])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(0.0003) and max(lrs) == pytest.approx(0.003, rel=1e-3)
    assert 35 <= lrs.index(max(lrs)) <= 45  # peak at pct_start 0.4
    assert lrs[-1] < 1e-6 and betas[0] == pytest.approx(0.95) and min(betas) == pytest.approx(0.85, abs=1e-3)


def test_stop_request_turns_sigterm_into_a_flag() -> None:
    with StopRequest() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.requested and stop.signum == signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_train_one_epoch_stops_on_request_after_the_step() -> None:
    model = ToyDetector()
    opt, sched = engine.build_optimizer(model, lr=0.01, weight_decay=0.0, total_steps=10)
    stop = StopRequest()
    stop.signum = signal.SIGINT
    res = engine.train_one_epoch(model, toy_batches(4), opt, sched, device="cpu", epoch=0, num_batches=4, stop=stop,
                                 progress=False)
    assert (res.batches_done, res.step, res.stopped) == (1, 1, True)
    assert math.isfinite(res.mean_loss)


def test_unknown_keys_list_the_valid_ones() -> None:
    msg = check_overrides(CONFIGS, "train", ["train=smoke", "trian.epochs=3"])
    assert msg and "'trian'" in msg and "train" in msg.split("valid keys there:")[1] and "seed" in msg
    msg = check_overrides(CONFIGS, "train", ["train.epoch=3"])
    assert msg and "epochs" in msg and "batch_size" in msg
    assert check_overrides(CONFIGS, "train", ["train.epochs=3", "model=pillarbin_cpu", "seed=0,1"]) is None
    assert check_overrides(CONFIGS, "train", ["+train.new_key=1"]) is None  # explicit additions pass


def test_cli_unknown_key_and_unknown_model_fail_at_start_with_choices(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    run = lambda *a: subprocess.run([sys.executable, "-m", "bench.train", *a, f"results_dir={tmp_path}"],  # noqa: E731
                                    cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    bad_key = run("train.epoch=3")
    assert bad_key.returncode == 2 and "valid keys there:" in bad_key.stderr and "epochs" in bad_key.stderr
    bad_model = run("model=nope")
    assert bad_model.returncode != 0
    assert "pointpillars_cpu" in bad_model.stderr and "pillarbin_cpu" in bad_model.stderr
    assert not (tmp_path / "runs").exists()  # nothing was started


def test_loader_failure_after_a_stop_request_stops_cleanly() -> None:
    """A signal that reaches the loader's workers too (process group) fails the next fetch; with
    the stop requested that is a clean stop at the last finished step, otherwise an error."""
    model = ToyDetector()
    opt, sched = engine.build_optimizer(model, lr=0.01, weight_decay=0.0, total_steps=10)
    stop = StopRequest()

    def loader(signal_first: bool):
        yield toy_batches(1)[0]
        if signal_first:
            stop.signum = signal.SIGTERM
        raise RuntimeError("DataLoader worker (pid 1) is killed by signal: Terminated.")

    res = engine.train_one_epoch(model, loader(True), opt, sched, device="cpu", epoch=0, num_batches=4, stop=stop,
                                 progress=False)
    assert (res.batches_done, res.stopped) == (1, True)
    stop.signum = None
    with pytest.raises(RuntimeError, match="killed by signal"):
        engine.train_one_epoch(model, loader(False), opt, sched, device="cpu", epoch=0, num_batches=4, stop=stop,
                               progress=False)


def test_run_name_suffix_of_a_long_override_fits_a_folder_name() -> None:
    """An override naming a file deep in a run folder would make a run name over the 255 bytes a
    folder name may have: the suffix is cut and hashed, short suffixes stay readable and whole."""
    from bench.configs import RUN_SUFFIX_MAX, run_suffix

    assert run_suffix("") == ""
    assert run_suffix("model/head=center,seed=1") == "__model.head=center,seed=1"
    deep = "dataset.paint.checkpoint=results/x/segmentation/runs/" + "seg_pillar_cpu_s0__eval.every=null," * 6 + "e.pt"
    a, b = run_suffix(deep + ",eval.every=1"), run_suffix(deep + ",eval.every=2")
    assert len(a) <= RUN_SUFFIX_MAX and a != b and a.startswith("__dataset.paint.checkpoint=results.x.")


def test_main_job_defaults_are_the_benchmark_recipe_plus_one_epoch_and_the_speed_options() -> None:
    """`python -m bench.train` = SECOND-lite with train=quickstart, which differs from the
    leaderboard's train=cpu only in its name, one more epoch and the two step-time options."""
    from bench import api

    main, bench_recipe = api.compose("train", []), api.compose("train", ["train=cpu"])
    assert main.model.name == "second_lite_cpu" and main.train.name == "quickstart"
    q, c = dict(main.train), dict(bench_recipe.train)
    changed = {k for k in q if q[k] != c[k]}
    assert changed == {"name", "epochs", "speed"}
    assert (q["epochs"], c["epochs"]) == (6, 5)
    assert dict(q["speed"]) == {"bf16_stages": "auto", "channels_last": True, "batch_targets": False,
                                "prepare_in_loader": False}
    assert list(c["speed"]["bf16_stages"]) == [] and c["speed"]["channels_last"] is False


def test_a_committed_command_with_train_cpu_gives_its_runs_config_key() -> None:
    """Commands recorded before the main job's defaults changed name no train= preset; with
    train=cpu added they must compose to the config key their committed run recorded (so reruns
    average with it on the leaderboard, results/leaderboard_synth_10hz/README.md)."""
    from omegaconf import OmegaConf

    from bench import api
    from bench.loop.config import config_group_key

    run = REPO / "results" / "leaderboard_synth_10hz" / "runs" / (
        "pointpillars_cpu_synth_hdl64_10hz_s2__eval.every=2,train.max_epochs=20,train.progress=false,"
        "train.until_plateau=true")
    rec = json.loads((run / "metrics.json").read_text())
    assert not any(o.startswith("train=") for o in rec["overrides"])
    key = lambda *extra: config_group_key(OmegaConf.to_container(  # noqa: E731
        api.compose("train", [*rec["overrides"], *extra]), resolve=True))
    assert key("train=cpu") == rec["config_key"]
    assert key() != rec["config_key"]   # today's default preset is another recipe


def test_resume_refuses_a_checkpoint_of_another_configuration_or_seed(tmp_path: Path) -> None:
    from omegaconf import OmegaConf

    from bench import distributed as D
    from bench.loop.curve import LearningCurve, MetricKey, Settings
    from bench.loop.run import _Optimization, _restore

    cfg = OmegaConf.create({"resume": True, "seed": 1, "eval": {"every": None}, "train": {
        "lr": 1e-3, "weight_decay": 0.01, "betas": [0.9, 0.99], "pct_start": 0.4, "div_factor": 10,
        "final_div_factor": 100, "moms": [0.95, 0.85], "amp": False, "amp_dtype": "float16"}})
    model = ToyDetector()
    opt = _Optimization.build(cfg.train, model, total_steps=4, device="cpu")
    lc = LearningCurve(Settings(None, MetricKey("Car", "3d", "R40", "moderate"), False, 2, 3, 0.0))
    saved = ckpt.save(tmp_path, {"model": model.state_dict(), "optimizer": opt.optimizer.state_dict(),
                                 "scheduler": opt.scheduler.state_dict(), "rng": None, "curve": lc.state(),
                                 "meta": {"config_key": "key-a", "seed": 1}}, ckpt.Position(1, 0, 2))
    state = ckpt.load(saved)
    ctx = D.DistContext(device="cpu")
    with pytest.raises(RuntimeError, match="another configuration.*key key-a, seed 1.*this run: key-b, seed 1"):
        _restore(state, saved, cfg, "key-b", model, opt, lc, ctx)
    cfg.seed = 2
    with pytest.raises(RuntimeError, match=r"epoch_001\.pt was written by another configuration"):
        _restore(state, saved, cfg, "key-a", model, opt, lc, ctx)
    cfg.seed = 1
    resumed = _restore(state, saved, cfg, "key-a", model, opt, lc, ctx)
    assert (resumed.pos.epoch, resumed.pos.step, resumed.rng) == (1, 2, None)   # an epoch boundary: no RNG
    assert resumed.record == {"epoch": 1, "batch": 0, "step": 2, "file": "epoch_001.pt"}


def test_epoch_log_says_how_long_to_the_last_epoch() -> None:
    """The pace so far times the epochs left, rounded up; nothing after the last epoch."""
    from bench.loop.run import _to_go

    assert _to_go(120.0, 2, 4, 6) == "; about 4 min to epoch 6"
    assert _to_go(61.0, 1, 1, 20) == "; about 2 min to epoch 20"
    assert _to_go(600.0, 6, 0, 6) == ""
