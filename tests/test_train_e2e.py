"""``python -m bench.train`` end to end on the tiny synthetic set (train=smoke, seconds a job):
a multirun of every detector with one job that fails, and a SIGTERM + resume=true that ends with
the same metrics as the uninterrupted run."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
FIXTURE_CONFIGS = REPO / "tests" / "fixtures" / "configs"
DETECTORS = ("pointpillars_cpu", "pillarbin_cpu", "second_lite_cpu")
pytestmark = pytest.mark.slow


def _env() -> dict[str, str]:
    # One thread per process: identical float reductions in every run, and kind to a shared CPU.
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


def _common(data_dir: Path, results_dir: Path) -> list[str]:
    return ["train=smoke", "dataset=synth_tiny", f"data_dir={data_dir}", f"results_dir={results_dir}", "threads=1"]


def _record(results_dir: Path, run: str) -> dict:
    return json.loads((results_dir / "runs" / run / "metrics.json").read_text())


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("data")


@pytest.fixture(scope="module")
def multirun(tmp_path_factory: pytest.TempPathFactory, data_dir: Path) -> tuple[Path, Path, subprocess.CompletedProcess]:
    cwd = tmp_path_factory.mktemp("multirun_cwd")
    results = cwd / "results"
    proc = subprocess.run(
        [sys.executable, "-m", "bench.train", "-m", f"model={','.join(DETECTORS)},broken_channels",
         *_common(data_dir, results), f"hydra.searchpath=[file://{FIXTURE_CONFIGS}]"],
        cwd=cwd, env=_env(), capture_output=True, text=True, timeout=900)
    return cwd, results, proc


def test_multirun_trains_every_detector_and_records_the_failing_job(multirun) -> None:
    cwd, results, proc = multirun
    assert proc.returncode != 0, "Hydra reports the failed job at the end of the sweep"
    for model in DETECTORS:
        rec = _record(results, f"{model}_synth_tiny_s0__train=smoke")
        assert rec["status"] == "completed", (model, rec.get("error"), proc.stderr[-3000:])
        assert len(rec["train"]["loss_history"]) == 2 and all(v > 0 for v in rec["train"]["loss_history"])
        car = rec["ap"]["Car"]["3d"]["R40"]
        assert set(car) == {"easy", "moderate", "hard"} and "intervals" in rec["ap"]
        assert rec["recall"]["ks"] and "pre_nms" in rec["recall"] and "post_nms" in rec["recall"]
        speed = rec["speed"]
        assert speed["latency_ms"]["median"] > 0 and speed["fps"] > 0 and speed["params"] > 0
        assert set(speed["stages_ms"]) == {"voxelize", "encode", "backbone", "head", "postprocess"}
        assert rec["memory"]["train"]["cpu_rss_peak_mb"] > 0 and rec["memory"]["inference"]["cpu_rss_peak_mb"] > 0
        run_dir = results / "runs" / rec["run_name"]
        for f in ("recall.csv", "recall.png", "checkpoints/latest.json", "predictions"):
            assert (run_dir / f).exists(), f
    broken = _record(results, "broken_channels_synth_tiny_s0__train=smoke")
    assert broken["status"] == "failed" and "does not match" in broken["error"]["message"]
    # every output lies in results_dir: no outputs/ or multirun/ where it was launched
    assert sorted(p.name for p in cwd.iterdir()) == ["results"]


def test_leaderboard_of_the_multirun_lists_the_failed_job_apart(multirun) -> None:
    from bench.loop import leaderboard as lb

    _, results, _ = multirun
    board = lb.build(results)
    assert sorted(g.runs[0]["model"] for g in board.groups) == sorted(DETECTORS)
    assert [r["model"] for r in board.others] == ["broken_channels"]


def test_sigterm_then_resume_ends_with_the_uninterrupted_metrics(multirun, data_dir: Path, tmp_path: Path) -> None:
    _, reference_results, _ = multirun
    reference = _record(reference_results, "pointpillars_cpu_synth_tiny_s0__train=smoke")
    # One DataLoader worker (the reference has none: augmentation is seeded per sample, so the
    # result must not depend on it), and SIGTERM to the whole process group, as `docker stop`
    # or a scheduler's pre-emption sends it: the worker must not die before the checkpoint.
    results = tmp_path / "results"
    args = [sys.executable, "-m", "bench.train", "model=pointpillars_cpu", *_common(data_dir, results),
            "train.num_workers=1"]
    run_name = "pointpillars_cpu_synth_tiny_s0__train.num_workers=1,train=smoke"  # overrides sorted by key
    ckpt_dir = results / "runs" / run_name / "checkpoints"
    proc = subprocess.Popen(args, cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 600
    while not (ckpt_dir / "epoch_001.pt").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
    stopped = _record(results, run_name)
    assert stopped["status"] == "interrupted" and "resume=true" in stopped["error"]["message"]

    done = subprocess.run([*args, "resume=true"], cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    resumed = _record(results, run_name)
    assert resumed["status"] == "completed" and resumed["train"]["resumed_from"] is not None
    assert resumed["train"]["loss_history"] == reference["train"]["loss_history"]
    assert resumed["ap"] == reference["ap"] and resumed["recall"] == reference["recall"]
    a = torch.load(ckpt_dir / "epoch_002.pt", weights_only=False)["model"]
    b = torch.load(reference_results / "runs" / reference["run_name"] / "checkpoints" / "epoch_002.pt",
                   weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_missing_dataset_names_the_path_and_how_to_generate(tmp_path: Path) -> None:
    results = tmp_path / "results"
    proc = subprocess.run([sys.executable, "-m", "bench.train", "dataset=kitti", f"data_dir={tmp_path / 'nowhere'}",
                           f"results_dir={results}", "train=smoke"], cwd=tmp_path, env=_env(), capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode != 0
    rec = _record(results, "second_lite_cpu_kitti_s0__train=smoke")  # the default model
    assert rec["status"] == "failed"
    assert str(tmp_path / "nowhere" / "kitti") in rec["error"]["message"]
    assert "python -m bench.synth" in rec["error"]["message"]


def test_eval_of_a_checkpoint_reproduces_the_run_and_measures_bf16(multirun, tmp_path: Path) -> None:
    """``python -m bench.eval checkpoint=...``: fp32 gives back the run's own AP exactly; bf16
    predicts through the bf16 fast path and records its AP and speed beside it."""
    cwd, results, _ = multirun
    run_dir = results / "runs" / "pointpillars_cpu_synth_tiny_s0__train=smoke"
    ckpt = sorted((run_dir / "checkpoints").glob("epoch_*.pt"))[-1]
    for precision in ("fp32", "bf16"):
        out = tmp_path / precision
        proc = subprocess.run([sys.executable, "-m", "bench.eval", f"checkpoint='{ckpt}'", f"precision={precision}",
                               f"out_dir={out}"], cwd=cwd, env=_env(), capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
        rec = json.loads((out / "eval.json").read_text())
        assert rec["precision"] == precision and rec["speed"]["precision"] == precision
        assert rec["val_frames"] == _record(results, run_dir.name)["val_frames"]
        assert len(list((out / "predictions").glob("*.txt"))) == rec["val_frames"], (sorted(p.name for p in (out / "predictions").iterdir()), rec["val_frames"], _record(results, run_dir.name)["val_frames"])
        if precision == "fp32":
            assert rec["ap"] == _record(results, run_dir.name)["ap"]
        assert "3d    AP:" in proc.stdout and "eval_json" in proc.stdout       # the devkit table, then the summary
    bad = subprocess.run([sys.executable, "-m", "bench.eval", f"checkpoint={tmp_path / 'nope.pt'}"], cwd=cwd,
                         env=_env(), capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "nope.pt" in bad.stderr
