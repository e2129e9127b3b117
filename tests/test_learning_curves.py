"""Learning curves (bench.loop.curve): the plateau rule, the config checks, the curve files, the
leaderboard's curve table, and training runs on the tiny synthetic set (in-process, seconds
each) that stop at a forced plateau, keep the best checkpoint, leave the result of training
unchanged, and resume to the same curve."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from bench.loop import curve as C

REPO = Path(__file__).resolve().parents[1]
KEY = C.MetricKey("Car", "3d", "R40", "moderate")


def _point(epoch: int, value: float, half: float = 1.0) -> dict:
    ap = {"Car": {"3d": {"R40": {"easy": value + 5, "moderate": value, "hard": value - 5}, "R11": {"moderate": value}},
                  "bev": {"R40": {"easy": value + 9, "moderate": value + 4, "hard": value}}},
          "intervals": {"Car": {"3d": {"R40": {"moderate": [value - half, value + half]}}}}}
    return {"epoch": epoch, "step": 10 * epoch, "train_wall_s": 60.0 * epoch, "train_cpu_s": 110.0 * epoch,
            "eval_wall_s": 5.0 * epoch, "wall_s": 65.0 * epoch, "eval_s": 5.0, "loss": 1.0 / epoch,
            "losses": {"loss": 1.0 / epoch, "loss_cls": 0.5 / epoch}, "metric": value,
            "metric_interval": [value - half, value + half], "ap": ap,
            "recall": {"ks": [10, 100], "pre_nms": {"3d": {"0.7": [0.2, 0.4]}}}}


# ----------------------------------------------------------------------------- the rule

def test_plateau_rule_compares_the_last_k_with_the_earlier_best_and_its_noise() -> None:
    rising = [_point(e, v) for e, v in enumerate([10, 20, 30, 40], 1)]
    v = C.plateau(rising, patience=2)
    assert v.reached is False and "+20.00" in v.detail
    flat = [_point(e, v) for e, v in enumerate([10, 30, 30.5, 29], 1)]  # +0.5 inside the ±1 of epoch 2
    v = C.plateau(flat, patience=2)
    assert v.reached is True and "epoch 2" in v.detail
    assert C.plateau(flat, patience=2, min_delta=0.4).reached is True
    assert C.plateau([_point(e, v) for e, v in enumerate([10, 30, 31.5], 1)], patience=1).reached is False
    assert C.plateau([_point(e, v) for e, v in enumerate([10, 30, 31.5], 1)], patience=1, min_delta=2).reached is True
    falling = [_point(e, v) for e, v in enumerate([10, 30, 25, 20], 1)]
    assert C.plateau(falling, patience=2).reached is True
    too_few = C.plateau(rising[:2], patience=2)
    assert too_few.reached is None and "train.patience=2" in too_few.detail


def test_plateau_rule_judges_only_the_annealed_half_of_the_schedule() -> None:
    # Pillar-Bin seed 0 with a 40-epoch cap (the leaderboard's 2026-12-24 run): AP swings at the
    # one-cycle peak; judging every point after the warm-up, the rule stopped it at epoch 28.
    swings = [_point(e, v, half=5.5) for e, v in zip(range(18, 30, 2), (14.59, 21.73, 38.42, 21.62, 15.88, 26.89))]
    assert C.plateau(swings, patience=3).reached is True
    v = C.plateau(swings, patience=3, judged_after=28.0)
    assert v.reached is None and "after epoch 28 (the annealed half" in v.detail
    tail = swings + [_point(e, v, half=4.0) for e, v in zip(range(30, 42, 2), (50.0, 62.0, 70.0, 74.0, 75.0, 74.5))]
    v = C.plateau(tail[:10], patience=3, judged_after=28.0)  # 30 against 32-36: still improving
    assert v.reached is False and "epoch 30" in v.detail and "+24.00" in v.detail
    v = C.plateau(tail, patience=3, judged_after=28.0)      # 34 (70 +- 4) against 36-40 (75.0)
    assert v.reached is False and "+5.00" in v.detail
    assert C.plateau(tail, patience=2, judged_after=28.0).reached is True  # 36 (74) against 38-40 (75)
    s = C.Settings.from_config(_cfg(**{"eval.every": 2, "train.until_plateau": True, "train.max_epochs": 40,
                                       "train.pct_start": 0.4}))
    assert s.judged_after == pytest.approx(28.0)
    lc = C.LearningCurve(s)
    for p in swings:
        lc.add(p)
    assert lc.verdict().reached is None


def test_best_is_the_highest_and_the_earliest_of_equals() -> None:
    lc = C.LearningCurve(C.Settings(1, KEY, False, 5, 2, 0.0))
    assert lc.add(_point(1, 10)) and lc.add(_point(2, 20))
    assert not lc.add(_point(3, 20)) and not lc.add(_point(4, 15))
    assert lc.best()["epoch"] == 2
    restored = C.LearningCurve(lc.settings)
    restored.load_state(lc.state())
    assert restored.points == lc.points and restored.clock == lc.clock


def _cfg(**over):
    base = {"train": {"epochs": 4, "until_plateau": False, "max_epochs": None, "patience": 3, "plateau_min_delta": 0.0},
            "eval": {"every": None, "metric": "Car.3d.R40.moderate"},
            "dataset": {"class_names": ["Car", "Pedestrian", "Cyclist"]}}
    cfg = OmegaConf.create(base)
    for k, v in over.items():
        OmegaConf.update(cfg, k, v)
    return cfg


def test_settings_fail_naming_the_key() -> None:
    assert C.Settings.from_config(_cfg()).max_epochs == 4
    s = C.Settings.from_config(_cfg(**{"eval.every": 2, "train.until_plateau": True, "train.max_epochs": 9}))
    assert (s.every, s.max_epochs) == (2, 9) and [e for e in range(1, 10) if s.due(e)] == [2, 4, 6, 8]
    assert C.Settings.from_config(_cfg(**{"train.max_epochs": 9})).max_epochs == 4  # only with until_plateau
    with pytest.raises(ValueError, match="needs eval.every"):
        C.Settings.from_config(_cfg(**{"train.until_plateau": True}))
    with pytest.raises(ValueError, match=r"eval.every=0"):
        C.Settings.from_config(_cfg(**{"eval.every": 0}))
    with pytest.raises(ValueError, match=r"class 'Truck' is not one of Car, Pedestrian, Cyclist"):
        C.Settings.from_config(_cfg(**{"eval.metric": "Truck.3d.R40.moderate"}))
    with pytest.raises(ValueError, match="metric '2d'"):
        C.parse_metric("Car.2d.R40.moderate", ["Car"])
    with pytest.raises(ValueError, match="CLASS.METRIC.SET.DIFFICULTY"):
        C.parse_metric("Car.3d", ["Car"])


def test_curve_keys_are_configuration_only_with_until_plateau() -> None:
    from bench.loop.config import config_group_key

    old = {"model": {"name": "m"}, "train": {"epochs": 4}, "eval": {"bootstrap": 200}}
    plain = {"model": {"name": "m"}, "train": {"epochs": 4, "until_plateau": False, "max_epochs": None, "patience": 3,
                                               "plateau_min_delta": 0.0},
             "eval": {"bootstrap": 200, "every": 2, "metric": "Car.3d.R40.moderate"}}
    stopping = json.loads(json.dumps(plain))
    stopping["train"]["until_plateau"] = True
    patient = json.loads(json.dumps(stopping))
    patient["train"]["patience"] = 5
    keys = [config_group_key(c) for c in (old, plain, stopping, patient)]
    assert keys[0] == keys[1] and len(set(keys[1:])) == 3


def test_csv_and_plot_of_a_curve(tmp_path: Path) -> None:
    import pandas as pd

    points = [_point(1, 10), _point(2, 20)]
    df = pd.read_csv(tmp_path / "curve.csv") if C.write_csv(tmp_path / "curve.csv", points) else None
    assert list(df["epoch"]) == [1, 2] and list(df["Car.3d.R40.moderate"]) == [10, 20]
    assert list(df["Car.3d.R40.moderate.lo"]) == [9, 19] and list(df["loss.loss_cls"]) == [0.5, 0.25]
    assert list(df["train_cpu_s"]) == [110, 220] and list(df["recall_pre_nms.3d@0.7.k100"]) == [0.4, 0.4]
    png = C.plot(tmp_path / "curve.png", points, KEY, best_epoch=2)
    assert png is not None and png.stat().st_size > 10_000
    assert C.plot(tmp_path / "none.png", [], KEY) is None


def test_make_point_names_a_null_metric() -> None:
    scored = {"ap": {"Car": {"3d": {"R40": {"moderate": None}}}}, "recall": {"ks": [], "pre_nms": {}}}
    with pytest.raises(ValueError, match=r"eval.metric=Car.3d.R40.moderate is null .* epoch 3"):
        C.make_point(3, 30, C.Clock(), {"loss": 1.0}, scored, KEY, 1.0)


# ----------------------------------------------------------------------------- leaderboard

def test_leaderboard_shows_curves_and_marks_rows_without_a_plateau(tmp_path: Path) -> None:
    from fixtures.fixture_runs import write_fixture_runs

    from bench.loop import leaderboard as lb

    results = tmp_path / "results"
    write_fixture_runs(results)
    values = {0: [10, 30, 30.5], 1: [12, 31, 31.0], 2: [11, 29, 40.0]}  # seed 2 still improving
    for seed, vals in values.items():
        path = results / "runs" / f"pointpillars_cpu_synth_hdl64_s{seed}" / "metrics.json"
        rec = json.loads(path.read_text())
        rec["curve"] = [_point(e, v) for e, v in enumerate(vals, 1)]
        verdict = C.plateau(rec["curve"], patience=1)
        rec["stop"] = {"reason": "plateau" if verdict.reached else "max_epochs", "plateau_reached": verdict.reached}
        rec["train"] = {"epochs": 3, "train_wall_s": 180.0, "train_cpu_s": 330.0}
        path.write_text(json.dumps(rec))
    board = lb.build(results)
    curves = board.tables["curves"][1].set_index("configuration")
    pp = curves.loc["pointpillars_cpu@synth_hdl64"]
    assert pp["plateau"] == "no (1 of 3 seeds)" and pp["evaluations"] == "3/3/3"
    assert pp["curve (epoch: Car 3d moderate)"] == "1: 11.0 · 2: 30.0 · 3: 33.8"
    assert pp["stopped"] == "max_epochs x1, plateau x2" and pp["train_CPU_min"] == "5.5"
    assert curves.loc["second_lite_cpu@synth_hdl64", "plateau"] == "no curve"
    ap3d = board.tables["ap_3d"][1]
    assert set(ap3d.loc[ap3d.configuration == "pointpillars_cpu@synth_hdl64", "plateau"]) == {"no (1 of 3 seeds)"}
    paths = lb.write_all(board, tmp_path / "out", "t", "cmd", {"cls": "Car", "metric": "3d", "difficulty": "moderate"},
                         "R40", {"stage": "pre_nms", "metric": "3d", "iou": 0.7})
    assert paths["curves_png"].is_file() and "## curves" in paths["md"].read_text()
    # equal compute: evaluations at 110 CPU-s per epoch; a budget past the runs' training is '-'
    budget = lb.equal_budget_table(board.groups, {"cls": "Car", "metric": "3d", "difficulty": "moderate"}, "R40",
                                   [2, 4, 10]).set_index("configuration")
    assert list(budget.loc["pointpillars_cpu@synth_hdl64", ["2 CPU-min", "4 CPU-min", "10 CPU-min"]]) == \
        ["11.00 ± 1.00", "30.00 ± 1.00", "-"]
    assert budget.loc["second_lite_cpu@synth_hdl64", "2 CPU-min"] == "-"
    assert budget.loc["pointpillars_cpu@synth_hdl64", "device"] == "cpu (Fixture CPU (2 logical cores), fp32)"
    assert "## equal_budget" in paths["md"].read_text()


# ----------------------------------------------------------------------------- training runs

@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("data")


def _train(data_dir: Path, results: Path, name: str, *overrides: str) -> dict:
    """One bench.train run in this process (the composed config, an explicit run name)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from bench.loop.run import train_and_evaluate

    small = ["model=pointpillars_cpu", "train=smoke", "dataset=synth_tiny", f"data_dir={data_dir}", f"results_dir={results}", "threads=1",
             "train.batch_size=1", "train.max_batches_per_epoch=1", "eval.max_frames=2", "eval.bev_frames=0",
             "eval.speed.iterations=1", f"run_name={name}"]
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
            cfg = compose(config_name="train", overrides=small + list(overrides))
    finally:
        GlobalHydra.instance().clear()
    return train_and_evaluate(cfg, results / "runs" / name, overrides=list(overrides))


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=False)["model"]


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _scores(points: list[dict]) -> list[tuple]:
    """What a curve point measured, without its timings."""
    return [(p["epoch"], p["step"], p["metric"], p["metric_interval"], p["ap"], p["recall"], p["losses"])
            for p in points]


