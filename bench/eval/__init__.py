"""Evaluation: KITTI AP exactly as the official devkit (:mod:`bench.eval.kitti_ap`), folders of
KITTI labels (:mod:`bench.eval.label_files`), RoI recall (:mod:`bench.eval.recall`) and bootstrap
intervals (:mod:`bench.eval.bootstrap`). ``python -m bench.eval`` is the command line.

Submodules import lazily so ``import bench.eval`` stays cheap.
"""
from __future__ import annotations

from bench.eval import recall
from bench.eval.kitti_ap import evaluate
from bench.eval.label_files import evaluate_dirs

__all__ = ["evaluate", "evaluate_dirs", "roi_recall", "proposal_recall", "write_recall"]


def __getattr__(name: str):
    if name == "evaluate":
        return evaluate
    if name == "evaluate_dirs":
        return evaluate_dirs
    if name in ("roi_recall", "proposal_recall", "write_recall"):
        return getattr(recall, name)
    raise AttributeError(f"module 'bench.eval' has no attribute {name!r}")
