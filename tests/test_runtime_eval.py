"""Evaluation through a deployment runtime (``python -m bench.eval checkpoint=... runtime=...``,
:func:`bench.api.evaluate_checkpoint`): the val split predicted with the network in ONNX Runtime
scores as the torch evaluation of the same checkpoint does.

The checkpoint is a seconds-long smoke run (2 steps) on synth_tiny (4 val frames) with the score threshold
at 0, so every frame keeps its 50 best boxes after NMS: such a model scores AP 0, so the AP check
alone would prove little; what can fail are the detections (each box and score within 1e-4 of
torch's, read back from both evaluations' prediction files) and the RoI recall, which is not 0.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench import api
from bench.data.kitti import read_label

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(importlib.util.find_spec("onnxruntime") is None,
                                 reason="onnxruntime not installed (pip install 'lidar-bench[onnx]')")]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> api.Run:
    tmp = tmp_path_factory.mktemp("runtime_eval")
    run = api.train(["model=pointpillars_cpu", "train=smoke", "dataset=synth_tiny", f"data_dir={tmp / 'data'}",
                     f"results_dir={tmp / 'results'}", "threads=1", "eval.bootstrap=0", "log.tensorboard=false",
                     "train.epochs=1", "train.max_batches_per_epoch=2", "eval.bev_frames=0",
                     "model.detector.postprocess.score_threshold=0.0", "model.detector.postprocess.max_detections=50",
                     "dataset.generate.num_frames=12"])
    assert run.status == "completed", run.record.get("error")
    return run


def _numbers(tree: Any, prefix: str = "") -> dict[str, float]:
    """Every number of a nested AP / recall block, by its path."""
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() for k, v in _numbers(sub, f"{prefix}/{key}").items()}
    if isinstance(tree, list):
        return {k: v for i, sub in enumerate(tree) for k, v in _numbers(sub, f"{prefix}[{i}]").items()}
    return {prefix: float(tree)} if isinstance(tree, (int, float)) else {}


def _rows(pred_dir: Path) -> dict[str, np.ndarray]:
    """(K, 8) location, dimensions, rotation_y, score of each frame's prediction file."""
    out = {}
    for f in sorted(pred_dir.glob("*.txt")):
        o = read_label(f)
        out[f.stem] = np.concatenate([o.location, o.dimensions, o.rotation_y[:, None], o.score[:, None]], axis=1) \
            if len(o) else np.zeros((0, 8))
    return out


def test_onnxruntime_fp32_evaluation_gives_torch_detections_and_ap(run: api.Run, tmp_path: Path) -> None:
    rec = api.evaluate_checkpoint(run.run_dir, runtime="onnxruntime", precision="fp32", out_dir=tmp_path / "ort")
    assert rec["runtime"] == "onnxruntime" and rec["speed"]["runtime"] == "onnxruntime"
    assert set(rec["deployed"]["stage_precision"].values()) == {"fp32"} and rec["deployed"]["calibration"] is None
    assert rec["speed"]["outside_runtime"] == ["postprocess", "voxelize"]
    assert rec["val_frames"] == run.record["val_frames"] >= 3

    ours, torch_rows = _rows(tmp_path / "ort" / "predictions"), _rows(run.run_dir / "predictions")
    assert list(ours) == list(torch_rows) and len(ours) == rec["val_frames"]
    for fid, rows in ours.items():
        assert rows.shape == torch_rows[fid].shape and len(rows) > 0, fid
        assert np.abs(rows - torch_rows[fid]).max() < 1e-4, (fid, np.abs(rows - torch_rows[fid]).max())

    got, want = _numbers(rec["ap"]), _numbers(run.record["ap"])
    assert set(got) == set(want) and all(abs(got[k] - want[k]) < 1e-6 for k in got)
    got, want = _numbers(rec["recall"]), _numbers(run.record["recall"])
    assert set(got) == set(want) and all(abs(got[k] - want[k]) < 1e-6 for k in got)
    assert max(want.values()) > 0                       # the recall compared is not all zeros


def test_runtime_evaluation_refuses_an_unsupported_pair_before_loading(run: api.Run) -> None:
    from bench.deploy.runtimes import UnsupportedPrecision

    with pytest.raises(UnsupportedPrecision, match="supported here are fp32, int8"):
        api.evaluate_checkpoint(run.run_dir, runtime="onnxruntime", precision="bf16")
    with pytest.raises(ValueError, match="valid choices are torch, onnxruntime, openvino"):
        api.evaluate_checkpoint(run.run_dir, runtime="tensorrt")


def test_dataset_root_scores_the_val_split_of_another_root(run: api.Run, tmp_path: Path) -> None:
    """``dataset_root=``: the same run scored on a copy of its root whose val clouds are emptied
    predicts other boxes (the same ones for every frame: with score threshold 0 the untrained
    head's output on an empty grid), so the copy, not the run's root, was read; the run's own
    root through the same path reproduces its record; a missing folder is named."""
    import shutil

    root = Path(run.record["config"]["dataset"]["root"])
    same = api.evaluate_checkpoint(run.run_dir, out_dir=tmp_path / "same", dataset_root=root)
    assert same["dataset_root"] == str(root)
    got, want = _numbers(same["ap"]), _numbers(run.record["ap"])
    assert set(got) == set(want) and all(abs(got[k] - want[k]) < 1e-6 for k in got)

    copy = tmp_path / "root_copy"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("gt_database"))
    for fid in (copy / "ImageSets" / "val.txt").read_text().split():
        (copy / "training" / "velodyne" / f"{fid}.bin").write_bytes(b"")
    empty = api.evaluate_checkpoint(run.run_dir, out_dir=tmp_path / "empty", dataset_root=copy)
    assert empty["dataset_root"] == str(copy) and empty["val_frames"] == same["val_frames"]
    on_empty, on_same = _rows(tmp_path / "empty" / "predictions"), _rows(tmp_path / "same" / "predictions")
    assert list(on_empty) == list(on_same) and len(on_empty) >= 3
    first = next(iter(on_empty.values()))
    assert all(rows.shape == first.shape and np.array_equal(rows, first) for rows in on_empty.values())
    assert any(rows.shape != first.shape or not np.array_equal(rows, first) for rows in on_same.values())
    with pytest.raises(FileNotFoundError, match="dataset_root=.*no_such_root"):
        api.evaluate_checkpoint(run.run_dir, dataset_root=tmp_path / "no_such_root")
