"""DDP training: two gloo processes holding half of each global batch train the same weights as
one process holding all of it (same seed, sync BN, gradient clipping on), through the loop's own
``bench.loop.run.fit``; and the sampler split that makes this possible.

Both runs are in float64. In float32 the two runs sum the same terms in different orders (BN
statistics over one frame per rank, then all-reduced; DDP's averaged gradient buckets), and this
network at initialisation amplifies that rounding: its backbone and PFN gradients differ by
1-5 % between the two summation orders (what this test measured when it ran in float32),
while in float64 the same comparison meets the tolerances below (1e-8 of each tensor's scale). Float64 therefore
tests what the test is for - that the distributed algorithm (sampler split, per-frame
augmentation and point shuffle, synchronised BN forward and backward, DDP's gradient averaging,
clipping, AdamW, one-cycle) is the single-process one - without float32 noise hiding a real bug.
"""
from __future__ import annotations

import dataclasses
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from hydra import compose, initialize_config_dir

from models.build import build_detector

REPO = Path(__file__).resolve().parents[1]
OVERRIDES = ["train=smoke", "dataset=synth_tiny", "model=pointpillars_cpu", "dist.sync_bn=true",
             "train.batch_size=2", "train.epochs=2", "train.max_batches_per_epoch=1", "train.grad_clip=0.5",
             "train.num_workers=0", "threads=1",
             # Off here: with channels-last or batched anchor targets the 2-rank weights agree with
             # the single process to ~1.6e-10 only, not this test's 1e-8 relative (docs/training_speed.md)
             "train.speed.channels_last=false", "train.speed.batch_targets=false"]


def _cfg(data_dir: Path, overrides: list[str] | None = None):
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        return compose("train", overrides=[*(OVERRIDES if overrides is None else overrides), f"data_dir={data_dir}"])


class _Float64:
    """The training dataset with float64 points and boxes (see the module doc)."""

    def __init__(self, ds) -> None:
        self.ds = ds

    def __getattr__(self, name: str):
        return getattr(self.ds, name)

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int):
        s = self.ds[i]
        return dataclasses.replace(s, points=s.points.double(), boxes=s.boxes.double())


def _train(cfg, ckpt_dir: Path, ctx=None) -> dict[str, torch.Tensor]:
    """Train in float64, restoring torch's default dtype after (the reference run is in-process)."""
    default = torch.get_default_dtype()
    try:
        return _train64(cfg, ckpt_dir, ctx)
    finally:
        torch.set_default_dtype(default)


def _train64(cfg, ckpt_dir: Path, ctx=None) -> dict[str, torch.Tensor]:
    from bench import distributed as D
    from bench.loop import engine, seeding
    from bench.loop.run import fit
    from bench.loop.signals import StopRequest

    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    seeding.seed_everything(int(cfg.seed))
    ds = _Float64(engine.build_dataset(cfg.dataset, cfg.dataset.train_split, cfg.model.point_cloud_range,
                                       train=True, seed=int(cfg.seed)))
    model = build_detector(cfg.model).double()
    if ctx is not None and ctx.distributed:
        model = D.sync_batchnorm(model, "cpu")
    stop = StopRequest()
    block = fit(cfg, model, ds, "cpu", ckpt_dir, "key", D.AgreedStop(stop, ctx) if ctx else stop, ctx)
    state = D.revert_sync_batchnorm(model).state_dict()
    return {"state": {k: v.clone() for k, v in state.items()}, "history": block["loss_history"],
            "iterations": block["iterations"]}


def _worker(rank: int, port: int, data_dir: Path, ckpt_dir: Path, overrides: list[str], out: dict) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE="2",
                      LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE="2")
    from bench import distributed as D

    def main() -> None:
        ctx = D.init("cpu", timeout_s=120)
        try:
            out[rank] = _train(_cfg(data_dir, overrides), ckpt_dir, ctx)
        finally:
            D.shutdown()

    D.run_rank(main)  # as bench.train's ranks end: without the teardown where gloo may abort


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from bench.data.default import ensure_dataset

    d = tmp_path_factory.mktemp("data")
    ensure_dataset(_cfg(d).dataset)
    return d


def _param_names(cfg) -> list[str]:
    """Parameter names in the order of the optimizer's state (engine.build_optimizer's groups)."""

    named = [(n, p) for n, p in build_detector(cfg.model).named_parameters() if p.requires_grad]
    return [n for n, p in named if p.ndim > 1] + [n for n, p in named if p.ndim <= 1]


