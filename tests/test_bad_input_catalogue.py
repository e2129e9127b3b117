"""The bad-input and fault catalogue of docs/bad_input.md, one parametrized case per row.

Every case feeds one bad input (or fault) to the real reader, entry point or training loop and
asserts what the user gets: an error, warning or record whose message names the file, line or
key at fault (and, where the row says so, the fix), or a documented, counted skip. The cases
that need training share four seconds-long runs of ``train=smoke`` on a 12-frame synthetic set
(module fixture ``runs``): a multirun with one failing job, then one run stopped by SIGTERM,
resumed, SIGKILLed, resumed again, its final weights compared bit for bit with the uninterrupted
job's.
"""
from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from kitti_toy import write_toy_root

from bench.data import kitti
from bench.data.types import CLASS_NAMES

REPO = Path(__file__).resolve().parents[1]
CONFIGS = str(REPO / "configs")
FIXTURE_CONFIGS = REPO / "tests" / "fixtures" / "configs"
RANGE = [0, -39.68, -3, 69.12, 39.68, 1]
FRAMES = 12  # synthetic frames of the training runs: 9 train, 3 val


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return {**env, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", **extra}


def _cli(module: str, *args: str, cwd: Path, timeout: int = 300, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, env=_env(**env), capture_output=True,
                          text=True, timeout=timeout, check=False)


def _raised(fn: Callable[[], object], exc: type[BaseException] = Exception) -> str:
    with pytest.raises(exc) as info:
        fn()
    return str(info.value)


def _warned(fn: Callable[[], object], match: str) -> str:
    with pytest.warns(UserWarning, match=match) as rec:
        fn()
    return " ".join(str(w.message) for w in rec)


def _compose(overrides: list[str]):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(CONFIGS, version_base="1.3"):
        return compose("train", overrides=overrides)


GT_LINE = "Car 0.00 0 -1.57 600.0 150.0 700.0 250.0 1.50 1.60 3.90 1.00 1.60 12.00 -1.57"


def _label_set(tmp_path: Path, gt_lines: list[str], pred_lines: list[str] | None) -> tuple[Path, Path]:
    gt, pred = tmp_path / "gt", tmp_path / "pred"
    gt.mkdir()
    (gt / "000000.txt").write_text("\n".join(gt_lines) + "\n")
    if pred_lines is not None:
        pred.mkdir()
        (pred / "000000.txt").write_text("\n".join(pred_lines) + "\n")
    return gt, pred


def _evaluate_dirs(gt: Path, pred: Path) -> dict:
    from bench.eval.label_files import evaluate_dirs

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the small-ground-truth warning: its own case below
        return evaluate_dirs(gt, pred, bootstrap=0)


# ----------------------------------------------------------------------------- readers

def case_truncated_bin(tmp_path: Path) -> tuple[str, list[str]]:
    path = tmp_path / "000000.bin"
    path.write_bytes(b"\0" * 20)
    return _raised(lambda: kitti.read_points(path), kitti.KittiFormatError), [str(path), "20 bytes"]


def case_label_wrong_field_count(tmp_path: Path) -> tuple[str, list[str]]:
    path = tmp_path / "000000.txt"
    path.write_text(GT_LINE + "\nCar 0.00 0 -1.57\n")
    return _raised(lambda: kitti.read_label(path), kitti.KittiFormatError), [f"{path}:2", "15 fields", "got 4"]


def case_label_non_number(tmp_path: Path) -> tuple[str, list[str]]:
    path = tmp_path / "000000.txt"
    path.write_text(GT_LINE.replace(" 12.00 ", " twelve ") + "\n")
    return _raised(lambda: kitti.read_label(path), kitti.KittiFormatError), [f"{path}:1", "field 14 (z)", "'twelve'"]


def case_calib_missing_key(tmp_path: Path) -> tuple[str, list[str]]:
    from kitti_toy import toy_calib

    path = tmp_path / "000000.txt"
    path.write_text("".join(ln + "\n" for ln in toy_calib().to_text().splitlines() if not ln.startswith("Tr_velo")))
    return _raised(lambda: kitti.read_calib(path), kitti.CalibError), [str(path), "Tr_velo_to_cam"]


def case_split_names_missing_frame(tmp_path: Path) -> tuple[str, list[str]]:
    from bench.data.dataset import KittiDataset

    root = write_toy_root(tmp_path / "root", num_frames=4)
    split = root / "ImageSets" / "train.txt"
    split.write_text(split.read_text() + "000099\n")
    msg = _raised(lambda: KittiDataset(root, "train", CLASS_NAMES, RANGE), FileNotFoundError)
    return msg, [f"{split}:3", "'000099'", "000099.bin"]


def case_gt_negative_size_in_eval(tmp_path: Path) -> tuple[str, list[str]]:
    gt, pred = _label_set(tmp_path, [GT_LINE, GT_LINE.replace(" 1.60 3.90 ", " -1.60 3.90 ")], [GT_LINE + " 0.9"])
    msg = _raised(lambda: _evaluate_dirs(gt, pred), kitti.KittiFormatError)
    return msg, [f"{gt / '000000.txt'}:2", "negative size"]


def case_gt_negative_size_in_training(tmp_path: Path) -> tuple[str, list[str]]:
    from bench.data.dataset import KittiDataset

    root = write_toy_root(tmp_path / "root", num_frames=4)
    label = root / "training" / "label_2" / "000001.txt"
    lines = label.read_text().splitlines()
    f = lines[0].split()
    f[9] = "-" + f[9]                                  # the first object's width
    label.write_text("\n".join([" ".join(f), *lines[1:]]) + "\n")
    ds = KittiDataset(root, "train", CLASS_NAMES, RANGE)
    return _raised(lambda: ds[ds.frame_ids.index("000001")], kitti.KittiFormatError), [f"{label}:1", "negative size"]


def case_gt_negative_size_in_a_loader_worker(tmp_path: Path) -> tuple[str, list[str]]:
    """The same label read in a DataLoader worker (train=cpu has one): still one clear line."""
    from torch.utils.data import DataLoader

    from bench.cli_errors import is_clear_error, one_line
    from bench.data.dataset import KittiDataset, collate

    root = write_toy_root(tmp_path / "root", num_frames=2)
    label = root / "training" / "label_2" / "000001.txt"
    label.write_text(label.read_text().replace(" 1.5", " -1.5", 1))
    loader = DataLoader(KittiDataset(root, "train", CLASS_NAMES, RANGE), batch_size=1, num_workers=1,
                        collate_fn=collate)
    with pytest.raises(kitti.KittiFormatError) as info:
        next(iter(loader))
    assert is_clear_error(info.value)
    line = one_line(info.value)
    assert "\n" not in line and "Traceback" not in line and "DataLoader worker" not in line, line
    return line, [f"{label}:", "negative size", "HYDRA_FULL_ERROR=1"]


def case_prediction_non_finite(tmp_path: Path) -> tuple[str, list[str]]:
    gt, pred = _label_set(tmp_path, [GT_LINE], [GT_LINE + " 0.9", GT_LINE + " nan"])
    msg = _raised(lambda: _evaluate_dirs(gt, pred), kitti.KittiFormatError)
    return msg, [f"{pred / '000000.txt'}:2", "field 16 (score)", "'nan'"]


def case_prediction_negative_size(tmp_path: Path) -> tuple[str, list[str]]:
    gt, pred = _label_set(tmp_path, [GT_LINE], [GT_LINE.replace(" 3.90 ", " -3.90 ") + " 0.9"])
    msg = _raised(lambda: _evaluate_dirs(gt, pred), kitti.KittiFormatError)
    return msg, [f"{pred / '000000.txt'}:1", "negative size"]


def case_pred_dir_missing(tmp_path: Path) -> tuple[str, list[str]]:
    gt, _ = _label_set(tmp_path, [GT_LINE], None)
    typo = tmp_path / "predictoins"
    msg = _raised(lambda: _evaluate_dirs(gt, typo), FileNotFoundError)
    (tmp_path / "empty").mkdir()                       # an empty folder stays a valid "no detections"
    assert _evaluate_dirs(gt, tmp_path / "empty")["Car"]["3d"]["R40"]["easy"] == 0.0
    return msg, [str(typo), "pred_dir"]


def case_unknown_prediction_class(tmp_path: Path) -> tuple[str, list[str]]:
    from bench.eval.label_files import evaluate_dirs

    gt, pred = _label_set(tmp_path, [GT_LINE], [GT_LINE + " 0.9", GT_LINE.replace("Car", "Bus") + " 0.8"])
    msg = _warned(lambda: evaluate_dirs(gt, pred, bootstrap=0), "unknown class")
    return msg, ["'Bus': 1", "ignored 1 predictions"]


def case_unknown_sampler_class(tmp_path: Path) -> tuple[str, list[str]]:
    from bench.data.gt_database import GTSampler

    root = write_toy_root(tmp_path / "root", num_frames=4)
    return _raised(lambda: GTSampler(root, CLASS_NAMES, {"Truck": 3}), ValueError), ["Truck", "sample_counts"]


def case_small_ground_truth(tmp_path: Path) -> tuple[str, list[str]]:
    """A perfect prediction on one frame: AP_R40 cannot reach 100, and a warning says why."""
    from bench.eval.kitti_ap import evaluate

    gt = kitti.parse_label_text(GT_LINE + "\n")
    pred = dataclasses.replace(gt, score=np.ones(1))
    result: dict = {}
    msg = _warned(lambda: result.update(evaluate([gt, gt], [pred, pred], bootstrap=0)), "too little ground truth")
    assert result["Car"]["3d"]["R40"]["easy"] == 2.5 and result["meta"]["small_ground_truth"]["Car"]["easy"] == 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for n in (1, 5, 20, 40, 41, 60):              # the cap docs/bad_input.md quotes: (N - 1) / 40
            r = evaluate([gt] * n, [pred] * n, bootstrap=0, classes=("Car",))
            assert r["Car"]["3d"]["R40"]["easy"] == pytest.approx(100 * min(n - 1, 40) / 40), n
            assert bool(r["meta"]["small_ground_truth"]) == (n < 41)
    return msg, ["Car easy 2", "41 objects"]


# ----------------------------------------------------------------------------- configuration

def case_wrong_type(tmp_path: Path) -> tuple[str, list[str]]:
    from bench.loop.config import check_overrides

    assert check_overrides(CONFIGS, "train", ["train.epochs=3", "train.lr=1", "threads=2"]) is None
    msg = check_overrides(CONFIGS, "train", ["train=smoke", "train.epochs=abc"]) or ""
    sweep = check_overrides(CONFIGS, "train", ["seed=0,1,x"]) or ""
    assert "seed=x" in sweep and "an int" in sweep
    return msg, ["train.epochs=abc", "expected an int", "the string 'abc'"]


def case_unknown_key(tmp_path: Path) -> tuple[str, list[str]]:
    from bench.loop.config import check_overrides

    return check_overrides(CONFIGS, "train", ["train.epoch=3"]) or "", ["train.epoch", "epochs", "batch_size"]


def case_unknown_model(tmp_path: Path) -> tuple[str, list[str]]:
    from hydra.errors import MissingConfigException

    return _raised(lambda: _compose(["model=nope"]), MissingConfigException), ["model/nope", "pointpillars_cpu"]


def case_missing_kitti(tmp_path: Path) -> tuple[str, list[str]]:
    from bench.data.default import DatasetNotFoundError, ensure_dataset

    root = tmp_path / "d" / "kitti"
    msg = _raised(lambda: ensure_dataset(_compose(["dataset=kitti", f"data_dir={tmp_path / 'd'}"]).dataset),
                  DatasetNotFoundError)
    assert f"out_dir={root}" not in msg                # never "generate synthetic data into kitti/"
    return msg, [str(root), "For real KITTI", "dataset.root=", "dataset=synth"]


def case_dataset_root_typo(tmp_path: Path) -> tuple[str, list[str]]:
    from bench.data.default import DatasetNotFoundError, ensure_dataset

    typo = tmp_path / "synth_tyni"
    cfg = _compose(["dataset=synth_tiny", f"data_dir={tmp_path}", f"dataset.root={typo}"])
    msg = _raised(lambda: ensure_dataset(cfg.dataset), DatasetNotFoundError)
    assert not typo.exists() and list(tmp_path.iterdir()) == []    # nothing generated anywhere
    return msg, [str(typo), "dataset.cache_root="]


@pytest.fixture(scope="module")
def cached_root(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    """A 2-frame synth_tiny root generated through the data layer, and the overrides that made it."""
    from bench.data.default import ensure_dataset

    data = tmp_path_factory.mktemp("cache")
    overrides = ["dataset=synth_tiny", f"data_dir={data}", "dataset.generate.num_frames=2",
                 "+dataset.generate.workers=1", "+dataset.generate.progress=false"]
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append  # type: ignore[method-assign]
    logging.getLogger("bench.data.default").addHandler(handler)
    try:
        root = ensure_dataset(_compose(overrides).dataset)
    finally:
        logging.getLogger("bench.data.default").removeHandler(handler)
    said = " ".join(r.getMessage() for r in records)
    assert str(root) in said and "2 hdl64 frames" in said, said     # where and how much
    return root, overrides


def case_generation_says_where_and_how_much(tmp_path: Path, cached_root) -> tuple[str, list[str]]:
    from bench.data.default import ensure_dataset

    root, overrides = cached_root
    assert ensure_dataset(_compose(overrides).dataset) == root      # same parameters: reused
    meta = json.loads((root / "synth_meta.json").read_text())
    return json.dumps(meta), ['"frames": 2', '"val_fraction": 0.25']


@pytest.mark.parametrize("override, needles", [
    ("dataset.generate.sensor=ugv32", ["sensor: 'hdl64' there, 'ugv32' asked"]),
    ("+dataset.generate.sensor_overrides.azimuth_step_deg=0.17",
     ["sensor_overrides: None there, {'azimuth_step_deg': 0.17} asked"]),
    ("+dataset.generate.scene_config.cars=9.0", ["scene_config: None there, {'cars': 9.0} asked"]),
    ("+dataset.generate.val_fraction=0.5", ["val_fraction: None there, 0.5 asked"]),
    ("dataset.generate.beam_order=bottom_first", ["beam_order: 'top_first' there, 'bottom_first' asked"]),
], ids=["sensor", "sensor_override", "scene", "split", "beam_order"])
def test_cached_generated_root_with_other_parameters(cached_root, override: str, needles: list[str]) -> None:
    """The block is compared with the one recorded at generation (generate.json); the root is
    pinned, since the default root's name also carries the sensor."""
    from bench.data.default import ensure_dataset
    from bench.data.generated import GeneratedDatasetMismatch

    root, overrides = cached_root
    pinned = [*overrides, f"dataset.cache_root={root}", override]
    msg = _raised(lambda: ensure_dataset(_compose(pinned).dataset), GeneratedDatasetMismatch)
    for n in [str(root), "generate.json", "dataset.cache_root=", *needles]:
        assert n in msg, (n, msg)


def test_cached_target_generator_root_with_other_parameters(tmp_path: Path) -> None:
    """A ``_target_`` generator's root is checked against the block recorded at generation."""
    from omegaconf import OmegaConf

    from bench.data.default import ensure_dataset as ensure_generated
    from bench.data.generated import GeneratedDatasetMismatch

    block = {"_target_": "bench.pose.sequences.generate_training_set", "num_frames": 2, "seed": 0, "progress": False}
    cfg = OmegaConf.create({"root": str(tmp_path / "ugv"), "generate": block})
    root = ensure_generated(cfg)
    assert ensure_generated(cfg) == root
    msg = _raised(lambda: ensure_generated(OmegaConf.create({"root": str(root), "generate": {**block, "seed": 1}})),
                  GeneratedDatasetMismatch)
    assert "seed: 0 there, 1 asked" in msg and "generate.json" in msg, msg


# ----------------------------------------------------------------------------- loop parts

def case_nan_loss(tmp_path: Path) -> tuple[str, list[str]]:
    from torch import nn

    from bench.data.types import Batch
    from bench.loop import engine

    class NanLoss(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.w = nn.Parameter(torch.ones(1))

        def loss(self, points, boxes, labels):
            return {"loss": self.w.sum() * float("nan")}

    model = NanLoss()
    opt, sched = engine.build_optimizer(model, lr=0.01, weight_decay=0.0, total_steps=2)
    batches = [Batch(["000000"], [torch.zeros(3, 4)], [torch.zeros(0, 7)], [torch.zeros(0, dtype=torch.long)])]
    msg = _raised(lambda: engine.train_one_epoch(model, batches, opt, sched, device="cpu", epoch=0, num_batches=1,
                                                 step=0, progress=False), engine.NonFiniteLoss)
    assert torch.equal(model.w.detach(), torch.ones(1))   # the bad step never touched the weights
    return msg, ["loss is nan", "iteration 1", "epoch 1, batch 1"]


def case_progress_off_a_terminal(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[str, list[str]]:
    import bench.progress

    monkeypatch.setattr(bench.progress, "PROGRESS_INTERVAL_S", 0.0)
    out = io.StringIO()                               # not a terminal
    for _ in bench.progress.progress_bar(range(3), desc="epoch 1/2", stream=out):
        pass
    text = out.getvalue()
    assert "\r" not in text and text.endswith("\n") and len(text.splitlines()) >= 2
    return text, ["epoch 1/2", "3/3"]


def case_run_folder_in_use(tmp_path: Path) -> tuple[str, list[str]]:
    from bench.loop.run_lock import RunFolderInUse, hold

    with hold(tmp_path / "run"):
        msg = _raised(lambda: hold(tmp_path / "run").__enter__(), RunFolderInUse)
    with hold(tmp_path / "run"):                      # released when the holder is done
        pass
    return msg, [str(tmp_path / "run"), f"pid {os.getpid()}", "run_name="]


CASES = {name[len("case_"):]: fn for name, fn in dict(globals()).items() if name.startswith("case_")}


@pytest.mark.parametrize("name", sorted(CASES))
def test_catalogue(name: str, tmp_path: Path, request: pytest.FixtureRequest) -> None:
    fn = CASES[name]
    extra = [request.getfixturevalue(a) for a in fn.__code__.co_varnames[1:fn.__code__.co_argcount]]
    message, needles = fn(tmp_path, *extra)
    for needle in needles:
        assert needle in message, (needle, message)


# ----------------------------------------------------------------------------- command lines

def _error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.strip() and "Warning" not in ln and not ln.startswith("  ")]


def test_cli_clear_error_is_one_line_and_leaves_no_folder(tmp_path: Path) -> None:
    gt, _ = _label_set(tmp_path, [GT_LINE], None)
    before = sorted(p.name for p in tmp_path.iterdir())
    args = (f"gt_dir={gt}", f"pred_dir={tmp_path / 'nope'}", "bootstrap=0")
    proc = _cli("bench.eval", *args, cwd=tmp_path)
    assert proc.returncode == 1
    lines = _error_lines(proc.stderr)
    assert len(lines) == 1 and lines[0].startswith("Error: prediction folder") and str(tmp_path / "nope") in lines[0]
    assert "Traceback" not in proc.stderr and "HYDRA_FULL_ERROR=1" in lines[0]
    full = _cli("bench.eval", *args, cwd=tmp_path, HYDRA_FULL_ERROR="1")
    assert full.returncode == 1 and "Traceback (most recent call last)" in full.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == before       # no outputs/<timestamp>/ (nor a log)


def test_cli_wrong_type_fails_at_start(tmp_path: Path) -> None:
    proc = _cli("bench.train", "train.epochs=abc", f"results_dir={tmp_path / 'r'}", f"data_dir={tmp_path / 'd'}",
                cwd=tmp_path, timeout=120)
    assert proc.returncode == 2 and "train.epochs=abc: expected an int" in proc.stderr, proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == []        # nothing generated, built or written


# ----------------------------------------------------------------------------- training runs

def _train_args(data: Path, results: Path) -> list[str]:
    # train.progress=True as a sweep spells it in run_name (a multirun writes the parsed value)
    return ["train=smoke", "train.epochs=3", "dataset=synth_tiny", f"dataset.generate.num_frames={FRAMES}",
            f"data_dir={data}", f"results_dir={results}", "threads=1", "train.progress=True"]


RUN = (f"pointpillars_cpu_synth_tiny_s0__dataset.generate.num_frames={FRAMES},train.epochs=3,"
       f"train.progress=True,train=smoke")


def _record(results: Path, run: str = RUN) -> dict:
    return json.loads((results / "runs" / run / "metrics.json").read_text())


def _prepare_data(data: Path) -> dict[str, str]:
    """Generate the runs' dataset, then break it: NaN/inf rows in every train cloud, NaN rows in
    the first val cloud and an empty second val cloud. Returns the broken frames' ids."""
    from bench.synth import generate

    root = data / f"synth_tiny_n{FRAMES}_s0"
    generate(root, FRAMES, sensor="hdl64", seed=0, workers=1, progress=False)
    velodyne = root / "training" / "velodyne"
    bad = np.array([[np.nan, 1, 1, 0], [5, np.inf, 0, 0]], dtype=np.float32)
    for fid in (root / "ImageSets" / "train.txt").read_text().split():
        pts = kitti.read_points(velodyne / f"{fid}.bin")
        kitti.write_points(velodyne / f"{fid}.bin", np.concatenate([pts, bad]))
    val = (root / "ImageSets" / "val.txt").read_text().split()
    pts = kitti.read_points(velodyne / f"{val[0]}.bin")
    kitti.write_points(velodyne / f"{val[0]}.bin", np.concatenate([pts, bad, bad]))
    (velodyne / f"{val[1]}.bin").write_bytes(b"")
    return {"nan_val": val[0], "empty_val": val[1]}


def _start(args: list[str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen(args, cwd=cwd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _signal_after(proc: subprocess.Popen, pointer: Path, checkpoint: str, sig: signal.Signals) -> str:
    """Send ``sig`` to the run's process group once its checkpoint pointer names ``checkpoint``."""
    deadline = time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            if json.loads(pointer.read_text())["file"] == checkpoint:
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.02)
    assert proc.poll() is None, f"the run ended before {checkpoint}"
    os.killpg(proc.pid, sig)
    return proc.communicate(timeout=300)[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """1. the reference: a multirun whose second job cannot be built; 2. the same run stopped by
    SIGTERM (to the process group) after epoch 1, 3. resumed and SIGKILLed (no handler, no
    checkpoint on the way out) after epoch 2, 4. resumed to the end."""
    cwd = tmp_path_factory.mktemp("runs")
    data = cwd / "data"
    out: dict = {"cwd": cwd, "broken": _prepare_data(data), "ref": cwd / "ref", "faults": cwd / "faults"}
    out["multirun"] = subprocess.run(
        [sys.executable, "-m", "bench.train", "-m", "model=pointpillars_cpu,broken_channels",
         *_train_args(data, out["ref"]), f"hydra.searchpath=[file://{FIXTURE_CONFIGS}]"],
        cwd=cwd, env=_env(), capture_output=True, text=True, timeout=600, check=False)
    args = [sys.executable, "-m", "bench.train", "model=pointpillars_cpu", *_train_args(data, out["faults"])]
    pointer = out["faults"] / "runs" / RUN / "checkpoints" / "latest.json"
    term = _start(args, cwd)
    out["term"] = {"stderr": _signal_after(term, pointer, "epoch_001.pt", signal.SIGTERM), "rc": term.returncode,
                   "record": _record(out["faults"])}
    kill = _start([*args, "resume=true"], cwd)
    out["kill"] = {"stderr": _signal_after(kill, pointer, "epoch_002.pt", signal.SIGKILL), "rc": kill.returncode,
                   "record": _record(out["faults"])}
    out["resume"] = subprocess.run([*args, "resume=true"], cwd=cwd, env=_env(), capture_output=True, text=True,
                                   timeout=600, check=False)
    return out


def _weights(results: Path) -> dict[str, torch.Tensor]:
    return torch.load(results / "runs" / RUN / "checkpoints" / "epoch_003.pt", weights_only=False)["model"]


def test_failing_multirun_job_is_recorded_and_the_others_go_on(runs: dict) -> None:
    proc = runs["multirun"]
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert _record(runs["ref"])["status"] == "completed", proc.stderr[-3000:]
    failed = _record(runs["ref"], RUN.replace("pointpillars_cpu", "broken_channels"))
    assert failed["status"] == "failed"
    for needle in ("in_channels", "48", "does not match"):
        assert needle in failed["error"]["message"], failed["error"]["message"]
    assert "Traceback" not in proc.stderr and "Error: " in proc.stderr


def test_nonfinite_and_empty_clouds_are_counted_per_split(runs: dict) -> None:
    rec = _record(runs["ref"])
    val, train = rec["skipped_frames"]["val"], rec["skipped_frames"]["train"]
    assert val == {"nonfinite_points": 4, "frames_with_nonfinite": 1, "empty_frames": 1}, val
    assert train == rec["train"]["skipped_frames"] and train["frames_with_nonfinite"] >= 1
    assert train["nonfinite_points"] == 2 * train["frames_with_nonfinite"] and train["empty_frames"] == 0
    log = (runs["ref"] / "runs" / RUN / "train.log").read_text()
    assert "val split: skipped while reading" in log and "skipped_frames.val" in log


def test_progress_bars_off_a_terminal_are_lines(runs: dict) -> None:
    err = runs["multirun"].stderr
    assert "\r" not in err and "epoch 1/3" in err, err[-2000:]


def test_sigterm_checkpoints_and_names_the_checkpoint(runs: dict) -> None:
    r = runs["term"]
    assert r["rc"] == 128 + signal.SIGTERM, r["stderr"][-3000:]
    assert r["record"]["status"] == "interrupted"
    msg = r["record"]["error"]["message"]
    assert "SIGTERM" in msg and "checkpoints/" in msg and ".pt" in msg and "resume=true" in msg, msg


def test_sigkill_then_resume_ends_with_the_uninterrupted_weights(runs: dict) -> None:
    r = runs["kill"]
    assert r["rc"] == -signal.SIGKILL and r["record"]["status"] == "running"    # nothing ran on the way out
    done = runs["resume"]
    assert done.returncode == 0, done.stderr[-3000:]
    rec = _record(runs["faults"])
    assert rec["status"] == "completed" and rec["train"]["resumed_from"]["file"] == "epoch_002.pt"
    log = (runs["faults"] / "runs" / RUN / "train.log").read_text()
    assert "resuming from" in log and "epoch_002.pt" in log
    ref = _record(runs["ref"])
    assert rec["train"]["loss_history"] == ref["train"]["loss_history"] and rec["ap"] == ref["ap"]
    a, b = _weights(runs["faults"]), _weights(runs["ref"])
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_second_identical_run_refuses_naming_folder_and_process(runs: dict) -> None:
    """A live holder of the run folder (here a process that only holds its lock): the second
    run refuses at start, touching nothing in the folder."""
    cwd, results = runs["cwd"], runs["cwd"] / "twice"
    run_dir = results / "runs" / RUN
    holder = subprocess.Popen(
        [sys.executable, "-c", ("import sys, time\nfrom bench.loop.run_lock import hold\n"
                                "with hold(sys.argv[1]):\n    print('held', flush=True)\n    time.sleep(120)\n"),
         str(run_dir)],
        cwd=cwd, env=_env(), stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        (run_dir / "metrics.json").write_text('{"status": "running"}\n')
        proc = subprocess.run([sys.executable, "-m", "bench.train", "model=pointpillars_cpu",
                               *_train_args(cwd / "data", results)], cwd=cwd,
                              env=_env(), capture_output=True, text=True, timeout=300, check=False)
    finally:
        holder.kill()
        holder.wait()
    assert proc.returncode == 1
    lines = _error_lines(proc.stderr)
    assert len(lines) == 1 and str(run_dir) in lines[0] and f"pid {holder.pid}" in lines[0], proc.stderr
    assert (run_dir / "metrics.json").read_text() == '{"status": "running"}\n'      # nothing cleared
    assert not (run_dir / "checkpoints").exists()
