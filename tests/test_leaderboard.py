"""The leaderboard from fixture runs: rows grouped over seeds, failed runs apart, all formats."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from fixtures.fixture_runs import write_fixture_runs

from bench.loop import leaderboard as lb

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def results(tmp_path: Path) -> Path:
    write_fixture_runs(tmp_path / "results")
    return tmp_path / "results"


def test_groups_average_over_seeds_and_keep_incomplete_runs_apart(results: Path) -> None:
    board = lb.build(results)
    labels = sorted(g.label for g in board.groups)
    assert len(board.groups) == 5  # 3 models + 2 ablation points; nothing else
    assert all(len(g.runs) == 3 for g in board.groups if g.experiment is None)
    pp = next(g for g in board.groups if g.label == "pointpillars_cpu@synth_hdl64")
    s = lb.ap_stat(pp, "Car", "3d", "R40", "moderate")   # 65 + seed for seeds 0, 1, 2
    assert s.mean == pytest.approx(66.0) and s.sd == pytest.approx(1.0) and s.n == 3
    assert (s.lo, s.hi) == (pytest.approx(65.0), pytest.approx(67.0))
    m = lb.ap_stat(pp, "Car", "3d", "R40", "mean")        # mean of 71, 66, 61
    assert m.mean == pytest.approx(66.0)
    others = {r["run_name"]: r["status"] for r in board.others}
    assert others == {"broken_channels_synth_hdl64_s0": "failed", "pointpillars_cpu_synth_hdl64_s7": "interrupted",
                      "pillarbin_cpu_synth_hdl64_s9": "abandoned",  # "running", and no process holds it
                      "half_written": "unreadable"}
    ap3d = board.tables["ap_3d"][1]
    assert "99.00" not in ap3d.to_string()  # the interrupted run's numbers never reach the rows
    assert set(ap3d["configuration"]) == set(labels)


def test_noise_verdicts(results: Path) -> None:
    noise = lb.build(results).tables["noise"][1]
    row = lambda a, b: noise[(noise.A == a) & (noise.B == b)].iloc[0]  # noqa: E731
    # pillarbin - pointpillars: +1 with sd 1 over 3 seeds and +-1 bootstrap: inside the noise
    assert row("pillarbin_cpu@synth_hdl64", "pointpillars_cpu@synth_hdl64").verdict == "inside the noise"
    # pointpillars - second_lite: +10: real
    assert row("pointpillars_cpu@synth_hdl64", "second_lite_cpu@synth_hdl64").verdict == "real"


def test_ablation_table_has_swept_columns(results: Path) -> None:
    table = lb.build(results).tables["ablation_pillarbin_ablation"][1]
    assert list(table["bin_width"]) == ["0.1", "0.4"]
    assert table["Car 3d moderate"].iloc[0].startswith("60.00")


def test_cli_writes_md_csv_latex_and_plots_only_in_out_dir(results: Path, tmp_path: Path) -> None:
    work = tmp_path / "cwd"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-m", "bench.leaderboard", f"results_dir={results}", "format=latex"],
                          cwd=work, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "\\begin{tabular}" in proc.stdout
    out = results / "leaderboard"
    for name in ("leaderboard.md", "leaderboard.tex", "leaderboard.csv", "recall_vs_k.png", "ap_vs_fps.png",
                 "tables/ap_3d.csv", "tables/efficiency.csv", "tables/not_completed.csv"):
        assert (out / name).is_file(), name
    assert list(work.iterdir()) == []  # no outputs/ or log file where it was launched
    md = (out / "leaderboard.md").read_text()
    assert "## not_completed" in md and "broken_channels" in md and "inside the noise" in md
    long = pd.read_csv(out / "leaderboard.csv")
    car = long[(long.table == "ap_3d") & (long["class"] == "Car") & (long.difficulty == "moderate")
               & (long.configuration == "second_lite_cpu@synth_hdl64")]
    assert car["mean"].item() == pytest.approx(56.0) and car["n"].item() == 3
    eff = pd.read_csv(out / "tables" / "efficiency.csv")
    assert eff.loc[eff.configuration == "second_lite_cpu@synth_hdl64", "FLOPs_note"].item() == "spconv not counted"


def test_cli_names_missing_results_dir(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-m", "bench.leaderboard", f"results_dir={tmp_path / 'nope'}"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert str(tmp_path / "nope" / "runs") in proc.stderr


def test_runs_recorded_before_a_neutral_key_group_with_later_ones():
    """A run whose resolved config lacks eval.bf16_stages (recorded before the key existed) and
    one that has it at fp32 are one configuration: the key is recomputed from the config."""
    from fixtures.fixture_runs import completed

    from bench.loop.config import config_group_key
    from bench.loop.leaderboard import group_runs

    base = {"model": {"name": "pointpillars_cpu"}, "train": {"epochs": 3}, "eval": {"batch_size": 1}}
    old, new, bf16 = (completed("pointpillars_cpu", s, 50.0, 30.0) for s in (0, 1, 2))
    old["config"] = {**base, "eval": {"batch_size": 1, "precision": "fp32"}}
    new["config"] = {**base, "eval": {"batch_size": 1, "precision": "fp32", "bf16_stages": ["backbone"]}}
    bf16["config"] = {**base, "eval": {"batch_size": 1, "precision": "bf16", "bf16_stages": ["backbone"]}}
    assert config_group_key(old["config"]) == config_group_key(new["config"]) != config_group_key(bf16["config"])
    groups = group_runs([old, new, bf16])
    assert sorted(len(g.runs) for g in groups) == [1, 2]


def test_runs_on_data_in_another_point_order_are_another_row_and_say_so():
    """Runs on a root listed top beam first (dataset.generate.beam_order, 2026-12-22) and on an
    older root whose record has no order are not averaged together, and their labels differ."""
    from fixtures.fixture_runs import completed

    from bench.loop.leaderboard import group_runs

    base = {"model": {"name": "pointpillars_cpu"}, "dataset": {"name": "synth", "generate": {"num_frames": 8}}}
    old, top1, top2 = (completed("pointpillars_cpu", s, 50.0, 30.0) for s in (0, 1, 2))
    old["config"] = base
    for r in (top1, top2):
        r["config"] = {**base, "dataset": {"name": "synth", "generate": {"num_frames": 8, "beam_order": "top_first"}}}
    groups = group_runs([old, top1, top2])
    assert sorted(len(g.runs) for g in groups) == [1, 2]
    labels = {len(g.runs): g.label for g in groups}
    assert labels[2].endswith("[top_first]") and "[" not in labels[1]


def test_commands_name_the_commits_their_runs_recorded():
    """A command that names no preset means its commit's defaults: the listing says which."""
    from fixtures.fixture_runs import completed

    from bench.loop.leaderboard import commands_of, group_runs

    runs = [completed("pointpillars_cpu", s, 50.0, 30.0) for s in (0, 1)]
    for r, commit, dirty in zip(runs, ("a" * 40, "b" * 40), (False, True)):
        r["command"] = ["python", "-m", "bench.train", "model=pointpillars_cpu"]
        r["git"] = {"commit": commit, "dirty": dirty}
    (line,) = commands_of(lb.Leaderboard(groups=group_runs(runs), others=[], tables={}, long=pd.DataFrame()))
    assert line == "python -m bench.train model=pointpillars_cpu   # at aaaaaaa, bbbbbbb (dirty)"


