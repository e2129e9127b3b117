"""`python -m bench.pose_study` end to end on the tiny preset (random weights, 12-frame paths)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*args, timeout=300):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "bench.pose_study", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_tiny_study_writes_metrics_tables_and_plots(tmp_path):
    res = _run("experiment=pose_tiny", f"results_dir={tmp_path / 'r'}", f"data_dir={tmp_path / 'd'}", "threads=1")
    assert res.returncode == 0, res.stderr[-3000:]
    out = tmp_path / "r" / "pose_study"
    for model in ("pointpillars_cpu", "pillarbin_cpu"):
        rec = json.loads((tmp_path / "r" / "runs" / f"pose_{model}_s0" / "pose_metrics.json").read_text())
        assert rec["status"] == "completed" and rec["schema"] == "pose_metrics/1"
        assert set(rec["paths"]) == {"straight", "curved"}
        for p in rec["paths"].values():
            assert p["sequence"]["frames"] == 12
            assert {"error", "jitter", "calibration", "gating", "relock", "latency"} <= set(p)
            assert [r["tau"] for r in p["gating"]["rows"]] == [0.3, 0.5, 0.7, 0.8]
            # random weights rarely find the leader: whatever they find, undefined is stated, not faked
            e = p["error"]["local"]
            assert e["defined"] == (e["frames_with_estimate"] > 0)
        assert (out / "plots" / f"{model}_curved_trajectory.png").stat().st_size > 1000
    for table in ("error", "jitter", "calibration", "gating", "relock", "latency"):
        for ext in ("md", "csv", "tex"):
            assert (out / f"pose_{table}.{ext}").is_file()
    readme = (out / "README.md").read_text()
    assert "python -m bench.pose_study experiment=pose_tiny" in readme
    assert not (ROOT / "outputs").exists() or not any((ROOT / "outputs").glob("*pose*"))


def test_tau_outside_unit_interval_fails_at_start(tmp_path):
    res = _run("pose.tau=1.5", f"results_dir={tmp_path / 'r'}", f"data_dir={tmp_path / 'd'}", timeout=120)
    assert res.returncode != 0
    assert "tau=1.5 is outside [0, 1]" in res.stderr + res.stdout
    assert not (tmp_path / "r" / "runs").exists() and not (tmp_path / "d").exists()


def _compose(*overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="pose_study", overrides=list(overrides))


@pytest.mark.parametrize("override, error, message", [
    ("pose.tau=-0.2", ValueError, "outside [0, 1]"),
    ("pose.filter.model=kalman", ValueError, "ctrv"),
    ("models=[nope]", KeyError, "unknown model(s) ['nope']"),
    ("+sequences.config.warp=1", KeyError, "warp"),
])
def test_bad_settings_are_named(override, error, message):
    from bench.pose_study import model_names, sequence_configs, study_config

    cfg = _compose(override)
    with pytest.raises(error) as info:
        study_config(cfg)
        model_names(cfg)
        sequence_configs(cfg)
    assert message in str(info.value)


def test_default_config_is_the_cpu_sized_study():
    from bench.pose_study import model_names, sequence_configs, study_config

    cfg = _compose()
    assert model_names(cfg) == ["pointpillars_cpu", "pillarbin_cpu"]
    seqs = sequence_configs(cfg)
    assert [s.path for s in seqs] == ["straight", "curved"] and all(s.num_frames == 200 for s in seqs)
    assert seqs[0].sensor == "ugv32" and seqs[0].rate_hz == 10.0
    assert study_config(cfg).gating_taus == (0.3, 0.5, 0.7, 0.8)
    assert cfg.dataset.generate._target_ == "bench.pose.sequences.generate_training_set"
    assert cfg.dataset.generate.num_frames == 300


def test_training_run_name_follows_the_loops_naming():
    """The study trains through the API with the loop's own run-name rule (one rule)."""
    from bench import api
    from bench.pose_study import training_overrides

    cfg = _compose()
    name = api.compose("train", training_overrides(cfg, "pointpillars_cpu", "ugv_leader")).run_name
    assert name == "pointpillars_cpu_ugv_leader_s0__train.epochs=10,train=cpu"
