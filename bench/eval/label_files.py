"""KITTI label folders -> :func:`bench.eval.kitti_ap.evaluate`.

``evaluate_dirs(gt_dir, pred_dir, split_file=None)`` reads ``gt_dir/NNNNNN.txt`` (ground truth,
15 fields a line) and ``pred_dir/NNNNNN.txt`` (predictions, 16 fields: the score last) for the
frames of ``split_file`` (one id a line) or, without one, every ``*.txt`` in ``gt_dir``. A frame
without a prediction file counts as no detections (one warning gives their number); a
``pred_dir`` that does not exist is an error naming it (an empty folder is "no detections"). A
malformed prediction line, a non-finite value or a negative size raises
:class:`bench.data.kitti.KittiFormatError` naming the file and the line.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from bench.data.kitti import KittiFormatError, empty_objects, parse_label_text, read_label
from bench.data.types import KittiObjects
from bench.eval.kitti_ap import evaluate


def frame_ids(gt_dir: str | os.PathLike, split_file: str | os.PathLike | None = None) -> list[str]:
    """Frame ids of a split file (blank lines skipped) or of every label in ``gt_dir``, sorted."""
    if split_file is not None:
        path = Path(split_file)
        if not path.is_file():
            raise FileNotFoundError(f"split file {path} not found")
        ids = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
        for lineno, fid in enumerate(ids, 1):
            if len(fid.split()) != 1:
                raise KittiFormatError(f"{path}:{lineno}: expected one frame id, got {fid[:60]!r}")
        return ids
    gt = Path(gt_dir)
    if not gt.is_dir():
        raise FileNotFoundError(f"ground-truth folder {gt} not found")
    return sorted(p.stem for p in gt.glob("*.txt"))


def read_predictions(path: Path) -> KittiObjects:
    """A prediction file: 16 fields a line; errors name the file and line."""
    text = path.read_text()
    objs = parse_label_text(text, source=str(path))
    if len(objs) == 0:
        return empty_objects(with_score=True)
    lines = [i for i, ln in enumerate(text.splitlines(), 1) if ln.split()]
    if objs.score is None:
        raise KittiFormatError(f"{path}:{lines[0]}: prediction lines need 16 fields (a score last), got 15")
    neg = np.flatnonzero((objs.dimensions < 0).any(1) & (np.char.lower(objs.name.astype(str)) != "dontcare"))
    if len(neg):
        raise KittiFormatError(f"{path}:{lines[neg[0]]}: negative size (h, w, l) = {objs.dimensions[neg[0]].tolist()}")
    return objs


def load_dirs(gt_dir, pred_dir, split_file=None) -> tuple[list[str], list[KittiObjects], list[KittiObjects]]:
    """Read ground truth and predictions; warns once about frames without a prediction file."""
    if not Path(pred_dir).is_dir():  # a typo must not score as "no detections" (AP 0)
        raise FileNotFoundError(f"prediction folder {pred_dir} not found (pred_dir=...; an empty folder "
                                f"is the way to say 'no detections')")
    ids = frame_ids(gt_dir, split_file)
    gts, preds, missing = [], [], 0
    for fid in ids:
        gt_path = Path(gt_dir) / f"{fid}.txt"
        if not gt_path.is_file():
            raise FileNotFoundError(f"ground-truth label {gt_path} not found")
        gts.append(read_label(gt_path))
        p = Path(pred_dir) / f"{fid}.txt"
        if p.is_file():
            preds.append(read_predictions(p))
        else:
            missing += 1
            preds.append(empty_objects(with_score=True))
    if missing:
        warnings.warn(f"{missing} of {len(ids)} frames have no prediction file in {pred_dir}; "
                      f"they count as frames without detections", stacklevel=2)
    return ids, gts, preds


def evaluate_dirs(gt_dir, pred_dir, split_file=None, **kwargs) -> dict:
    """:func:`bench.eval.kitti_ap.evaluate` over KITTI label folders (``kwargs`` pass through)."""
    _, gts, preds = load_dirs(gt_dir, pred_dir, split_file)
    return evaluate(gts, preds, **kwargs)
