"""TensorBoard event files of a training run, where OpenPCDet users look for them: OpenPCDet's
``tools/train.py`` opens ``SummaryWriter(log_dir=output_dir / 'tensorboard')`` on rank 0 only,
and so does this module (``<run dir>/tensorboard``).

With ``log.tensorboard`` on (``auto``, the default, means on when the ``tensorboard`` package is
installed) the main rank writes ``<run dir>/tensorboard/events.out.tfevents.*``:

* every optimizer step (x axis: the run's global step): ``train/loss`` and every loss term
  ``train/<term>``, ``train/lr`` (first parameter group), ``train/grad_norm`` (total L2 norm of
  the gradients before clipping) and ``train/samples_per_s`` (frames of the global batch over
  the step's wall time, data loading included);
* at each evaluation (at the step it follows): ``eval/AP_<set>/<class>/<metric>/<difficulty>``
  for every AP the devkit reports (R11 and R40; ``bbox``, ``bev``, ``3d``, ``aos``), and
  ``eval/recall_<stage>/<metric>_iou<iou>/K<k>`` for the RoI recall curves.

``tensorboard --logdir results/runs`` then shows every run of a sweep side by side (one run per
``<run name>/tensorboard`` folder).
"""
from __future__ import annotations

import importlib.util
import logging
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

SUBDIR = "tensorboard"
AP_EXTRA_KEYS = ("intervals", "meta")   # keys of the ap block that are not classes (bench.eval.kitti_ap)


def tensorboard_enabled(setting: Any) -> bool:
    """``log.tensorboard``: true, false or ``auto`` (on when the tensorboard package is installed).

    Raises:
        ValueError: for another value, naming the key; ImportError: true without the package.
    """
    installed = importlib.util.find_spec("tensorboard") is not None
    if setting == "auto":
        return installed
    if not isinstance(setting, bool):
        raise ValueError(f"log.tensorboard={setting!r}: valid choices are true, false, auto")
    if setting and not installed:
        raise ImportError("log.tensorboard=true needs the tensorboard package: pip install tensorboard "
                          "(or log.tensorboard=auto to skip it when absent)")
    return setting


class TensorBoardLogger:
    """Writes the scalars of the module doc into ``<run_dir>/tensorboard``."""

    def __init__(self, run_dir: Path, world_size: int = 1) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.log_dir = Path(run_dir) / SUBDIR
        self.writer = SummaryWriter(log_dir=str(self.log_dir))
        self.world_size = world_size

    def on_step(self, step: int, losses: dict[str, float], lr: float, grad_norm: float | None, frames: int,
                seconds: float) -> None:
        """One optimizer step: loss terms, learning rate, gradient norm, throughput."""
        w = self.writer
        for name, value in losses.items():
            w.add_scalar(f"train/{name}", value, step)
        w.add_scalar("train/lr", lr, step)
        if grad_norm is not None:
            w.add_scalar("train/grad_norm", grad_norm, step)
        if seconds > 0:
            w.add_scalar("train/samples_per_s", frames * self.world_size / seconds, step)

    def on_evaluation(self, step: int, ap: dict[str, Any] | None, recall: dict[str, Any] | None) -> None:
        """AP of every class / metric / difficulty and the recall curves of one evaluation."""
        w = self.writer
        for cls, metrics in (ap or {}).items():
            if cls in AP_EXTRA_KEYS or not isinstance(metrics, dict):   # intervals, meta; None: no ground truth
                continue
            for metric, sets in metrics.items():
                for ap_set, diffs in (sets or {}).items():
                    for diff, value in (diffs or {}).items():
                        if value is not None:
                            w.add_scalar(f"eval/AP_{ap_set}/{cls}/{metric}/{diff}", value, step)
        ks = (recall or {}).get("ks") or []
        for stage in ("pre_nms", "post_nms"):
            for metric, by_iou in ((recall or {}).get(stage) or {}).items():
                for iou, values in by_iou.items():
                    for k, value in zip(ks, values):
                        w.add_scalar(f"eval/recall_{stage}/{metric}_iou{iou}/K{k}", value, step)
        w.flush()

    def close(self) -> None:
        self.writer.close()


def open_logger(setting: Any, run_dir: Path, is_main: bool, world_size: int = 1) -> TensorBoardLogger | None:
    """The run's logger, or None when off or on a rank other than the main one."""
    if not is_main or not tensorboard_enabled(setting):
        return None
    logger = TensorBoardLogger(run_dir, world_size)
    log.info("TensorBoard event files: %s (tensorboard --logdir %s)", logger.log_dir, Path(run_dir).parent)
    return logger
