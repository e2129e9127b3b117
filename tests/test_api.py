"""The Python API and the command line are one code path: the same overrides give the same run."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from bench import api

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _overrides(data_dir: Path, results_dir: Path) -> list[str]:
    return ["model=pointpillars_cpu", "train=smoke", "dataset=synth_tiny", f"data_dir={data_dir}",
            f"results_dir={results_dir}", "threads=1", "train.epochs=1", "eval.bootstrap=0"]


def test_api_train_gives_the_run_the_command_gives(tmp_path):
    data = tmp_path / "data"
    cli = subprocess.run([sys.executable, "-m", "bench.train", *_overrides(data, tmp_path / "cli")], cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"},
                         capture_output=True, text=True, timeout=600)
    assert cli.returncode == 0, cli.stderr[-3000:]
    run = api.train(_overrides(data, tmp_path / "py"))
    assert run.status == "completed", run.record.get("error")
    cli_runs = [p.name for p in (tmp_path / "cli" / "runs").iterdir() if p.is_dir()]
    assert cli_runs == [run.run_dir.name] == ["pointpillars_cpu_synth_tiny_s0__eval.bootstrap=0,train.epochs=1,train=smoke"]
    cli_rec = json.loads((tmp_path / "cli" / "runs" / cli_runs[0] / "metrics.json").read_text())
    assert run.record["train"]["loss_history"] == cli_rec["train"]["loss_history"]
    assert run.ap["Car"]["3d"] == cli_rec["ap"]["Car"]["3d"]
    assert run.record["config_key"] == cli_rec["config_key"] and run.record["command"][:3] == ["python", "-m", "bench.train"]
    assert (run.run_dir / "train.log").read_text().strip()

    again = api.train(_overrides(data, tmp_path / "py"), reuse_completed=True)
    assert again.record["started_at"] == run.record["started_at"]       # found, not retrained

    loaded = api.load(run.run_dir)
    assert loaded.checkpoint == str(run.checkpoint) and not loaded.model.training
    report = api.evaluate(loaded.model, loaded.val_dataset(), loaded.cfg, tmp_path / "eval")
    assert report.ap["Car"]["3d"] == run.ap["Car"]["3d"] and report.val_frames == run.record["val_frames"]


def test_compose_names_unknown_keys():
    with pytest.raises(Exception, match="trian"):
        api.compose("train", ["trian.epochs=3"])
