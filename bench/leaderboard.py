"""``python -m bench.leaderboard [results_dir=DIR] [format=md|csv|latex]``: the paper's tables.

A thin wrapper over :mod:`bench.loop.leaderboard` (what the tables hold) and
:mod:`bench.pose.tables` (the pose study's own tables); ``configs/leaderboard.yaml`` holds the
options.
"""
from __future__ import annotations

import sys
from pathlib import Path

import hydra
from hydra.utils import to_absolute_path
from omegaconf import DictConfig, OmegaConf

from bench.cli_errors import run_cli
from bench.loop.leaderboard import build, render_csv, render_latex, render_markdown, write_all
from bench.pose.tables import pose_tables, write_pose_tables


@hydra.main(version_base="1.3", config_path="configs", config_name="leaderboard")
def main(cfg: DictConfig) -> None:
    if cfg.format not in ("md", "csv", "latex"):
        raise ValueError(f"format={cfg.format!r}: valid choices are md, csv, latex")
    results_dir = Path(to_absolute_path(str(cfg.results_dir)))
    if not (results_dir / "runs").is_dir() and not (results_dir / "profile").is_dir():
        raise FileNotFoundError(f"{results_dir / 'runs'} does not exist: train first (python -m bench.train "
                                f"results_dir={cfg.results_dir}) or point results_dir= at a results folder")
    figure = OmegaConf.to_container(cfg.main, resolve=True)
    recall = OmegaConf.to_container(cfg.recall, resolve=True)
    lb = build(results_dir, cfg.ap_set, list(cfg.metrics), cfg.classes, figure, recall, list(cfg.budgets_cpu_min))
    command = "python -m bench.leaderboard " + " ".join(sys.argv[1:])
    paths = write_all(lb, Path(to_absolute_path(str(cfg.out_dir))), cfg.title, command.strip(), figure,
                      cfg.ap_set, recall)
    # The leader-follower pose study's runs (pose_metrics.json) have tables of their own.
    pose = pose_tables(results_dir)
    if any(len(df) for df in pose.values()):
        for p in write_pose_tables(pose, Path(to_absolute_path(str(cfg.out_dir)))):
            paths[p.stem + p.suffix] = p
    text = {"md": render_markdown, "latex": render_latex}.get(cfg.format)
    print(text(lb, cfg.title, command.strip()) if text else render_csv(lb))
    print("wrote " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)


if __name__ == "__main__":
    run_cli(main)  # a clear error prints as one line