@pytest.mark.slow
def test_a_run_that_cannot_improve_stops_at_its_plateau_and_keeps_the_best(data_dir: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    args = ("train.lr=0", "eval.every=1", "train.until_plateau=true", "train.max_epochs=8", "train.patience=1",
            "train.keep_checkpoints=8")
    rec = _train(data_dir, results, "flat", *args)
    run = results / "runs" / "flat"
    assert rec["status"] == "completed"
    assert rec["stop"]["reason"] == "plateau" and rec["stop"]["plateau_reached"] is True
    assert "no improvement beyond the noise" in rec["stop"]["detail"]
    # The annealed half of 8 epochs (pct_start 0.4) starts after epoch 5.6: epochs 6 and 7 are judged.
    assert rec["train"]["epochs"] == 7 and rec["train"]["max_epochs"] == 8 and len(rec["train"]["loss_history"]) == 7
    assert [p["epoch"] for p in rec["curve"]] == list(range(1, 8)) and rec["curve"][6]["metric"] == rec["curve"][0]["metric"]
    for p in rec["curve"]:
        assert set(p["ap"]) >= {"Car", "intervals"} and set(p["ap"]["Car"]) == {"bev", "3d"}
        assert p["recall"]["pre_nms"] and p["train_cpu_s"] > 0 and p["wall_s"] > p["train_wall_s"] > 0
    assert rec["curve"][1]["train_wall_s"] > rec["curve"][0]["train_wall_s"]
    assert rec["best"]["epoch"] == 1  # equal figures: the earliest point is the best
    assert _same(_weights(run / "checkpoints" / "best.pt"), _weights(run / "checkpoints" / "epoch_001.pt"))
    on_disk = json.loads((run / "metrics.json").read_text())
    assert on_disk["stop"] == rec["stop"] and len(on_disk["curve"]) == 7
    assert len((run / "curve.csv").read_text().splitlines()) == 8 and (run / "curve.png").is_file()
    again = _train(data_dir, results, "flat", *args, "resume=true")  # a stopped run stays stopped
    assert again["train"]["epochs"] == 7 and again["stop"]["reason"] == "plateau"
    assert _scores(again["curve"]) == _scores(rec["curve"])


@pytest.mark.slow
def test_evaluating_during_training_changes_nothing_and_resume_gives_the_same_curve(
        data_dir: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    plain = _train(data_dir, results, "plain", "train.epochs=3")
    curved = _train(data_dir, results, "curved", "train.epochs=3", "eval.every=1")
    assert plain["curve"] is None and plain["stop"]["reason"] == "epochs" and plain["stop"]["plateau_reached"] is None
    assert curved["train"]["loss_history"] == plain["train"]["loss_history"]
    assert curved["ap"] == plain["ap"] and curved["recall"] == plain["recall"] and curved["config_key"] == plain["config_key"]
    ckpts = results / "runs"
    assert _same(_weights(ckpts / "curved/checkpoints/epoch_003.pt"), _weights(ckpts / "plain/checkpoints/epoch_003.pt"))
    assert [p["epoch"] for p in curved["curve"]] == [1, 2, 3] and curved["stop"]["reason"] == "epochs"
    assert curved["curve"][-1]["ap"]["Car"]["3d"] == curved["ap"]["Car"]["3d"]  # the last point is the final evaluation
    # A run killed after its epoch-2 checkpoint, before that epoch's evaluation: resume evaluates
    # the pending epoch, trains on and ends with the uninterrupted curve.
    cut = ckpts / "cut" / "checkpoints"
    cut.mkdir(parents=True)
    shutil.copy(ckpts / "curved/checkpoints/epoch_002.pt", cut / "epoch_002.pt")
    (cut / "latest.json").write_text(json.dumps({"file": "epoch_002.pt", "epoch": 2, "batch": 0, "step": 2}))
    resumed = _train(data_dir, results, "cut", "train.epochs=3", "eval.every=1", "resume=true")
    assert resumed["train"]["resumed_from"]["epoch"] == 2
    assert _scores(resumed["curve"]) == _scores(curved["curve"]) and resumed["ap"] == curved["ap"]
    assert resumed["curve"][0]["train_wall_s"] == curved["curve"][0]["train_wall_s"]  # the clock came with the checkpoint
    assert _same(_weights(cut / "epoch_003.pt"), _weights(ckpts / "curved/checkpoints/epoch_003.pt"))
