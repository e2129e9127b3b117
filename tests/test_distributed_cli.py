"""``torchrun -m bench.train`` and Hydra's joblib launcher end to end (train=smoke, tiny data):

* a rank that dies takes the job down quickly with a message naming it, only rank 0 wrote in the
  run folder, and ``resume=true`` then completes the run with every val frame scored once;
* asking for more CUDA ranks than GPUs fails at start, saying so;
* a multirun through ``hydra/launcher=parallel`` runs its two jobs at the same time.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"]
pytestmark = pytest.mark.slow


def _env(**extra: str) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", **extra}


def _tail(out: str, n: int = 6000) -> str:
    """The end of a job's output for an assertion message, without the "Extension modules: ..."
    line Python's fatal-error handler prints last (a few thousand characters that would push the
    thread stacks above it, the part that says where a rank aborted, out of the message)."""
    kept = [line for line in out.splitlines() if "Extension modules:" not in line]
    return "\n".join(kept)[-n:]


def _common(data_dir: Path, results: Path) -> list[str]:
    return ["model=pointpillars_cpu", "train=smoke", "dataset=synth_tiny", f"data_dir={data_dir}",
            f"results_dir={results}", "threads=1",
            "train.max_batches_per_epoch=2", "eval.bootstrap=0", "dist.timeout_s=60"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from hydra import compose, initialize_config_dir

    from bench.data.default import ensure_dataset

    d = tmp_path_factory.mktemp("data")
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        ensure_dataset(compose("train", overrides=["dataset=synth_tiny", f"data_dir={d}"]).dataset)
    return d


def test_dying_rank_stops_the_job_and_resume_completes(data_dir: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    args = [*TORCHRUN, "-m", "bench.train", *_common(data_dir, results)]
    t0 = time.monotonic()
    # Rank 1 raises in its 3rd step: epoch 2's first batch (2 batches an epoch), after epoch 1's checkpoint.
    proc = subprocess.run(args, cwd=tmp_path, env=_env(BENCH_DIST_FAIL="1:3"), capture_output=True, text=True,
                          timeout=300)
    took = time.monotonic() - t0
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0
    assert "[rank 1/2] RuntimeError: injected failure on rank 1" in out, _tail(out)
    assert "rank      : 1" in out or "rank: 1" in out, _tail(out)  # torchrun's failure summary
    assert took < 200, f"the job took {took:.0f} s to stop (collective timeout 60 s)"
    (run,) = list((results / "runs").iterdir())
    rec = json.loads((run / "metrics.json").read_text())
    # Rank 0 recorded it (its peer vanished mid-collective). The messages say what happened if not.
    assert rec["status"] == "failed", (rec["status"], rec.get("error"), _tail(out))
    latest = json.loads((run / "checkpoints" / "latest.json").read_text())
    assert latest["epoch"] == 1, (latest, _tail(out))
    log = (run / "train.log").read_text()
    assert "[rank 1]" not in log and "rank 0 of 2" in log, log[-3000:]  # only rank 0 logs into the run folder

    proc = subprocess.run([*args, "resume=true"], cwd=tmp_path, env=_env(), capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, _tail(proc.stdout + proc.stderr)
    rec = json.loads((run / "metrics.json").read_text())
    assert rec["status"] == "completed"
    assert rec["train"]["resumed_from"]["epoch"] == 1 and rec["train"]["iterations"] == 4
    assert rec["train"]["world_size"] == 2 and rec["train"]["per_rank_batch_size"] == 1
    assert rec["val_frames"] == 4  # eval.max_frames of train=smoke, each once although split over 2 ranks
    assert len(list((run / "predictions").glob("*.txt"))) == 4
    assert rec["command"][0] == "torchrun"


@pytest.mark.skipif(torch.cuda.device_count() >= 2, reason="needs a machine with fewer than 2 GPUs")
def test_more_cuda_ranks_than_gpus_fails_at_start(data_dir: Path, tmp_path: Path) -> None:
    proc = subprocess.run([*TORCHRUN, "-m", "bench.train", *_common(data_dir, tmp_path / "results"), "device=cuda"],
                          cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=200)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0
    assert "device=cuda" in out and ("CUDA device" in out or "no CUDA" in out), out[-2000:]
    assert not (tmp_path / "results" / "runs").exists() or not list((tmp_path / "results").rglob("checkpoints"))


def test_joblib_multirun_runs_two_jobs_in_parallel(data_dir: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    proc = subprocess.run(
        [sys.executable, "-m", "bench.train", "-m", "hydra/launcher=parallel", "seed=0,1",
         *_common(data_dir, results), "train.epochs=1"],
        cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, _tail(proc.stdout + proc.stderr)
    recs = [json.loads(p.read_text()) for p in sorted((results / "runs").glob("*/metrics.json"))]
    assert [r["seed"] for r in recs] == [0, 1] and all(r["status"] == "completed" for r in recs)
    # The two jobs overlapped in time (joblib n_jobs=2), in different processes.
    from datetime import datetime

    span = [(datetime.fromisoformat(r["started_at"]), datetime.fromisoformat(r["finished_at"])) for r in recs]
    assert span[0][0] < span[1][1] and span[1][0] < span[0][1], span


@pytest.mark.parametrize(("body", "code", "printed"), [
    ("print('done')", 0, "done"),
    ("import sys; print('stopping'); sys.exit(3)", 3, "stopping"),
    ("raise ValueError('bad value in the rank')", 1, "ValueError: bad value in the rank"),
])
def test_run_rank_ends_a_rank_with_mains_status_and_flushed_output(body: str, code: int, printed: str,
                                                                   tmp_path: Path) -> None:
    # run_rank skips the interpreter's teardown in a rank (os._exit): the status and the buffered
    # output must still come out as a normal exit's would.
    script = ("import logging, sys\nfrom bench import distributed as D\n"
              "logging.basicConfig(filename=sys.argv[1], level=logging.INFO)\n"
              f"def main():\n    logging.getLogger('t').info('logged')\n    {body}\nD.run_rank(main)\n")
    log = tmp_path / "rank.log"
    env = {k: v for k, v in _env(WORLD_SIZE="2").items() if k != "PYTHONUNBUFFERED"}  # stdout buffered
    proc = subprocess.run([sys.executable, "-c", script, str(log)], env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == code, proc.stderr
    assert printed in proc.stdout + proc.stderr
    assert "logged" in log.read_text()
