"""``python -m bench.train``: train a detector, evaluate it on the val split, record the run.

A thin wrapper over :func:`bench.loop.run.train_and_evaluate` (what :func:`bench.api.train`
runs too). With no arguments it runs the main job: ``model=second_lite_cpu`` on the embedded
synthetic dataset (``dataset=synth``, generated on first use) with the main job's schedule
(``train=quickstart``, ``configs/train.yaml``), evaluates, writes ``results/runs/<run_name>/``
and prints the run's leaderboard row. Examples::

    python -m bench.train                                   # the default main job
    python -m bench.train train=smoke dataset=synth_tiny    # a seconds-long smoke run
    python -m bench.train model=pillarbin_cpu seed=1 resume=true
    python -m bench.train -m model=pointpillars_cpu,pillarbin_cpu,second_lite_cpu seed=0,1,2
    python -m bench.train -m experiment=pillarbin_ablation hydra/launcher=parallel
    torchrun --standalone --nproc_per_node=2 -m bench.train train=smoke dataset=synth_tiny dist.sync_bn=true

An unknown group option or key fails at start listing the valid ones (exit 2); SIGINT/SIGTERM
checkpoint and exit with 128 + the signal's number.
"""
from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Sequence

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig
from torch.distributed.elastic.multiprocessing.errors import record as elastic_record

from bench import distributed as D
from bench.cli_errors import run_cli
from bench.configs import CONFIG_DIR
from bench.loop.config import check_overrides, register_resolvers
from bench.loop.leaderboard import run_row_markdown
from bench.loop.run import train_and_evaluate
from bench.loop.signals import Interrupted

log = logging.getLogger("bench.train")
register_resolvers()


def _command() -> list[str]:
    """The command line as the user typed it (torchrun's when under it), for metrics.json."""
    if "LOCAL_WORLD_SIZE" in os.environ:
        return ["torchrun", f"--nproc_per_node={os.environ['LOCAL_WORLD_SIZE']}", "-m", "bench.train",
                *sys.argv[1:]]
    return ["python", "-m", "bench.train", *sys.argv[1:]]


@hydra.main(version_base="1.3", config_path="configs", config_name="train")
def main(cfg: DictConfig) -> str:
    hc = HydraConfig.get()
    rank = D.env_rank()
    if rank > 0:
        _quiet_non_main_rank(rank)
    try:
        record = train_and_evaluate(cfg, Path(hc.runtime.output_dir), overrides=list(hc.overrides.task),
                                    experiment=hc.runtime.choices.get("experiment"), command=_command())
    except Interrupted as e:
        log.warning("%s", e)
        sys.exit(128 + e.signum)
    if rank == 0:
        print(run_row_markdown(record))
    return record["status"]


def _quiet_non_main_rank(rank: int) -> None:
    """Ranks other than 0 log warnings and errors only, to the console, marked with their rank
    (torchrun interleaves the ranks' output), and never into the run folder's log file."""
    root = logging.getLogger()
    for h in list(root.handlers):
        if isinstance(h, logging.FileHandler):
            root.removeHandler(h)
            h.close()
    for h in root.handlers:
        h.setFormatter(logging.Formatter(f"[rank {rank}][%(name)s][%(levelname)s] - %(message)s"))
    root.setLevel(logging.WARNING)


def _non_main_overrides() -> list[str]:
    """Hydra overrides for a torchrun rank > 0: no ``.hydra/`` copy of the config and no log file
    in the run folder (rank 0 writes both); the run folder path itself stays the same, since every
    rank reads its checkpoints on ``resume=true``."""
    if "RANK" not in os.environ or int(os.environ["RANK"]) == 0:
        return []
    return ["hydra.output_subdir=null", "hydra/job_logging=stdout"]


def cli(argv: Sequence[str] | None = None) -> None:
    """Entry point: check plain keys first (listing valid ones), then hand over to Hydra."""
    argv = list(sys.argv[1:] if argv is None else argv)
    problem = check_overrides(str(CONFIG_DIR), "train", argv)
    if problem:
        print(f"Error in the command line: {problem}", file=sys.stderr)
        sys.exit(2)
    sys.argv[1:] = argv + _non_main_overrides()
    run_cli(main)  # a clear error prints as one line; HYDRA_FULL_ERROR=1 for the traceback


if __name__ == "__main__":
    # Under torchrun, an uncaught error's traceback goes into the agent's failure summary; each
    # rank then ends without the interpreter's teardown, where gloo sometimes aborts (run_rank).
    D.run_rank(elastic_record(cli))