def test_a_running_record_no_process_holds_is_listed_as_abandoned(tmp_path: Path) -> None:
    """A metrics.json left at ``running`` by a killed run (no live lock holder) is reported as
    ``abandoned``; one whose folder a live process holds stays ``running``; the files are untouched."""
    import json

    from bench.loop.run_lock import hold

    runs = tmp_path / "runs"
    for name in ("dead", "live"):
        (runs / name).mkdir(parents=True)
        (runs / name / "metrics.json").write_text(json.dumps({"status": "running", "run_name": name}))
    with hold(runs / "live"):
        _, others = lb.load_runs(tmp_path)
    status = {r["run_name"]: r["status"] for r in others}
    assert status == {"dead": "abandoned", "live": "running"}
    assert "no process holds" in lb.not_completed_table(others).set_index("run").loc["dead", "error"]
    assert json.loads((runs / "dead" / "metrics.json").read_text())["status"] == "running"


def test_plot_labels_drop_what_every_row_shares_and_keep_rows_apart():
    """The plots' legend labels: overrides common to every row and display-only ones go, the
    model and what tells rows apart stay; two rows that would read alike keep their full labels."""
    groups = [lb.Group("a", "pointpillars_cpu@synth eval.every=2 train.progress=false train=cpu"),
              lb.Group("b", "pillarbin_cpu@synth eval.every=2 train.progress=False train=cpu train.max_epochs=40"),
              lb.Group("c", "pillarbin_cpu@synth eval.every=2 train.progress=false train=cpu train.max_epochs=40")]
    names = lb.plot_labels(groups)
    assert names["a"] == "pointpillars_cpu@synth"
    # b and c differ only in train.progress: shortened, they would be one legend entry twice
    assert names["b"] == groups[1].label and names["c"] == groups[2].label
    assert lb.plot_labels(groups[:2]) == {"a": "pointpillars_cpu@synth", "b": "pillarbin_cpu@synth train.max_epochs=40"}
    assert lb.plot_labels(groups[:1]) == {"a": "pointpillars_cpu@synth eval.every=2 train=cpu"}