def _first_moments(path: Path, names: list[str]) -> dict[str, torch.Tensor]:
    state = torch.load(path, weights_only=False)["optimizer"]["state"]
    return {names[int(k)]: v["exp_avg"] for k, v in state.items()}


@pytest.fixture(scope="module")
def runs(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict, Path]:
    tmp = tmp_path_factory.mktemp("ddp")
    ref = _train(_cfg(data_dir), tmp / "one")
    with mp.Manager() as manager:
        out = manager.dict()
        mp.spawn(_worker, args=(_free_port(), data_dir, tmp / "two", OVERRIDES, out), nprocs=2, join=True)
        got = dict(out)
    return ref, got, tmp


def test_two_gloo_processes_agree_with_one_on_loss_head_gradient_and_files(runs, data_dir: Path) -> None:
    ref, got, tmp = runs
    assert ref["iterations"] == got[0]["iterations"] == got[1]["iterations"] == 2
    # Only rank 0 wrote checkpoints, into the shared folder, with the single-process layout.
    assert sorted(p.name for p in (tmp / "two").iterdir()) == ["epoch_001.pt", "epoch_002.pt", "latest.json"]
    one, two = (torch.load(d / "epoch_001.pt", weights_only=False) for d in (tmp / "one", tmp / "two"))
    assert one["model"].keys() == two["model"].keys()
    assert two["world_size"] == 2 and len(two["rng_ranks"]) == 2
    # Step 1: the global batch's loss (averaged over ranks) equals the single-process loss...
    assert got[0]["history"][0] == pytest.approx(ref["history"][0], rel=1e-10)
    assert got[1]["history"] == got[0]["history"]
    # ...and so does the (clipped, rank-averaged) gradient of the head, which AdamW's first
    # moment holds as (1 - beta1) * g: a check of DDP's averaging and of its scale.
    names = _param_names(_cfg(data_dir))
    m1, m2 = (_first_moments(d / "epoch_001.pt", names) for d in (tmp / "one", tmp / "two"))
    head = [n for n in names if n.startswith("head.")]
    assert head and all(m1[n].abs().max() > 0 for n in head)
    for n in head:
        assert torch.allclose(m2[n], m1[n], rtol=1e-8, atol=1e-8 * float(m1[n].abs().max())), \
            (n, float((m2[n] - m1[n]).abs().max()), float(m1[n].abs().max()))


def test_two_gloo_processes_train_the_same_weights_as_one(runs, data_dir: Path) -> None:
    ref, got, tmp = runs
    names = _param_names(_cfg(data_dir))
    m1, m2 = (_first_moments(d / "epoch_001.pt", names) for d in (tmp / "one", tmp / "two"))
    # Every gradient (as AdamW's first moment after step 1), then every trained weight and BN
    # statistic after both steps; float32 misses the first by 1-5 % (see the module doc).
    assert all(m1[n].dtype == torch.float64 for n in names)
    for n in names:
        assert torch.allclose(m2[n], m1[n], rtol=1e-8, atol=1e-8 * float(m1[n].abs().max())), \
            (n, float((m2[n] - m1[n]).abs().max()), float(m1[n].abs().max()))
    for name, w in ref["state"].items():
        v = got[0]["state"][name]
        # The absolute floor is 1e-8 of the tensor's scale, as the gradient check's: AdamW moves an
        # element with a near-zero gradient by up to lr whatever its gradient's size, so a fixed
        # 1e-10 floor failed (by 1.4e-10, 3e-9 of the tensor's scale) on a small conv weight once
        # the synthetic data changed.
        scale = float(w.abs().max()) if w.is_floating_point() and w.numel() else 0.0
        assert torch.equal(v, w) if not w.is_floating_point() else torch.allclose(v, w, rtol=1e-9, atol=1e-8 * scale), \
            (name, float((v - w).abs().max()), scale)


def test_training_changed_the_weights(data_dir: Path, tmp_path: Path) -> None:
    """Guard for the equivalence test: a trained model differs from a fresh one (else 'equal' is empty)."""
    from bench.loop import seeding

    cfg = _cfg(data_dir)
    seeding.seed_everything(int(cfg.seed))
    fresh = build_detector(cfg.model).state_dict()
    trained = _train(cfg, tmp_path)["state"]
    changed = [k for k, v in fresh.items() if v.is_floating_point() and not torch.allclose(v.double(), trained[k])]
    assert len(changed) > 10
